"""Similarities between SfM frames: Umeyama alignment of matched points, and scaling a
COLMAP model to capture units."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from svflash.geometry.sfm import SfMError

__all__ = ["similarity_transform", "scale_to_camera_distance"]


def similarity_transform(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama's similarity ``(scale, rotation (3, 3), translation (3,))`` minimising
    ``Σ |s R source_i + t − target_i|²`` for matched points ``(N, 3)`` (N >= 3, not collinear):
    e.g. SfM camera centres onto known ones, to compare a reconstruction with ground truth."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    mean_source, mean_target = source.mean(0), target.mean(0)
    a, b = source - mean_source, target - mean_target
    u, d, vt = np.linalg.svd(b.T @ a / len(source))
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u @ vt))
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / (a ** 2).sum(1).mean())
    return scale, rotation, mean_target - scale * rotation @ mean_source


def scale_to_camera_distance(model_dir: str | Path, camera_distance: float) -> float:
    """Scale a COLMAP model in place so that the mean distance from the camera centres to the
    median of its 3D points is ``camera_distance`` (capture units); returns the factor.

    SfM recovers poses only up to a similarity; the flash offset (flash.yaml, in capture
    units, camera frame) and the 1/d² falloff need the scene in those units, so one measured
    length fixes it: here the typical camera-to-object distance (a tape measure suffices:
    an error of x% in it scales the flash offset by x%).
    """
    import pycolmap

    if camera_distance <= 0:
        raise SfMError(f"camera_distance={camera_distance} must be positive (capture units)")
    reconstruction = pycolmap.Reconstruction(str(model_dir))
    centres = np.array([image.projection_center() for image in reconstruction.images.values() if image.has_pose])
    points = np.array([point.xyz for point in reconstruction.points3D.values()])
    if len(centres) == 0 or len(points) == 0:
        raise SfMError(f"{model_dir}: the SfM model has no posed photos or no 3D points to scale")
    current = float(np.linalg.norm(centres - np.median(points, axis=0), axis=1).mean())
    factor = camera_distance / current
    reconstruction.transform(pycolmap.Sim3d(factor, pycolmap.Rotation3d(), np.zeros(3)))
    reconstruction.write_text(str(model_dir))
    return factor
