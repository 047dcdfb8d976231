"""Exposure handling: dividing out exposure and merging brackets into radiance."""
from __future__ import annotations

import numpy as np

__all__ = ["merge_exposures"]


def merge_exposures(images: np.ndarray, exposures: np.ndarray, saturation: float = 0.99,
                    black: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Merge a bracket of linear images of one view into radiance (Debevec-Malik style).

    Each sample's radiance estimate is value / exposure, weighted by a hat function of the
    value: zero at or above ``saturation`` (clipped), and a token 1e-6 below ``black``
    (noise-dominated, used only where no better sample exists, e.g. a truly dark pixel).

    Args:
        images: ``(E, H, W, C)`` linear pixel values in [0, 1] (before dividing out exposure).
        exposures: ``(E,)`` relative exposures (time x gain), positive.
    Returns:
        radiance ``(H, W, C)`` and confidence ``(H, W)``: 1 where at least one sample was
        unsaturated, 0 where every sample was saturated (there the least-exposed sample's
        clipped value is used).
    """
    images = np.asarray(images, dtype=np.float64)
    exposures = np.asarray(exposures, dtype=np.float64).reshape(-1, 1, 1, 1)
    brightest = images.max(axis=-1, keepdims=True)
    unsaturated = brightest < saturation
    dark = images.min(axis=-1, keepdims=True) < black
    middle = 0.5 * (saturation + black)
    hat = 1.0 - np.abs(brightest - middle) / (0.5 * (saturation - black))
    weight = np.where(unsaturated, np.where(dark, 1e-6, np.clip(hat, 1e-3, None)), 0.0)
    total = weight.sum(axis=0)
    estimate = (weight * images / exposures).sum(axis=0) / np.maximum(total, 1e-12)
    fallback = images[np.argmin(exposures.ravel())] / exposures.ravel().min()
    radiance = np.where(total > 0, estimate, fallback)
    confidence = (total[..., 0] > 0).astype(np.float32)
    return radiance.astype(np.float32), confidence.astype(np.float32)
