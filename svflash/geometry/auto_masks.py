"""Object masks for flash photos that have none (``svflash masks``).

A flash photo in a dim room lights the object, a few tens of centimetres away, far more than the
room behind it: irradiance falls off as 1/d^2, so a wall three times as far gets a ninth of the
light. Per photo (pure functions, shapes in their docstrings; ``auto_mask`` runs 1-6):

1. ``flash_level``: the photo's flash-lit level, a high percentile of its luminance (robust to a
   few hot pixels; the object covers more than the top percent of a photo).
2. ``threshold_mask``: object where luminance >= a fraction of that level, near the object's
   flash-lit core (a bright wall touching the object does not carry the threshold along it), only
   the object's components (``keep_components``: those holding seeds, else those with flash-lit
   pixels).
3. ``object_seeds`` / ``project_seeds``: with a sparse SfM model, the 3D points inside the frame of
   most photos lie on the object (a point of the room is in few photos' frames); a point on the
   object projects inside its silhouette, seen or hidden, so every photo gets their projections
   as object seeds.
4. ``trimap`` and ``refine``: OpenCV GrabCut (colour models and a contrast-sensitive graph cut)
   started from the threshold: sure object where the photo is bright (and at seeds inside the
   threshold), sure background far from the thresholded object, probable labels between.
5. ``grow_rim``: the dim rim (light and view graze it) joins the object where it is brighter
   than the room right behind it, which a photo-wide threshold cannot tell.
6. ``mask_confidence``: the flash-to-room separation, the brightness step across the outline and
   the agreement of the refined mask with the threshold.

Across photos, ``mask_flags`` says what looks wrong: an empty mask, one that touches the image
border, one whose size is far from its neighbours' (by viewing direction and normalised by the
camera's distance to the object when poses are known, ``photo_sizes``; else by photo order), low
confidence. The last section reads files: ``capture_cameras`` (poses and sparse points of a
capture) and ``suspicious_masks`` (``svflash check``'s lines about a capture's ``masks/``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import numpy as np

__all__ = ["MaskSettings", "MaskResult", "luminance", "flash_level", "background_level", "within",
           "threshold_mask", "keep_components", "object_seeds", "project_seeds", "trimap", "refine", "grow_rim",
           "mask_confidence", "border_pixels", "auto_mask", "object_centre", "normalised_areas", "neighbours",
           "photo_sizes", "mask_flags", "CaptureCameras", "capture_cameras", "seed_points", "suspicious_masks",
           "SUMMARY_NAME"]

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 / linear sRGB

# GrabCut's labels (cv2.GC_BGD, GC_FGD, GC_PR_BGD, GC_PR_FGD), without importing cv2 here
BACKGROUND, OBJECT, PROBABLE_BACKGROUND, PROBABLE_OBJECT = 0, 1, 2, 3


@dataclass(frozen=True)
class MaskSettings:
    """How ``auto_mask`` works (the defaults were chosen on the ``tuned`` and ``looked_at`` scenes of
    ``benchmarks/mask_scenes.py``; its ``held_out`` scenes measure them).

    Attributes:
        percentile: the flash-lit level is this percentile of the photo's luminance.
        fraction: object where luminance >= fraction x level (the threshold).
        sure_fraction: sure object where luminance >= sure_fraction x level, away from the outline.
        background_fraction: sure background where luminance < background_fraction x level, away from it.
        core_reach: the thresholded object stays within this (a fraction of the image diagonal) of its
            flash-lit pixels (luminance >= sure_fraction x level): a bright wall touching the object
            does not take the threshold away along it.
        hole_fraction: holes of the thresholded object up to this fraction of its area (dark spots on
            it) start as probable object; larger ones (a handle, a torus) as probable background.
        band: width (fraction of the image diagonal) of the band around the thresholded object
            where GrabCut decides; beyond it, everything is background.
        iterations: GrabCut iterations (0: the threshold alone).
        contrast: after GrabCut, pixels near its outline (within ``reach``) join the object where they
            are brighter than ``contrast`` x the brightest background nearby (within ``window`` of them,
            at least ``gap`` from the object): the dim, grazing rim that a global threshold misses.
        gap, window, reach: fractions of the image diagonal (at least 1, 2 and 1 pixels).
        working_size: GrabCut runs on the photo scaled down so its longer side is at most this.
        min_confidence: masks below this confidence are flagged.
    """
    percentile: float = 99.0
    fraction: float = 0.15
    sure_fraction: float = 0.4
    background_fraction: float = 0.06
    core_reach: float = 0.06
    hole_fraction: float = 0.02
    band: float = 0.03
    iterations: int = 5
    contrast: float = 1.0
    gap: float = 0.0166
    window: float = 0.028
    reach: float = 0.0166
    working_size: int = 1024
    min_confidence: float = 0.5


@dataclass
class MaskResult:
    """One photo's automatic mask.

    Attributes:
        mask: ``(H, W)`` bool, True on the object.
        level: the flash-lit level (luminance units of the photo).
        confidence: in [0, 1] (``mask_confidence``).
        contrast: median luminance just inside the outline over just outside (1: no step).
        separation: the flash-lit level over the room's (``background_level``).
        seeds: how many seeds fell in the frame.
        details: the working size ``[width, height]`` the mask was computed at.
    """
    mask: np.ndarray
    level: float
    confidence: float
    contrast: float
    separation: float
    seeds: int
    details: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------ threshold

def luminance(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` linear luminance of a linear ``(H, W, 3)`` (or ``(H, W, 1)`` / ``(H, W)``) photo."""
    image = np.asarray(image, dtype=np.float64)
    if image.ndim == 2:
        return image
    if image.shape[-1] == 1:
        return image[..., 0]
    return image[..., :3] @ LUMINANCE


def flash_level(lum: np.ndarray, percentile: float = 99.0) -> float:
    """The photo's flash-lit level: the ``percentile`` of ``lum`` ``(H, W)`` (0 for a black photo)."""
    return max(float(np.percentile(lum, percentile)), 0.0)


def _components(mask: np.ndarray):
    from scipy.ndimage import label

    labels, count = label(mask, structure=np.ones((3, 3), bool))
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    sizes[0] = 0
    return labels, count, sizes


def keep_components(mask: np.ndarray, seeds: Optional[np.ndarray] = None, bright: Optional[np.ndarray] = None,
                    min_pixels: int = 4, min_bright: float = 0.05) -> np.ndarray:
    """The object's components of ``mask`` ``(H, W)`` bool (8-connected): those holding a seed
    (``seeds`` ``(S, 2)`` int rows, cols); without a seed in any, those of which at least
    ``min_bright`` of the pixels are ``bright`` ``(H, W)`` bool (flash-lit: the object is the nearest
    thing to the flash; a background patch above the threshold has few such pixels), or the largest
    one when ``bright`` is None or no component qualifies. Components under ``min_pixels`` are
    dropped either way."""
    labels, count, sizes = _components(mask)
    if count == 0:
        return np.zeros_like(mask, dtype=bool)
    keep = np.zeros(count + 1, bool)
    if seeds is not None and len(seeds):
        hit = labels[seeds[:, 0], seeds[:, 1]]
        keep[np.unique(hit[hit > 0])] = True
    if not keep.any() and bright is not None:
        lit = np.bincount(labels[bright & mask], minlength=count + 1)
        keep = lit >= np.maximum(min_bright * sizes, min_pixels)
    if not keep[1:].any():
        keep[int(np.argmax(sizes))] = True
    keep &= sizes >= min_pixels
    keep[0] = False
    return keep[labels]


def background_level(lum: np.ndarray, frame: float = 0.08, percentile: float = 95.0) -> float:
    """A bright level of the room behind the object: the ``percentile`` of ``lum`` ``(H, W)`` over the
    photo's outer ``frame`` (a fraction of its width and height), where the object seldom is."""
    height, width = lum.shape
    rows, cols = max(1, int(round(frame * height))), max(1, int(round(frame * width)))
    ring = np.concatenate([lum[:rows].ravel(), lum[-rows:].ravel(), lum[rows:-rows, :cols].ravel(),
                           lum[rows:-rows, -cols:].ravel()])
    return float(np.percentile(ring, percentile)) if ring.size else 0.0


def within(mask: np.ndarray, radius: float) -> np.ndarray:
    """``(H, W)`` bool: the pixels within ``radius`` pixels (Euclidean) of ``mask`` ``(H, W)`` bool."""
    import cv2

    if not mask.any():
        return np.zeros(mask.shape, bool)
    distance = cv2.distanceTransform(np.ascontiguousarray((~mask).astype(np.uint8)), cv2.DIST_L2, 5)
    return distance <= radius


def threshold_mask(lum: np.ndarray, level: float, fraction: float, seeds: Optional[np.ndarray] = None,
                   sure_fraction: float = 0.4, reach: Optional[float] = None) -> np.ndarray:
    """``(H, W)`` bool: ``lum >= fraction * level`` within ``reach`` pixels (None: anywhere) of the
    object's flash-lit core (``lum >= sure_fraction * level``), its object components only
    (``keep_components``: with seeds ``(S, 2)``, or with flash-lit pixels)."""
    if level <= 0:
        return np.zeros(lum.shape, bool)
    bright = lum >= sure_fraction * level
    candidates = lum >= fraction * level
    if reach is not None:
        core = keep_components(bright, seeds, bright)
        candidates &= within(core, reach)
        return keep_components(candidates, np.argwhere(core) if core.any() else seeds, bright)
    return keep_components(candidates, seeds, bright)


# ------------------------------------------------------------------------------------- seeds

def object_seeds(points: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int, height: int,
                 min_fraction: float = 0.6) -> np.ndarray:
    """``(N,)`` bool: which sparse points ``(N, 3)`` fall in the frame (in front of the camera) of at
    least ``min_fraction`` of the photos (``intrinsics`` ``(K, 3, 3)``, ``world_to_camera`` ``(K, 4, 4)``):
    the object's, which every photo frames, not the room's."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0 or len(world_to_camera) == 0:
        return np.zeros(len(points), bool)
    inside = np.zeros(len(points), np.int64)
    for k in range(len(world_to_camera)):
        inside += _in_frame(points, intrinsics[k], world_to_camera[k], width, height)[0]
    return inside >= min_fraction * len(world_to_camera)


def _in_frame(points: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int, height: int):
    camera = points @ np.asarray(world_to_camera)[:3, :3].T + np.asarray(world_to_camera)[:3, 3]
    pixels = camera @ np.asarray(intrinsics).T
    depth = camera[:, 2]
    xy = pixels[:, :2] / np.where(depth > 0, depth, 1.0)[:, None]
    inside = (depth > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
    return inside, xy


def project_seeds(points: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int,
                  height: int) -> np.ndarray:
    """``(S, 2)`` int (row, col) pixels of the ``points`` ``(N, 3)`` that project into the frame of a
    camera ``intrinsics`` ``(3, 3)``, ``world_to_camera`` ``(4, 4)`` (pixel centres at +0.5)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    inside, xy = _in_frame(points, intrinsics, world_to_camera, width, height)
    pixels = np.floor(xy[inside]).astype(np.int64)
    return np.unique(np.stack([pixels[:, 1], pixels[:, 0]], axis=1).reshape(-1, 2), axis=0)


# ------------------------------------------------------------------------------------ refine

def trimap(lum: np.ndarray, level: float, initial: np.ndarray, settings: MaskSettings = MaskSettings(),
           seeds: Optional[np.ndarray] = None) -> np.ndarray:
    """GrabCut's starting labels ``(H, W)`` uint8 (0 background, 1 object, 2 probable background,
    3 probable object) from ``lum`` ``(H, W)``, the flash ``level`` and the thresholded ``initial``
    ``(H, W)`` bool. Sure object: bright (``sure_fraction``) pixels one pixel inside ``initial``, and
    seeds ``(S, 2)`` (row, col) that are in it. Probable object: ``initial`` with its small holes
    (``hole_fraction``) filled, and the other seeds. Sure background: beyond ``band`` of it, or dark
    (``background_fraction``) and outside it. Probable background: the rest."""
    from scipy.ndimage import binary_erosion, binary_fill_holes

    filled = initial
    holes = binary_fill_holes(initial) & ~initial
    if holes.any():
        labels_, _, sizes = _components(holes)
        small = sizes <= settings.hole_fraction * max(int(initial.sum()), 1)
        small[0] = False
        filled = initial | small[labels_]
    near = within(filled, _pixels(settings.band, lum.shape, 2))
    labels = np.full(lum.shape, BACKGROUND, np.uint8)
    labels[near] = PROBABLE_BACKGROUND
    labels[near & ~filled & (lum < settings.background_fraction * level)] = BACKGROUND
    labels[filled] = PROBABLE_OBJECT
    labels[binary_erosion(initial, np.ones((3, 3), bool)) & (lum >= settings.sure_fraction * level)] = OBJECT
    if seeds is not None and len(seeds):
        rows, cols = seeds[:, 0], seeds[:, 1]
        labels[rows, cols] = np.where(initial[rows, cols], OBJECT, PROBABLE_OBJECT)
    return labels


def _grabcut_image(image: np.ndarray, level: float) -> np.ndarray:
    """8-bit BGR for GrabCut: the photo over its flash level, clipped at 1, sRGB-encoded."""
    from svflash.io.images import linear_to_srgb

    image = np.asarray(image, np.float64)
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    scaled = linear_to_srgb(image[..., :3] / max(level, 1e-12))
    return np.ascontiguousarray(np.round(scaled * 255).astype(np.uint8)[..., ::-1])


def refine(image: np.ndarray, level: float, labels: np.ndarray, iterations: int = 5) -> np.ndarray:
    """``(H, W)`` bool: GrabCut of the linear photo ``image`` ``(H, W, 3)`` started from ``labels``
    ``(H, W)`` (``trimap``); the probable-object labels when GrabCut cannot run (no background or no
    object label, or ``iterations`` 0)."""
    import cv2

    start = (labels == OBJECT) | (labels == PROBABLE_OBJECT)
    if iterations <= 0 or not start.any() or start.all():
        return start
    mask = labels.copy()
    background, foreground = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's global generator: the same photo, the same mask
    try:
        cv2.grabCut(_grabcut_image(image, level), mask, None, background, foreground, int(iterations),
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return start
    return (mask == OBJECT) | (mask == PROBABLE_OBJECT)


def _pixels(fraction: float, shape: tuple, least: int) -> int:
    return max(least, int(round(fraction * math.hypot(*shape[:2]))))


def grow_rim(lum: np.ndarray, mask: np.ndarray, level: float, settings: MaskSettings = MaskSettings(),
             floor: float = 0.02) -> np.ndarray:
    """``mask`` ``(H, W)`` bool grown into the pixels within ``settings.reach`` of it that are brighter
    than ``settings.contrast`` x the brightest background pixel within ``settings.window`` of them
    (background: farther than ``settings.gap`` from ``mask``) and than ``floor`` x ``level``, connected
    to it. Under a flash the object's rim is dim (light and view graze it) but still above the room
    right behind it, which is what a photo-wide threshold cannot tell."""
    import cv2

    if not mask.any():
        return mask
    gap, window = _pixels(settings.gap, lum.shape, 1), _pixels(settings.window, lum.shape, 2)
    reach = _pixels(settings.reach, lum.shape, 1)
    background = ~within(mask, gap)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * window + 1, 2 * window + 1))
    nearby = cv2.dilate(np.where(background, lum, 0.0).astype(np.float32), disk)
    rim = (lum >= np.maximum(settings.contrast * nearby, floor * level)) & within(mask, reach)
    return keep_components(mask | rim, np.argwhere(mask))


# ------------------------------------------------------------------------------------ confidence

def _score(value: float, low: float, high: float) -> float:
    """0 at ``value <= low``, 1 at ``value >= high``, logarithmic between."""
    if not value > low:
        return 0.0
    return float(min(1.0, math.log(value / low) / math.log(high / low)))


def mask_confidence(lum: np.ndarray, mask: np.ndarray, initial: np.ndarray, level: float,
                    width: int = 2) -> tuple:
    """``(confidence, contrast, separation)`` of ``mask`` ``(H, W)`` bool on a photo of luminance
    ``lum`` ``(H, W)`` with flash-lit ``level``.

    ``separation``: ``level`` over the room's ``background_level`` (a flash photo of a near object in a
    dim room: 5x and more; a photo that misses the object: about 1). ``contrast``: the median
    luminance of a ``width``-pixel band just inside the outline over that of the band just outside.
    Confidence in [0, 1]: the separation's score (0 at 1.5x, 1 at 5x, logarithmic between) times the
    contrast's (0 at 1.5x, 1 at 3x) times the IoU of ``mask`` with the thresholded ``initial`` (a
    refinement that moved far from the brightness step is less sure). An empty or full mask: 0."""
    from scipy.ndimage import binary_dilation, binary_erosion

    room = background_level(lum)
    separation = level / room if room > 0 else (math.inf if level > 0 else 1.0)
    if not mask.any() or mask.all():
        return 0.0, 1.0, float(separation)
    structure = np.ones((3, 3), bool)
    inner = mask & ~binary_erosion(mask, structure, iterations=width)
    outer = binary_dilation(mask, structure, iterations=width) & ~mask
    if not inner.any() or not outer.any():
        return 0.0, 1.0, float(separation)
    inside, outside = float(np.median(lum[inner])), float(np.median(lum[outer]))
    contrast = inside / outside if outside > 0 else (math.inf if inside > 0 else 1.0)
    union = float((mask | initial).sum())
    agreement = float((mask & initial).sum()) / union if union else 0.0
    confidence = _score(separation, 1.5, 5.0) * _score(contrast, 1.5, 3.0) * agreement
    return confidence, float(contrast), float(separation)


def border_pixels(mask: np.ndarray) -> int:
    """How many pixels of ``mask`` ``(H, W)`` lie on the image's outermost rows and columns."""
    if mask.size == 0:
        return 0
    edge = np.zeros(mask.shape, bool)
    edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True
    return int((mask & edge).sum())


# ---------------------------------------------------------------------------------------- auto_mask

def _resized(array: np.ndarray, width: int, height: int, interpolation: int) -> np.ndarray:
    import cv2

    return cv2.resize(np.ascontiguousarray(array), (width, height), interpolation=interpolation)


def auto_mask(image: np.ndarray, seeds: Optional[np.ndarray] = None,
              settings: MaskSettings = MaskSettings()) -> MaskResult:
    """The automatic mask of one linear photo ``image`` ``(H, W, 3)``, with optional object ``seeds``
    ``(S, 2)`` int (row, col) in its pixels (``project_seeds``)."""
    import cv2

    image = np.asarray(image, np.float32)
    if image.ndim == 2:
        image = image[..., None]
    height, width = image.shape[:2]
    scale = min(1.0, settings.working_size / max(height, width))
    small_w, small_h = max(1, int(round(width * scale))), max(1, int(round(height * scale)))
    small = image if scale == 1.0 else _resized(image, small_w, small_h, cv2.INTER_AREA).reshape(small_h, small_w, -1)
    small_seeds = None
    if seeds is not None and len(seeds):
        small_seeds = np.unique(np.minimum((np.asarray(seeds) * scale).astype(np.int64),
                                           [small_h - 1, small_w - 1]), axis=0)
    lum = luminance(small)
    level = flash_level(lum, settings.percentile)
    initial = threshold_mask(lum, level, settings.fraction, small_seeds, settings.sure_fraction,
                             _pixels(settings.core_reach, lum.shape, 2))
    labels = trimap(lum, level, initial, settings, small_seeds)
    refined = refine(small, level, labels, settings.iterations) if initial.any() else initial
    anchors = np.argwhere(labels == OBJECT)
    if small_seeds is not None:
        anchors = np.concatenate([anchors, small_seeds])
    mask = keep_components(refined, anchors if len(anchors) else None)
    if settings.contrast > 0:
        mask = grow_rim(lum, mask, level, settings)
    confidence, contrast, separation = mask_confidence(lum, mask, initial, level)
    if scale != 1.0:
        mask = _resized(mask.astype(np.float32), width, height, cv2.INTER_LINEAR) >= 0.5
    return MaskResult(mask=mask, level=level, confidence=confidence, contrast=contrast, separation=separation,
                      seeds=0 if seeds is None else len(seeds), details={"working_size": [small_w, small_h]})


# ---------------------------------------------------------------------------------------- flags

def object_centre(intrinsics: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """``(3,)`` the point closest (least squares) to the optical axes of cameras ``intrinsics``
    ``(K, 3, 3)`` (principal points), ``world_to_camera`` ``(K, 4, 4)``: where the photos look."""
    from svflash.types import camera_centres

    rotation = np.asarray(world_to_camera, np.float64)[:, :3, :3]
    centres = camera_centres(np.asarray(world_to_camera, np.float64))
    local = np.linalg.solve(np.asarray(intrinsics, np.float64),
                            np.stack([np.asarray(intrinsics)[:, 0, 2], np.asarray(intrinsics)[:, 1, 2],
                                      np.ones(len(centres))], -1)[..., None])[..., 0]
    directions = np.einsum("kji,kj->ki", rotation, local)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    projectors = np.eye(3) - directions[:, :, None] * directions[:, None, :]
    return np.linalg.lstsq(projectors.sum(0), np.einsum("kij,kj->i", projectors, centres), rcond=None)[0]


def normalised_areas(areas: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray,
                     centre: np.ndarray) -> np.ndarray:
    """``(K,)`` mask areas ``(K,)`` (pixels) in scene units squared at the object: area x (d / f)^2, with
    d the depth of ``centre`` ``(3,)`` in each camera and f its focal length (pixels). Photos taken
    nearer or zoomed in cover more pixels of the same object; this takes that out."""
    world_to_camera = np.asarray(world_to_camera, np.float64)
    depth = np.abs(np.einsum("kj,j->k", world_to_camera[:, 2, :3], centre) + world_to_camera[:, 2, 3])
    focal = 0.5 * (np.asarray(intrinsics)[:, 0, 0] + np.asarray(intrinsics)[:, 1, 1])
    return np.asarray(areas, np.float64) * (depth / focal) ** 2


def neighbours(count: int, world_to_camera: Optional[np.ndarray] = None, centre: Optional[np.ndarray] = None,
               number: int = 4) -> List[np.ndarray]:
    """Per photo, the indices of its ``number`` neighbours: the photos whose viewing direction from
    ``centre`` ``(3,)`` is nearest (``world_to_camera`` ``(K, 4, 4)``), or the ``number`` nearest in photo
    order without poses."""
    number = max(0, min(number, count - 1))
    if number == 0:
        return [np.zeros(0, np.int64) for _ in range(count)]
    if world_to_camera is None or centre is None:
        order = np.arange(count)
        return [order[np.argsort(np.abs(order - k), kind="stable")[1:number + 1]] for k in range(count)]
    from svflash.types import camera_centres

    centres = camera_centres(np.asarray(world_to_camera, np.float64))
    directions = centres - np.asarray(centre)
    directions /= np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
    cosines = directions @ directions.T
    np.fill_diagonal(cosines, -np.inf)
    return [np.argsort(-cosines[k], kind="stable")[:number] for k in range(count)]


def mask_flags(areas: Sequence[float], borders: Sequence[int], border_length: int,
               sizes: Optional[Sequence[float]] = None, near: Optional[List[np.ndarray]] = None,
               confidences: Optional[Sequence[Optional[float]]] = None, min_confidence: float = 0.5,
               area_ratio: float = 2.0, border_fraction: float = 0.002) -> List[List[str]]:
    """Per photo, what looks wrong with its mask, as short phrases (an empty list: nothing), from the
    masks' pixel ``areas`` ``(K,)``, their ``borders`` ``(K,)`` (``border_pixels``) and the images'
    ``border_length`` (pixels on the outermost rows and columns, ``2 (H + W) - 4``):

    - ``empty``: no object pixel;
    - ``touches the image border``: more than ``border_fraction`` of the border (at least 2 pixels)
      is object: the object may be cut off, or background taken for it;
    - ``area far from its neighbours'``: its ``sizes`` ``(K,)`` (default ``areas``; see
      ``normalised_areas``) over the median of its ``near`` neighbours' (``neighbours``; default by
      photo order) is above ``area_ratio`` or below its inverse;
    - ``low confidence``: its ``confidences`` ``(K,)`` entry (None: unknown) is below ``min_confidence``.
    """
    areas = np.asarray(areas, np.float64)
    count = len(areas)
    sizes_ = areas if sizes is None else np.asarray(sizes, np.float64)
    near = neighbours(count) if near is None else near
    flags: List[List[str]] = []
    for k in range(count):
        found = []
        if areas[k] == 0:
            flags.append(["empty"])
            continue
        if borders[k] >= max(2, border_fraction * border_length):
            found.append(f"touches the image border ({int(borders[k])} pixels)")
        others = sizes_[near[k]] if len(near[k]) else np.zeros(0)
        others = others[others > 0]
        if len(others):
            ratio = sizes_[k] / float(np.median(others))
            if ratio > area_ratio or ratio < 1.0 / area_ratio:
                found.append(f"area {ratio:.2f}x its neighbours'")
        confidence = None if confidences is None else confidences[k]
        if confidence is not None and confidence < min_confidence:
            found.append(f"low confidence ({confidence:.2f})")
        flags.append(found)
    return flags


def photo_sizes(areas: Sequence[float], intrinsics: Optional[np.ndarray] = None,
                world_to_camera: Optional[np.ndarray] = None, points: Optional[np.ndarray] = None,
                number: int = 4):
    """What ``mask_flags`` compares, from the masks' pixel ``areas`` ``(K,)``: ``(sizes (K,), near)``.
    With every photo's camera (``intrinsics`` ``(K, 3, 3)``, ``world_to_camera`` ``(K, 4, 4)``) the
    sizes are ``normalised_areas`` at the object (the median of its seed ``points`` ``(N, 3)`` when
    there are at least 8, else ``object_centre``) and the neighbours are by viewing direction;
    without, the pixel areas and the neighbours in photo order."""
    areas = np.asarray(areas, np.float64)
    if intrinsics is None or world_to_camera is None:
        return areas, neighbours(len(areas), number=number)
    points = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    centre = np.median(points, axis=0) if len(points) >= 8 else object_centre(intrinsics, world_to_camera)
    return (normalised_areas(areas, intrinsics, world_to_camera, centre),
            neighbours(len(areas), world_to_camera, centre, number))


# ------------------------------------------------------------------ a capture (these read files)

@dataclass
class CaptureCameras:
    """The cameras of a capture's photos from its sparse model, in ``plan.groups`` order.

    Attributes:
        intrinsics, world_to_camera: per photo ``(3, 3)`` / ``(4, 4)``, None for a photo without a pose.
        sizes: per photo the model camera's (width, height), None without a pose.
        points: ``(N, 3)`` the model's sparse points (``(0, 3)`` without a model).
        model_dir: the model's folder, None without one.
    """
    intrinsics: List[Optional[np.ndarray]]
    world_to_camera: List[Optional[np.ndarray]]
    sizes: List[Optional[tuple]]
    points: np.ndarray
    model_dir: Optional[object] = None

    def posed(self) -> bool:
        """Whether every photo has a pose."""
        return bool(self.world_to_camera) and all(pose is not None for pose in self.world_to_camera)

    def stacked(self):
        """``(intrinsics (K, 3, 3), world_to_camera (K, 4, 4))`` when every photo has a pose, else ``(None, None)``."""
        if not self.posed():
            return None, None
        return np.stack(self.intrinsics), np.stack(self.world_to_camera)


def capture_cameras(plan) -> CaptureCameras:
    """The cameras of ``plan``'s photos (a ``svflash.io.capture.CapturePlan``) from ``DIR/sparse/0``:
    none without a model; a ``ColmapError`` for a model that cannot be read. A photo's pose is that
    of the first of its files the model holds (as ``load_capture`` finds it)."""
    from svflash.io.colmap import find_model_dir, read_model, read_points

    model_dir = find_model_dir(plan.root)
    count = len(plan.groups)
    if model_dir is None:
        return CaptureCameras([None] * count, [None] * count, [None] * count, np.zeros((0, 3)))
    poses = read_model(model_dir)
    found = [next((poses[m.name] for m in members if m.name in poses), None) for members in plan.groups.values()]
    return CaptureCameras([None if p is None else p.intrinsics for p in found],
                          [None if p is None else p.world_to_camera for p in found],
                          [None if p is None else (p.width, p.height) for p in found],
                          read_points(model_dir), model_dir)


SUMMARY_NAME = "masks.json"  # beside the masks: what `svflash masks` measured (per photo: sha256, confidence, flags)


def _recorded_confidences(masks_dir) -> dict:
    """Mask file name -> (sha256, confidence) from ``masks_dir/masks.json`` (``{}`` when absent or unreadable)."""
    import json
    from pathlib import Path

    path = Path(masks_dir) / SUMMARY_NAME
    try:
        photos = json.loads(path.read_text(encoding="utf-8")).get("photos", [])
        return {entry["mask"]: (entry["sha256"], float(entry["confidence"])) for entry in photos
                if isinstance(entry, dict) and {"mask", "sha256", "confidence"} <= set(entry)}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def suspicious_masks(capture_dir, min_confidence: float = MaskSettings.min_confidence, plan=None,
                     loaded: bool = False) -> List[str]:
    """One line per photo of ``capture_dir`` whose mask in ``masks/`` looks wrong, naming the mask
    file, its photo and why (``mask_flags``: empty, touching the image border, an area far from its
    neighbours'; low confidence where ``masks/masks.json``, written by ``svflash masks``, records
    one for this very file, by its sha256), or a mask that is missing or unreadable. ``[]`` without
    ``masks/`` or photos. What else is wrong with the capture (``svflash check`` reports it) is not
    repeated: poses are used when the sparse model can be read, photo order otherwise. ``plan``:
    the capture's ``CapturePlan`` when the caller has it (else it is planned here); ``loaded``: the
    caller's ``load_capture`` already reported missing, unreadable and empty masks, so they are
    not listed again."""
    import hashlib
    from pathlib import Path

    from svflash.errors import UserError
    from svflash.io.capture import mask_file, plan_capture
    from svflash.io.images import read_mask

    root = Path(capture_dir)
    plan = plan if plan is not None else plan_capture(root, problems=[])
    masks_dir = root / "masks"
    if not masks_dir.is_dir() or not plan.groups:
        return []
    recorded = _recorded_confidences(masks_dir)
    try:
        cameras = capture_cameras(plan)
    except UserError:
        cameras = CaptureCameras([], [], [], np.zeros((0, 3)))
    lines: List[str] = []
    names, paths, areas, borders, confidences, indices = [], [], [], [], [], []
    shape = None
    for index, name in enumerate(plan.groups):
        try:
            path = mask_file(plan, name)
            data = path.read_bytes()
            mask = read_mask(path)
        except UserError as error:
            lines += [] if loaded else [str(error)]
            continue
        shape = shape or mask.shape
        digest = hashlib.sha256(data).hexdigest()
        entry = recorded.get(path.name)
        names.append(name)
        paths.append(path)
        areas.append(float(np.count_nonzero(mask)))
        borders.append(border_pixels(mask))
        confidences.append(entry[1] if entry is not None and entry[0] == digest else None)
        indices.append(index)
    if not names:
        return lines
    intrinsics, world_to_camera = cameras.stacked()
    if intrinsics is not None:
        intrinsics, world_to_camera = intrinsics[indices], world_to_camera[indices]
    sizes, near = photo_sizes(areas, intrinsics, world_to_camera, seed_points(cameras))
    border_length = 2 * (shape[0] + shape[1]) - 4
    flags = mask_flags(areas, borders, border_length, sizes, near, confidences, min_confidence)
    for name, path, found in zip(names, paths, flags):
        found = [flag for flag in found if not (loaded and flag == "empty")]
        if found:
            lines.append(f"{path}: {'; '.join(found)} (photo {name}): {_advice(found)}")
    return lines


def seed_points(cameras: CaptureCameras, min_fraction: float = 0.6) -> np.ndarray:
    """The sparse points that most photos frame (``object_seeds``), from the posed photos."""
    posed = [k for k, pose in enumerate(cameras.world_to_camera) if pose is not None]
    if not posed or len(cameras.points) == 0:
        return np.zeros((0, 3))
    widths = {cameras.sizes[k] for k in posed}
    if len(widths) != 1:
        return np.zeros((0, 3))
    width, height = widths.pop()
    chosen = object_seeds(cameras.points, np.stack([cameras.intrinsics[k] for k in posed]),
                          np.stack([cameras.world_to_camera[k] for k in posed]), width, height, min_fraction)
    return cameras.points[chosen]


def _advice(flags: Sequence[str]) -> str:
    text = " ".join(flags)
    if "empty" in text:
        return "the photo may miss the object: check it, and remove the photo or draw its mask"
    if "border" in text:
        return "the object may be cut off by the frame, or the background taken for it: check the photo and mask"
    return "check the photo and its mask (fix the mask, or remove the photo)"
