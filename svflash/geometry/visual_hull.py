"""The visual hull of object masks: voxel carving and marching cubes.

A point of space is *inside* the hull when it projects inside the object's mask in every
photo whose image it projects into (photos that do not see it do not carve it), and at
least ``min_views`` photos see it. With ``max_rejections = f > 0`` a point stays inside while
at most ``floor(f * views)`` of the ``views`` photos that see it put it outside their masks
(a mask that misses a dark part in a few photos no longer cuts that part off).

The carving evaluates, at every voxel centre, a signed distance estimate to the hull in
world units (negative inside): in photo k, the signed pixel distance of the projection to
the mask boundary (a Euclidean distance transform of the mask, refined near the outline to
its sub-pixel position found by blurring the mask; bilinearly interpolated) times depth /
focal length, which is the lateral distance to the silhouette cone; the hull
is the intersection of the cones, so its field is the maximum over the photos (with k
rejections allowed, the (k+1)-th largest: ``tolerant_field``). Occupancy is
``field < 0``; marching cubes runs on the (optionally Gaussian-smoothed) field, which puts
the surface between voxel centres with sub-voxel accuracy. Voxels far from the surface are
settled on a coarse grid first, so only a narrow band around the surface is evaluated at
full resolution.

Pure functions on tensors and arrays:

- ``carve(masks, intrinsics, world_to_camera, bounds, resolution, min_views)`` -> ``HullGrid``
- ``tolerant_field(lateral, views, max_rejections)`` -> the (k+1)-th largest per-photo distance
- ``tolerated_voxels(grid, masks, intrinsics, world_to_camera)`` -> the voxels inside only
  thanks to ``max_rejections`` and how many of them each photo rejects
- ``estimate_bounds(masks, intrinsics, world_to_camera)`` -> ``(2, 3)`` box around the hull
- ``remove_small_components(grid, fraction)`` -> ``HullGrid`` without the small pieces
- ``hull_surface(grid, sigma)`` -> marching-cubes ``(vertices, faces)``, oriented outward

The paper's start mesh from a hull surface is ``svflash.geometry.start_mesh.poisson_refine``;
mesh utilities (``signed_volume``, ``orient_outward``, ...) are in ``svflash.geometry.mesh``.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from svflash.errors import UserError
from svflash.geometry.mesh import orient_outward
from svflash.types import camera_centres

__all__ = ["VisualHullError", "HullGrid", "mask_distance_maps", "estimate_bounds", "carve", "allowed_rejections",
           "tolerant_field", "tolerated_voxels", "check_max_rejections", "MAX_REJECTIONS",
           "remove_small_components", "hull_surface"]

_BAND_VOXELS = 3.0          # the field is clamped to +-3 voxels (enough for the smoothing)
_MAX_PAIRS = 1 << 22        # voxel x photo pairs evaluated at once (~4M: ~200 MB of temporaries)
_FAR = 1e6                  # the signed pixel distance of a mask with no boundary (all True / all False)
MAX_REJECTIONS = 0.5        # max_rejections must stay below: a point half the photos reject is outside


class VisualHullError(UserError, ValueError):
    """The masks cannot make a visual hull (none, too few, empty or whole-image hull)."""


class HullGrid(NamedTuple):
    """A carved voxel grid. Voxel ``(i, j, l)`` has its centre at ``origin + voxel_size * (i, j, l)``.

    Attributes:
        occupancy: ``(X, Y, Z)`` bool, True inside the hull.
        field: ``(X, Y, Z)`` float32 signed distance estimate to the hull surface in world
            units (negative inside), clamped to +-3 voxels.
        views: ``(X, Y, Z)`` int16 number of photos whose image the voxel centre projects
            into (exact in the narrow band around the surface; elsewhere that of the coarse
            voxel it lies in).
        origin: ``(3,)`` float64 centre of voxel ``(0, 0, 0)``.
        voxel_size: edge length of a voxel.
        bounds: ``(2, 3)`` float64 box that was carved (min corner, max corner).
    """
    occupancy: Tensor
    field: Tensor
    views: Tensor
    origin: Tensor
    voxel_size: float
    bounds: Tensor

    @property
    def shape(self) -> Tuple[int, int, int]:
        return tuple(self.occupancy.shape)

    def touches_boundary(self) -> Tuple[bool, bool, bool, bool, bool, bool]:
        """Whether occupied voxels lie on each face of the grid (-x, +x, -y, +y, -z, +z)."""
        occ = self.occupancy
        return (bool(occ[0].any()), bool(occ[-1].any()), bool(occ[:, 0].any()), bool(occ[:, -1].any()),
                bool(occ[:, :, 0].any()), bool(occ[:, :, -1].any()))


# ----------------------------------------------------------------------------------------------
# cameras and masks

def _check_inputs(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor) -> None:
    if masks.dim() != 3:
        raise ValueError(f"masks must be (K, H, W), got {tuple(masks.shape)}")
    count = masks.shape[0]
    if tuple(intrinsics.shape) != (count, 3, 3) or tuple(world_to_camera.shape) != (count, 4, 4):
        raise ValueError(f"intrinsics must be ({count}, 3, 3) and world_to_camera ({count}, 4, 4), got "
                         f"{tuple(intrinsics.shape)} and {tuple(world_to_camera.shape)}")


def _signed_pixel_distance(mask: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool -> float32 signed distance in pixels to the staircase boundary half-way
    between object and background pixel centres (negative inside; Euclidean distance
    transforms). A mask with no boundary gets -+1e6 everywhere."""
    from scipy.ndimage import distance_transform_edt

    if mask.all():
        return np.full(mask.shape, -_FAR, np.float32)
    if not mask.any():
        return np.full(mask.shape, _FAR, np.float32)
    outside = distance_transform_edt(~mask)          # background pixels: distance to the object
    rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    top, bottom = max(rows[0] - 1, 0), min(rows[-1] + 2, mask.shape[0])
    left, right = max(cols[0] - 1, 0), min(cols[-1] + 2, mask.shape[1])
    crop = mask[top:bottom, left:right]
    # object pixels: distance to the background (within the mask's box, padded by a background
    # pixel unless the mask runs into the image's edge, where the edge does not count)
    inside = np.zeros(mask.shape, np.float64)
    inside[top:bottom, left:right] = distance_transform_edt(crop) if not crop.all() else _FAR
    return np.where(mask, 0.5 - inside, outside - 0.5).astype(np.float32)


def subpixel_contour_points(soft: np.ndarray, spacing: float = 0.05) -> np.ndarray:
    """Points ``(N, 2)`` (row, column; pixel centres at integers) every ``spacing`` pixels along
    the 0.5 level line of ``soft``, a blurred mask ``(H, W)`` in [0, 1].

    A binary mask puts the outline on a staircase up to half a pixel off; blurring averages
    the staircase along the outline, so the level line follows a smooth outline to a small
    fraction of a pixel (shrinking a convex outline of radius r by only about sigma^2 / 2r).
    """
    from skimage.measure import find_contours

    pieces = []
    for line in find_contours(soft, 0.5):
        steps = np.diff(line, axis=0)
        counts = np.maximum(1, np.ceil(np.linalg.norm(steps, axis=1) / spacing)).astype(np.int64)
        fractions = (np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)) / \
            np.repeat(counts, counts)
        pieces.append(np.repeat(line[:-1], counts, axis=0) + np.repeat(steps, counts, axis=0) * fractions[:, None])
        pieces.append(line[-1:])
    return np.concatenate(pieces) if pieces else np.zeros((0, 2))


def subpixel_signed_distance(mask: np.ndarray, sigma: float = 1.0, band: float = 3.0,
                             max_shift: float = 0.5) -> np.ndarray:
    """``(H, W)`` bool -> float32 signed pixel distance (negative inside) to the mask's outline
    located to sub-pixel accuracy (the 0.5 level line of the mask blurred by ``sigma`` pixels,
    ``subpixel_contour_points``).

    Within ``band`` pixels of the staircase boundary, where the blurred mask is on the same
    side of 0.5 as the pixel itself, the distance is measured to the smooth outline, on the
    pixel's side, and moved at most ``max_shift`` pixels from the staircase distance (a
    point-sampled outline lies within half a pixel of its staircase), so features smaller
    than the blur are not eroded further than that. Where the blur flips a pixel's side (a
    structure thinner than about 2 sigma), farther away, and for ``sigma <= 0``, it is the
    staircase distance.

    Why: a point-sampled binary mask misplaces its outline by up to half a pixel, and the hull,
    the intersection of all the silhouette cones, keeps the most eroded of them: on a 72-photo
    capture that left the carved hull 0.03 mm (0.07 px) inside the true surface on average.
    """
    from scipy.ndimage import gaussian_filter
    from scipy.spatial import cKDTree

    coarse = _signed_pixel_distance(mask)
    if sigma <= 0 or mask.all() or not mask.any():
        return coarse
    soft = gaussian_filter(mask.astype(np.float32), sigma, mode="nearest")
    points = subpixel_contour_points(soft)
    rows, cols = np.nonzero(np.abs(coarse) < band)
    if len(points) == 0 or len(rows) == 0:
        return coarse
    distance, _ = cKDTree(points).query(np.stack([rows, cols], axis=1).astype(np.float64))
    near = coarse[rows, cols].astype(np.float64)
    inside = mask[rows, cols]
    signed = np.where(inside, -distance, distance)
    agree = (soft[rows, cols] > 0.5) == inside
    refined = coarse.copy()
    refined[rows, cols] = np.where(agree, near + np.clip(signed - near, -max_shift, max_shift), near)
    return refined


def mask_distance_maps(masks: Tensor, subpixel_sigma: float = 1.0) -> Tensor:
    """``(K, H, W)`` float32 signed distance in pixels to each mask's boundary (negative inside).

    ``subpixel_sigma > 0``: the outline is the 0.5 level line of the mask blurred by that many
    pixels (``subpixel_signed_distance``); 0: the staircase half-way between object and
    background pixel centres. A mask with no boundary (all True or all False) gets -+1e6
    everywhere.
    """
    from concurrent.futures import ThreadPoolExecutor
    from functools import partial

    array = masks.detach().cpu().numpy().astype(bool)
    distance = partial(subpixel_signed_distance, sigma=float(subpixel_sigma))
    with ThreadPoolExecutor(max_workers=min(4, max(1, len(array)))) as pool:     # scipy releases the GIL
        maps = list(pool.map(distance, array))
    return torch.from_numpy(np.stack(maps)).to(masks.device)


def check_max_rejections(max_rejections) -> float:
    """``max_rejections`` as a float in ``[0, MAX_REJECTIONS)``; ``ValueError`` otherwise."""
    if isinstance(max_rejections, bool) or not isinstance(max_rejections, (int, float)) \
            or not 0.0 <= float(max_rejections) < MAX_REJECTIONS:
        raise ValueError(f"max_rejections={max_rejections!r} must be a number >= 0 and < {MAX_REJECTIONS}")
    return float(max_rejections)


def allowed_rejections(views: Tensor, max_rejections: float) -> Tensor:
    """``(N,)`` int64 ``floor(max_rejections * views)``: how many of the ``views`` ``(N,)``
    photos that see a point may put it outside their masks (a hair of slack keeps 0.1 * 10
    at 1 in floating point)."""
    return torch.floor(views.to(torch.float64) * float(max_rejections) + 1e-9).to(torch.int64)


def tolerant_field(lateral: Tensor, views: Tensor, max_rejections: float) -> Tensor:
    """The hull's field with rejections allowed: ``(K, N)`` per-photo lateral distances
    (``-inf`` where the photo does not see the point) and ``(N,)`` view counts -> ``(N,)`` the
    (k+1)-th largest distance over the photos, ``k = allowed_rejections(views, max_rejections)``
    (k < views for ``max_rejections < 0.5``, so a photo that sees the point gives it).

    ``max_rejections = 0``: the maximum (the strict intersection of the cones), exactly.
    """
    if max_rejections <= 0:
        return lateral.max(dim=0).values
    allowed = allowed_rejections(views, max_rejections).to(lateral.device)
    most = min(int(allowed.max()) + 1 if allowed.numel() else 1, lateral.shape[0])
    largest = lateral.topk(most, dim=0).values                                              # (most, N), descending
    return largest.gather(0, allowed.clamp_max(most - 1).unsqueeze(0)).squeeze(0)


class _Projector:
    """Evaluates the hull's field and view counts at arbitrary points, chunked.

    The projection is folded into one ``(K, 3, 4)`` float32 matrix per photo, relative to a
    centre near the points (so float32 keeps its precision in any world frame), whose rows
    give the normalised grid_sample coordinates times depth and the depth itself.
    ``maps``: precomputed ``mask_distance_maps(masks, subpixel_sigma)`` ``(K, H, W)``, or None.
    """

    def __init__(self, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor, min_views: int,
                 centre: Optional[Tensor] = None, subpixel_sigma: float = 1.0, max_rejections: float = 0.0,
                 maps: Optional[Tensor] = None):
        _check_inputs(masks, intrinsics, world_to_camera)
        self.device = masks.device
        self.count, self.height, self.width = masks.shape
        self.min_views = int(min_views)
        self.max_rejections = check_max_rejections(max_rejections)
        if maps is None:
            maps = mask_distance_maps(masks, subpixel_sigma)
        elif tuple(maps.shape) != tuple(masks.shape):
            raise ValueError(f"maps must be {tuple(masks.shape)} like the masks, got {tuple(maps.shape)}")
        self.maps = maps.to(self.device, torch.float32).unsqueeze(1)                           # (K, 1, H, W)
        self._intrinsics = intrinsics.detach().to(self.device, torch.float64)
        self._pose = world_to_camera.detach().to(self.device, torch.float64)
        self.chunk = max(1024, _MAX_PAIRS // max(1, self.count))
        self.recentre(torch.zeros(3, dtype=torch.float64) if centre is None else centre)

    def recentre(self, centre: Tensor) -> None:
        """Points passed to ``evaluate`` are taken relative to ``centre`` (world frame)."""
        self.centre = torch.as_tensor(centre, dtype=torch.float64).reshape(3).to(self.device)
        projection = self._intrinsics @ self._pose[:, :3, :]                                  # (K, 3, 4)
        projection = torch.cat([projection[:, :, :3], (projection[:, :, :3] @ self.centre + projection[:, :, 3])
                                .unsqueeze(-1)], dim=-1)
        depth_row = projection[:, 2]
        folded = torch.stack([projection[:, 0] * (2.0 / self.width) - depth_row,
                              projection[:, 1] * (2.0 / self.height) - depth_row,
                              depth_row], dim=1)
        # divided by the focal length: then the depth row gives depth / focal, the lateral
        # size of a pixel, and the other two rows the grid_sample coordinates times it
        focal = 0.5 * (self._intrinsics[:, 0, 0] + self._intrinsics[:, 1, 1])
        self._rows = (folded / focal[:, None, None]).reshape(-1, 4).to(torch.float32)          # (3K, 4)

    def evaluate(self, points: Tensor, band: float) -> Tuple[Tensor, Tensor]:
        """Field (float32, clamped to +-band) and view counts (int16) at ``points`` ``(N, 3)``
        given relative to ``self.centre``."""
        field = torch.empty(points.shape[0], dtype=torch.float32, device=self.device)
        views = torch.empty(points.shape[0], dtype=torch.int16, device=self.device)
        for start in range(0, points.shape[0], self.chunk):
            stop = min(start + self.chunk, points.shape[0])
            field[start:stop], views[start:stop] = self._evaluate(points[start:stop], band)
        return field, views

    def rejections(self, points: Tensor) -> Tuple[Tensor, Tensor]:
        """At ``points`` ``(N, 3)`` (relative to ``self.centre``): ``(N,)`` int16 how many photos
        that see each point put it outside (or on) their mask's outline, and ``(K,)`` int64 how
        many of the points each photo puts outside."""
        per_point = torch.empty(points.shape[0], dtype=torch.int16, device=self.device)
        per_photo = torch.zeros(self.count, dtype=torch.int64, device=self.device)
        for start in range(0, points.shape[0], self.chunk):
            stop = min(start + self.chunk, points.shape[0])
            rejected = self._lateral(points[start:stop])[0] >= 0                                  # (K, n); -inf: unseen
            per_point[start:stop] = rejected.sum(dim=0, dtype=torch.int16)
            per_photo += rejected.sum(dim=1)
        return per_point, per_photo

    def _lateral(self, points: Tensor) -> Tuple[Tensor, Tensor]:
        """``(K, N)`` float32 signed lateral distance (world units) of ``points`` ``(N, 3)`` to each
        photo's silhouette cone, ``-inf`` where the photo does not frame the point, and the
        ``(K, N)`` bool ``inside_frame``."""
        count = self.count
        rows = torch.addmm(self._rows[:, 3:4], self._rows[:, :3], points.to(torch.float32).T)   # (3K, N)
        rows = rows.view(count, 3, -1)              # per photo: x * z/f, y * z/f, z/f (x, y in [-1, 1])
        scaled_depth = rows[:, 2]
        inside_frame = (rows[:, 0].abs() < scaled_depth) & (rows[:, 1].abs() < scaled_depth)   # implies z > 0
        grid = rows[:, :2] / scaled_depth.clamp_min(1e-30).unsqueeze(1)                       # (K, 2, N)
        sampled = F.grid_sample(self.maps, grid.transpose(1, 2).unsqueeze(1), mode="bilinear",
                                padding_mode="border", align_corners=False)[:, 0, 0]          # (K, N) pixels
        return (sampled * scaled_depth).masked_fill_(~inside_frame, -math.inf), inside_frame  # world units

    def _evaluate(self, points: Tensor, band: float) -> Tuple[Tensor, Tensor]:
        lateral, inside_frame = self._lateral(points)
        views = inside_frame.sum(dim=0, dtype=torch.int16)
        field = tolerant_field(lateral, views, self.max_rejections)
        field = field.masked_fill_(views < self.min_views, band)
        return field.clamp_(-band, band), views


def _grid_points(origin: Tensor, voxel_size: float, index: Tensor, dims: Tuple[int, int, int]) -> Tensor:
    """World positions of the voxel centres with flat indices ``index``."""
    ny, nz = dims[1], dims[2]
    i = index // (ny * nz)
    j = (index // nz) % ny
    k = index % nz
    return origin + voxel_size * torch.stack([i, j, k], dim=-1).to(torch.float64)


def _grid_layout(bounds: Tensor, resolution: int) -> Tuple[Tensor, float, Tuple[int, int, int]]:
    bounds = bounds.to(torch.float64).cpu()
    extent = (bounds[1] - bounds[0]).clamp_min(0)
    longest = float(extent.max())
    if not longest > 0:
        raise ValueError(f"bounds must have positive extent, got {bounds.tolist()}")
    voxel = longest / resolution
    dims = tuple(max(1, int(math.ceil(float(e) / voxel - 1e-6))) for e in extent)
    centre = 0.5 * (bounds[0] + bounds[1])
    origin = centre - 0.5 * voxel * (torch.tensor(dims, dtype=torch.float64) - 1)
    return origin, voxel, dims


def _upsample(tensor: Tensor, dims: Tuple[int, int, int]) -> Tensor:
    """Each cell of a coarse grid repeated 2x2x2, cropped to ``dims``."""
    for axis in range(3):
        tensor = tensor.repeat_interleave(2, dim=axis)
    return tensor[:dims[0], :dims[1], :dims[2]].contiguous()


def _neighbourhood_differs(values: Tensor) -> Tensor:
    """True where a cell's 3x3x3 neighbourhood holds more than one value."""
    volume = values.to(torch.float32)[None, None]
    return (F.max_pool3d(volume, 3, 1, 1) != -F.max_pool3d(-volume, 3, 1, 1))[0, 0]


def _carve_grid(projector: _Projector, bounds: Tensor, resolution: int, hierarchical: bool = True,
                coarsest: int = 16) -> HullGrid:
    """Carve the box at ``resolution``. Hierarchically: evaluate a coarse grid, then at each
    finer level only the children of cells the surface may pass near (the field is about
    1-Lipschitz, so a cell whose |field| exceeds its half-diagonal plus the clamping band,
    with no sign or view-count change around it, lies wholly on one side), which leaves a
    narrow band around the surface to evaluate at full resolution."""
    origin, voxel, dims = _grid_layout(bounds, resolution)
    centre = 0.5 * (bounds[0] + bounds[1]).to(torch.float64)
    projector.recentre(centre)
    device = projector.device
    band = _BAND_VOXELS * voxel
    levels = 0
    while hierarchical and max(dims) / 2 ** (levels + 1) >= coarsest:
        levels += 1
    field = views = unsettled = None
    for level in range(levels, -1, -1):
        scale = 2 ** level
        level_dims = tuple(int(math.ceil(n / scale)) for n in dims)
        cell = voxel * scale
        level_origin = (origin + 0.5 * (scale - 1) * voxel - centre).to(device)
        if field is None:
            field = torch.empty(level_dims, dtype=torch.float32, device=device)
            views = torch.empty(level_dims, dtype=torch.int16, device=device)
            todo = torch.arange(field.numel(), device=device)
        else:
            field, views = _upsample(field, level_dims), _upsample(views, level_dims)
            todo = _upsample(unsettled, level_dims).reshape(-1).nonzero().squeeze(-1)
        if todo.numel():
            values, counts = projector.evaluate(_grid_points(level_origin, cell, todo, level_dims),
                                                band if level == 0 else math.inf)
            field.view(-1)[todo] = values
            views.view(-1)[todo] = counts
        if level > 0:
            evaluated = torch.zeros(field.numel(), dtype=torch.bool, device=device)
            evaluated[todo] = True
            margin = 1.25 * 0.5 * math.sqrt(3.0) * cell + band
            unsettled = evaluated.view(level_dims) & ((field.abs() <= margin) | _neighbourhood_differs(field < 0)
                                                      | _neighbourhood_differs(views))
    field = field.clamp_(-band, band)
    return HullGrid(field < 0, field, views, origin, voxel, bounds.to(torch.float64).cpu())


def carve(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor, bounds: Optional[Tensor] = None,
          resolution: int = 128, min_views: int = 1, coarse_resolution: int = 32,
          narrow_band: bool = True, subpixel_sigma: float = 1.0, max_rejections: float = 0.0,
          distance_maps: Optional[Tensor] = None) -> HullGrid:
    """The visual hull of ``masks`` on a voxel grid.

    Args:
        masks: ``(K, H, W)`` bool, True on the object.
        intrinsics: ``(K, 3, 3)`` pinhole calibration (pixel centres at +0.5).
        world_to_camera: ``(K, 4, 4)`` OpenCV poses.
        bounds: ``(2, 3)`` box to carve (min corner, max corner); None: from the masks
            (``estimate_bounds``).
        resolution: voxels along the longest side of the box.
        min_views: a voxel seen by fewer photos than this is outside.
        coarse_resolution: grid of the bounds estimate.
        narrow_band: settle the voxels far from the surface on coarser grids (octree-like,
            from ~16^3 up) and evaluate only a narrow band around the surface at full
            resolution: the same grid up to the field's clamping, much faster at 256^3.
        subpixel_sigma: blur (pixels) that locates the masks' outlines to sub-pixel accuracy
            (``mask_distance_maps``); 0 keeps the binary staircase.
        max_rejections: fraction in [0, 0.5) of the photos that see a voxel allowed to put it
            outside their masks (``tolerant_field``); 0: the strict intersection.
        distance_maps: ``mask_distance_maps(masks, subpixel_sigma)`` ``(K, H, W)`` when already
            computed (e.g. to reuse for ``tolerated_voxels``); None: computed here.
    Returns:
        a ``HullGrid`` (occupancy, signed field, view counts, origin, voxel size, bounds).
    """
    _check_inputs(masks, intrinsics, world_to_camera)
    intrinsics, world_to_camera = intrinsics.to(masks.device), world_to_camera.to(masks.device)
    if resolution < 2:
        raise ValueError(f"resolution must be at least 2, got {resolution}")
    projector = _Projector(masks, intrinsics, world_to_camera, min_views, subpixel_sigma=subpixel_sigma,
                           max_rejections=max_rejections, maps=distance_maps)
    if bounds is None:
        bounds = _estimate_bounds(projector, masks, intrinsics, world_to_camera, coarse_resolution, resolution)
    bounds = torch.as_tensor(bounds, dtype=torch.float64).reshape(2, 3).cpu()
    return _carve_grid(projector, bounds, resolution, hierarchical=narrow_band)


def tolerated_voxels(grid: HullGrid, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                     subpixel_sigma: float = 1.0, distance_maps: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """What a tolerant hull (``carve(..., max_rejections > 0)``) kept that the strict one would not.

    Args:
        grid: a carved (possibly cleaned) ``HullGrid``.
        masks, intrinsics, world_to_camera, subpixel_sigma, distance_maps: as given to ``carve``.
    Returns:
        ``(X, Y, Z)`` bool: occupied voxels whose centre some photo that sees it puts outside
        (or on) its mask's outline, i.e. inside only thanks to the tolerance; and ``(K,)``
        int64: how many of those voxels each photo puts outside.
    """
    _check_inputs(masks, intrinsics, world_to_camera)
    projector = _Projector(masks, intrinsics.to(masks.device), world_to_camera.to(masks.device), 0,
                           subpixel_sigma=subpixel_sigma, maps=distance_maps)
    centre = 0.5 * (grid.bounds[0] + grid.bounds[1]).to(torch.float64)
    projector.recentre(centre)
    occupancy = grid.occupancy.to(projector.device)
    index = occupancy.reshape(-1).nonzero().squeeze(-1)
    points = _grid_points((grid.origin - centre).to(projector.device), grid.voxel_size, index, grid.shape)
    per_point, per_photo = projector.rejections(points)
    tolerated = torch.zeros(occupancy.numel(), dtype=torch.bool, device=projector.device)
    tolerated[index] = per_point > 0
    return tolerated.view(grid.shape).to(grid.occupancy.device), per_photo.cpu()


# ----------------------------------------------------------------------------------------------
# bounds

def _centroid_rays(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor):
    """Camera centres, unit directions of the rays through the mask centroids, the mask
    radius in pixels (farthest object pixel from the centroid) and which photos have pixels."""
    masks64 = masks.to(torch.float64)
    height, width = masks.shape[1:]
    ys = torch.arange(height, dtype=torch.float64, device=masks.device) + 0.5
    xs = torch.arange(width, dtype=torch.float64, device=masks.device) + 0.5
    area = masks64.sum(dim=(1, 2))
    has = area > 0
    safe = area.clamp_min(1)
    cx = (masks64.sum(dim=1) * xs).sum(dim=1) / safe
    cy = (masks64.sum(dim=2) * ys).sum(dim=1) / safe
    # farthest object pixel from the centroid, from the mask's bounding box corners
    rows, cols = masks.any(dim=2), masks.any(dim=1)
    big = torch.tensor(1e9, dtype=torch.float64, device=masks.device)
    top = torch.where(rows, ys, big).min(dim=1).values - 0.5
    bottom = torch.where(rows, ys, -big).max(dim=1).values + 0.5
    left = torch.where(cols, xs, big).min(dim=1).values - 0.5
    right = torch.where(cols, xs, -big).max(dim=1).values + 0.5
    radius = torch.sqrt(torch.maximum((cx - left) ** 2, (right - cx) ** 2)
                        + torch.maximum((cy - top) ** 2, (bottom - cy) ** 2))
    rotation = world_to_camera[:, :3, :3].to(torch.float64)
    centres = camera_centres(world_to_camera.to(torch.float64))
    pixel = torch.stack([cx, cy, torch.ones_like(cx)], dim=-1)
    local = torch.linalg.solve(intrinsics.to(torch.float64), pixel.unsqueeze(-1)).squeeze(-1)
    directions = (rotation.transpose(1, 2) @ local.unsqueeze(-1)).squeeze(-1)
    directions = directions / directions.norm(dim=-1, keepdim=True)
    return centres, directions, radius, has


def _closest_point_to_rays(centres: Tensor, directions: Tensor) -> Tensor:
    eye = torch.eye(3, dtype=torch.float64, device=centres.device)
    projectors = eye - directions.unsqueeze(-1) * directions.unsqueeze(-2)        # (K, 3, 3)
    system = projectors.sum(0)
    rhs = (projectors @ centres.unsqueeze(-1)).sum(0).squeeze(-1)
    return torch.linalg.lstsq(system.cpu(), rhs.cpu().unsqueeze(-1)).solution.squeeze(-1).to(centres.device)


def _initial_box(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor) -> Tensor:
    centres, directions, radius_px, has = _centroid_rays(masks, intrinsics, world_to_camera)
    if int(has.sum()) < 2:
        raise VisualHullError(f"the visual hull needs object pixels in at least 2 masks; {int(has.sum())} of "
                              f"{len(masks)} masks have any")
    centres, directions, radius_px = centres[has], directions[has], radius_px[has]
    intrinsics, world_to_camera = intrinsics[has], world_to_camera[has]
    point = _closest_point_to_rays(centres, directions)
    depth = (world_to_camera[:, :3, :3].to(torch.float64) @ point + world_to_camera[:, :3, 3].to(torch.float64))[:, 2]
    focal = 0.5 * (intrinsics[:, 0, 0] + intrinsics[:, 1, 1]).to(torch.float64)
    front = depth > 0
    if not bool(front.any()):
        raise VisualHullError("the rays through the mask centroids meet behind the cameras: "
                              "check that the poses are world-to-camera (COLMAP) and the masks belong to them")
    radius = float((radius_px[front] * depth[front] / focal[front]).max())
    # never beyond the closest camera: the object lies in front of every camera
    nearest = float((centres - point).norm(dim=-1).min())
    radius = min(1.5 * radius, 0.95 * nearest) if nearest > 0 else 1.5 * radius
    return torch.stack([point - radius, point + radius]).cpu()


def _estimate_bounds(projector: _Projector, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                     coarse_resolution: int, resolution: int, passes: int = 6) -> Tensor:
    box = _initial_box(masks, intrinsics, world_to_camera)
    # the box grows at most to the cameras' bounding box: what lies beyond every camera is
    # a cone seen by few photos, not the object
    centres = camera_centres(world_to_camera.to(torch.float64).cpu())
    limit = torch.stack([torch.minimum(centres.min(0).values, box[0]), torch.maximum(centres.max(0).values, box[1])])
    for attempt in range(passes):
        grid = _carve_grid(projector, box, coarse_resolution, hierarchical=False)
        # every point of the hull is within half a voxel (per axis) of a voxel centre whose
        # field is below the half-diagonal (the field is ~1-Lipschitz)
        maybe = grid.field < 0.5 * math.sqrt(3.0) * grid.voxel_size
        if not bool(maybe.any()):
            return box
        touches = [bool(maybe[0].any()), bool(maybe[-1].any()), bool(maybe[:, 0].any()),
                   bool(maybe[:, -1].any()), bool(maybe[:, :, 0].any()), bool(maybe[:, :, -1].any())]
        occupied = maybe.nonzero().cpu().to(torch.float64)
        low = grid.origin + grid.voxel_size * occupied.min(0).values
        high = grid.origin + grid.voxel_size * occupied.max(0).values
        pad = 0.5 * grid.voxel_size + 2.0 * float((high - low).max()) / max(resolution - 4, 1)
        tight = torch.stack([low - pad, high + pad])
        if any(touches) and attempt < passes - 1:
            extent = box[1] - box[0]
            new_box = tight.clone()
            grown = False
            for axis in range(3):       # grow the sides the hull runs into, up to the limit
                if touches[2 * axis]:
                    new_box[0, axis] = max(float(box[0, axis] - 0.5 * extent[axis]), float(limit[0, axis]))
                    grown |= bool(new_box[0, axis] < box[0, axis])
                if touches[2 * axis + 1]:
                    new_box[1, axis] = min(float(box[1, axis] + 0.5 * extent[axis]), float(limit[1, axis]))
                    grown |= bool(new_box[1, axis] > box[1, axis])
            if grown:
                box = new_box
                continue
            tight = torch.stack([torch.maximum(tight[0], box[0]), torch.minimum(tight[1], box[1])])
        converged = bool(((tight - box).abs() <= 0.05 * float((tight[1] - tight[0]).max())).all())
        box = tight
        if converged:
            break
    return box


def estimate_bounds(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor, coarse_resolution: int = 32,
                    resolution: int = 128, min_views: int = 1, subpixel_sigma: float = 1.0,
                    max_rejections: float = 0.0) -> Tensor:
    """``(2, 3)`` float64 box around the visual hull, padded by 2 voxels of a ``resolution`` grid.

    The rays through the mask centroids meet (least squares) near the object; the masks'
    extents times depth / focal give its size. A coarse carve (``coarse_resolution``) in
    that box gives the hull's bounding box; where the hull runs into the box the box grows
    that way, else it shrinks to the hull and is carved again, until it settles (6 passes
    at most). ``max_rejections``: as in ``carve``, the box of the tolerant hull.
    """
    intrinsics, world_to_camera = intrinsics.to(masks.device), world_to_camera.to(masks.device)
    projector = _Projector(masks, intrinsics, world_to_camera, min_views, subpixel_sigma=subpixel_sigma,
                           max_rejections=max_rejections)
    return _estimate_bounds(projector, masks, intrinsics, world_to_camera, coarse_resolution, resolution)


# ----------------------------------------------------------------------------------------------
# cleaning and surfaces

def remove_small_components(grid: HullGrid, fraction: float) -> HullGrid:
    """Drop connected pieces of the hull (6-connected voxels) with fewer than ``fraction``
    times the voxels of the largest piece."""
    from scipy.ndimage import label

    if fraction <= 0 or not bool(grid.occupancy.any()):
        return grid
    labels, count = label(grid.occupancy.cpu().numpy())
    if count <= 1:
        return grid
    sizes = np.bincount(labels.ravel())[1:]
    keep = np.concatenate([[False], sizes >= fraction * sizes.max()])
    kept = torch.from_numpy(keep[labels]).to(grid.occupancy.device)
    band = _BAND_VOXELS * grid.voxel_size
    field = torch.where(kept | ~grid.occupancy, grid.field, torch.full_like(grid.field, band))
    # voxels next to a removed piece keep their (positive) field: the piece's surface goes away
    return grid._replace(occupancy=grid.occupancy & kept, field=field)


def hull_surface(grid: HullGrid, sigma: float = 0.0, source: str = "field") -> Tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the hull, in world coordinates, faces counter-clockwise from outside.

    Args:
        grid: a carved ``HullGrid``.
        sigma: Gaussian smoothing (in voxels) of the volume before marching cubes.
        source: ``field`` (the signed distance, level 0: sub-voxel accurate) or
            ``occupancy`` (the 0/1 voxels, level 0.5).
    Returns:
        float64 vertices ``(V, 3)`` and int64 faces ``(F, 3)``. The volume is padded with
        one layer of outside voxels, so a hull cut by the grid's box is closed by the box.
    """
    from scipy.ndimage import gaussian_filter
    from skimage.measure import marching_cubes

    if source == "field":
        band = _BAND_VOXELS * grid.voxel_size
        volume = np.pad(grid.field.cpu().numpy().astype(np.float32), 1, constant_values=band)
        level = 0.0
    elif source == "occupancy":
        volume = np.pad(grid.occupancy.cpu().numpy().astype(np.float32), 1, constant_values=0.0)
        level = 0.5
    else:
        raise ValueError(f"source={source!r}; choose field or occupancy")
    if sigma > 0:
        volume = gaussian_filter(volume, sigma, mode="nearest")
    if not (volume.min() < level < volume.max()):
        raise VisualHullError(f"the visual hull has no surface on its {tuple(grid.shape)} grid "
                              f"({int(grid.occupancy.sum())} voxels inside)")
    vertices, faces, _, _ = marching_cubes(volume, level, spacing=(grid.voxel_size,) * 3, allow_degenerate=False)
    vertices = vertices.astype(np.float64) + (grid.origin.numpy() - grid.voxel_size)
    faces = faces.astype(np.int64)
    return vertices, orient_outward(vertices, faces)
