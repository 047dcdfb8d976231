"""Exposure handling: dividing out exposure, merging brackets into radiance, grouping photos
into brackets, and the response curve of 8-bit cameras (inverse sRGB, or recovered from a
bracket by Debevec and Malik's method through OpenCV)."""
from __future__ import annotations

import re
from datetime import datetime
from typing import List, Optional, Sequence

import numpy as np

__all__ = ["merge_exposures", "group_brackets", "name_sequence", "recover_response", "apply_response",
           "srgb_response", "clip_level", "clip_level_text", "CLIP_PLATEAU_PIXELS", "CLIP_BAND"]

CLIP_PLATEAU_PIXELS = 16  # pixels at exactly a float image's maximum that make it a clip level (clip_level)
CLIP_BAND = 2.0 ** -9     # clip_level's band below the maximum (relative): 2 to 4 steps of a half float


def name_sequence(name: str) -> tuple[str, Optional[int]]:
    """A file name split into its prefix and trailing frame number: ``IMG_2601.jpg`` -> ``("IMG_", 2601)``."""
    stem = name.rsplit(".", 1)[0]
    match = re.match(r"^(.*?)(\d+)$", stem)
    return (match.group(1), int(match.group(2))) if match else (stem, None)


def group_brackets(names: Sequence[str], timestamps: Sequence[Optional[datetime]],
                   exposure_times: Sequence[Optional[float]], exposures: Sequence[float],
                   max_gap_seconds: float = 2.0) -> List[List[str]]:
    """Group photos of one pose into brackets, from their timestamps and name sequence.

    Photos sorted by (timestamp, name) join the previous one's group when all hold: both have
    a timestamp and the later starts at most ``max_gap_seconds`` after the earlier ended
    (timestamp + exposure time; EXIF stamps are whole seconds); when both names end in frame
    numbers, they share the prefix and the numbers are consecutive; and the exposure differs
    from every exposure already in the group (a repeated exposure starts a new pose).

    Args:
        names, timestamps, exposure_times (seconds, None if unknown), exposures (relative): ``(K,)``.
    Returns:
        groups of names, each in capture order; singletons for photos that join nothing.
    """
    far = datetime.max
    order = sorted(range(len(names)), key=lambda i: (timestamps[i] or far, names[i]))
    groups: List[List[int]] = []
    for i in order:
        if groups and _continues(groups[-1], i, names, timestamps, exposure_times, exposures, max_gap_seconds):
            groups[-1].append(i)
        else:
            groups.append([i])
    return [[names[i] for i in group] for group in groups]


def _continues(group: List[int], i: int, names, timestamps, exposure_times, exposures, max_gap) -> bool:
    last = group[-1]
    if timestamps[i] is None or timestamps[last] is None:
        return False
    gap = (timestamps[i] - timestamps[last]).total_seconds() - (exposure_times[last] or 0.0)
    if gap > max_gap:
        return False
    (prefix_a, number_a), (prefix_b, number_b) = name_sequence(names[last]), name_sequence(names[i])
    if number_a is not None and number_b is not None and (prefix_a != prefix_b or number_b != number_a + 1):
        return False
    return all(abs(exposures[i] - exposures[j]) > 0.01 * max(exposures[i], exposures[j]) for j in group)


def srgb_response() -> np.ndarray:
    """``(256, 3)`` the inverse sRGB curve as a response table: code value -> linear value."""
    from svflash.io.images import srgb_to_linear

    return np.repeat(srgb_to_linear(np.arange(256) / 255.0)[:, None], 3, axis=1)


def recover_response(images: np.ndarray, exposures: np.ndarray, samples: int = 400,
                     smoothness: float = 50.0) -> np.ndarray:
    """The response of an 8-bit camera from one bracket (Debevec and Malik 1997, OpenCV's
    ``CalibrateDebevec`` on a regular grid of ``samples`` pixels, smoothness ``lambda``).

    The curve's scale is free; each channel is scaled so code 128 maps to the inverse sRGB of
    128 (as OpenCV fixes g(128) = 0 per channel), and made monotone by a running maximum.

    Args:
        images: ``(E, H, W, 3)`` uint8 RGB photos of one static scene.
        exposures: ``(E,)`` exposure times (or relative exposures), positive.
    Returns:
        ``(256, 3)`` linear value per code value and channel (monotone non-decreasing).
    """
    import cv2

    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"recover_response needs (E, H, W, 3) uint8 photos, got {images.shape} {images.dtype}")
    calibrate = cv2.createCalibrateDebevec(samples=samples, lambda_=smoothness, random=False)
    bgr = [np.ascontiguousarray(image[..., ::-1]) for image in images]
    curve = calibrate.process(bgr, np.asarray(exposures, dtype=np.float32))[:, 0, ::-1].astype(np.float64)
    curve = np.maximum.accumulate(np.maximum(curve, 0.0), axis=0)  # enforce monotone (noise at the ends)
    return curve * (srgb_response()[128] / np.maximum(curve[128], 1e-12))


def apply_response(codes: np.ndarray, response: np.ndarray) -> np.ndarray:
    """Linear values ``(H, W, 3)`` of uint8 ``codes`` ``(H, W, 3)`` through a ``(256, 3)`` response."""
    codes = np.asarray(codes)
    return np.stack([response[codes[..., c], c] for c in range(codes.shape[-1])], axis=-1).astype(np.float32)


def clip_level(image: np.ndarray, min_pixels: int = CLIP_PLATEAU_PIXELS) -> Optional[float]:
    """The level a float image ``(H, W, C)`` (or ``(H, W)``) was clipped at, or None.

    It is the image's maximum M when at least ``min_pixels`` pixels reach exactly M (in any
    channel) and they outnumber the pixels whose brightest channel lies in the band just below,
    ``[M (1 - CLIP_BAND), M)``: a flat top. A clipped source (a JPEG or TIFF converted to EXR, a
    clamping renderer) is flat at its clip level, typically 1.0, with every pixel that was
    above it; genuine float radiance almost never repeats its exact maximum, and where it does
    (a smooth peak stored as half floats, whose top step can hold a few dozen pixels at 2048²)
    each step below holds about as many. None for a maximum <= 0 (a black image) or not finite.
    """
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[..., None]
    if image.size == 0:
        return None
    brightest = image.max(axis=-1)
    peak = brightest.max()
    if not (np.isfinite(peak) and peak > 0):
        return None
    plateau = int(np.count_nonzero(brightest == peak))
    below = int(np.count_nonzero((brightest < peak) & (brightest >= peak * (1.0 - CLIP_BAND))))
    return float(peak) if plateau >= min_pixels and plateau > below else None


def clip_level_text(level: float) -> str:
    """A clip level for a message: 4 significant digits, ``1.0`` rather than ``1``."""
    return str(float(f"{level:.4g}"))


def merge_exposures(images: np.ndarray, exposures: np.ndarray, saturation: float = 0.99,
                    black: float = 0.002, saturated: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
    """Merge a bracket of linear images of one view into radiance (Debevec-Malik style).

    Each sample's radiance estimate is value / exposure, weighted by a hat function of the
    value: zero at or above ``saturation`` (clipped), and a token 1e-6 below ``black``
    (noise-dominated, used only where no better sample exists, e.g. a truly dark pixel).

    Args:
        images: ``(E, H, W, C)`` linear pixel values in [0, 1] (before dividing out exposure).
        exposures: ``(E,)`` relative exposures (time x gain), positive.
        saturated: optional ``(E, H, W)`` bool, samples known to be clipped (e.g. a RAW's
            mask), excluded like those at or above ``saturation``.
    Returns:
        radiance ``(H, W, C)`` and confidence ``(H, W)``: 1 where at least one sample was
        unsaturated, 0 where every sample was saturated (there the least-exposed sample's
        clipped value is used).
    """
    images = np.asarray(images, dtype=np.float64)
    exposures = np.asarray(exposures, dtype=np.float64).reshape(-1, 1, 1, 1)
    brightest = images.max(axis=-1, keepdims=True)
    unsaturated = brightest < saturation
    if saturated is not None:
        unsaturated = unsaturated & ~np.asarray(saturated, bool)[..., None]
    dark = images.min(axis=-1, keepdims=True) < black
    if np.isfinite(saturation):
        middle = 0.5 * (saturation + black)
        hat = 1.0 - np.abs(brightest - middle) / (0.5 * (saturation - black))
    else:  # float input (EXR) has no clipping level: every sample above black counts alike
        hat = np.ones_like(brightest)
    weight = np.where(unsaturated, np.where(dark, 1e-6, np.clip(hat, 1e-3, None)), 0.0)
    total = weight.sum(axis=0)
    estimate = (weight * images / exposures).sum(axis=0) / np.maximum(total, 1e-12)
    fallback = images[np.argmin(exposures.ravel())] / exposures.ravel().min()
    radiance = np.where(total > 0, estimate, fallback)
    confidence = (total[..., 0] > 0).astype(np.float32)
    return radiance.astype(np.float32), confidence.astype(np.float32)
