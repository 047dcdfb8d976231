"""Camera intrinsics from checkerboard photos (Zhang's method, OpenCV) and board poses.

Corners are found by ``cv2.findChessboardCorners`` and refined by ``cv2.cornerSubPix``;
``cv2.calibrateCamera`` estimates K and the distortion (k1, k2, p1, p2, k3). Lengths are in
millimetres: the board's inner corners are the object points ``(i * square, j * square, 0)``.
"""
from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from svflash.errors import UserError

__all__ = ["CalibrationError", "Intrinsics", "parse_pattern", "list_photos", "read_grey", "board_points",
           "find_corners", "calibrate_intrinsics", "board_pose", "colmap_matrix", "pixel_rays", "to_uint8"]


class CalibrationError(UserError, ValueError):
    """Calibration photos that cannot be used (no board, no ball, too few lines)."""


@dataclass(frozen=True)
class Intrinsics:
    """A calibrated camera.

    Attributes:
        matrix: ``(3, 3)`` K (fx, fy, cx, cy in pixels).
        distortion: ``(5,)`` OpenCV k1, k2, p1, p2, k3.
        rms_px: RMS reprojection error over all corners (pixels).
        per_photo_rms_px: RMS per photo, in the order of ``photos``.
        photos: the photo paths used.
        width, height: image size.
    """
    matrix: np.ndarray
    distortion: np.ndarray
    rms_px: float
    per_photo_rms_px: Tuple[float, ...]
    photos: Tuple[str, ...]
    width: int
    height: int

    def as_dict(self) -> dict:
        return {"matrix_opencv": self.matrix.tolist(), "matrix_colmap": colmap_matrix(self.matrix).tolist(),
                "distortion": self.distortion.tolist(), "rms_px": self.rms_px,
                "per_photo_rms_px": dict(zip(self.photos, self.per_photo_rms_px)),
                "width": self.width, "height": self.height}


def parse_pattern(text: str) -> Tuple[int, int]:
    """``"9x6"`` -> ``(9, 6)`` inner corners (columns, rows)."""
    parts = str(text).lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts) or min(int(p) for p in parts) < 2:
        raise CalibrationError(f"pattern={text!r}: give the inner corners as COLUMNSxROWS, e.g. pattern=9x6")
    return int(parts[0]), int(parts[1])


def list_photos(where: str, key: str) -> List[Path]:
    """The image files of a folder or a glob, sorted; a clear error when there are none."""
    from svflash.io.images import IMAGE_SUFFIXES

    path = Path(where)
    files = sorted(path.iterdir()) if path.is_dir() else sorted(Path(p) for p in glob.glob(where))
    files = [f for f in files if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES]
    if not files:
        raise CalibrationError(f"{key}={where}: no photos found ({', '.join(IMAGE_SUFFIXES)}); "
                               "give a folder of photos or a glob such as 'DIR/*.jpg'")
    return files


def read_grey(path: str | Path) -> np.ndarray:
    """``(H, W)`` linear grey float in [0, 1] (8/16-bit images are decoded from sRGB)."""
    from svflash.io.images import read_image

    return read_image(path).mean(axis=-1)


def to_uint8(grey: np.ndarray) -> np.ndarray:
    """sRGB-encoded 8-bit copy of a linear grey image, for OpenCV's detectors."""
    from svflash.io.images import linear_to_srgb

    return np.round(linear_to_srgb(grey) * 255).astype(np.uint8)


def board_points(pattern: Tuple[int, int], square: float) -> np.ndarray:
    """``(columns * rows, 3)`` float32 object points in OpenCV's corner order."""
    columns, rows = pattern
    grid = np.mgrid[0:columns, 0:rows].T.reshape(-1, 2)
    return np.hstack([grid * square, np.zeros((len(grid), 1))]).astype(np.float32)


def find_corners(grey: np.ndarray, pattern: Tuple[int, int]) -> Optional[np.ndarray]:
    """``(columns * rows, 2)`` sub-pixel inner corners, or None when the board is not found."""
    import cv2

    image = to_uint8(grey)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(image, pattern, flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    grid = corners.reshape(pattern[1], pattern[0], 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=-1).min(),
                  np.linalg.norm(np.diff(grid, axis=1), axis=-1).min())
    half = int(np.clip(0.3 * spacing, 3, 15))          # the refinement window: about a third of a square
    corners = cv2.cornerSubPix(image, corners, (half, half), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


def _corners_or_error(path: Path, pattern: Tuple[int, int], key: str) -> Tuple[np.ndarray, Tuple[int, int]]:
    grey = read_grey(path)
    corners = find_corners(grey, pattern)
    if corners is None:
        raise CalibrationError(f"{path}: no checkerboard of {pattern[0]}x{pattern[1]} inner corners found; "
                               f"check pattern= (inner corners, columns x rows) or remove the photo from {key}")
    return corners, (grey.shape[1], grey.shape[0])


DISTORTION_FLAGS = {"none": ("CALIB_ZERO_TANGENT_DIST", "CALIB_FIX_K1", "CALIB_FIX_K2", "CALIB_FIX_K3"),
                    "radial": ("CALIB_ZERO_TANGENT_DIST", "CALIB_FIX_K3"),
                    "full": ("CALIB_FIX_K3",)}


def calibrate_intrinsics(files: Sequence[Path], pattern: Tuple[int, int], square: float, key: str = "checkerboard",
                         distortion: str = "radial", progress: bool = True) -> Intrinsics:
    """Zhang's calibration over ``files``. ``distortion``: ``none`` (a pinhole, for photos
    already undistorted, as the capture format wants), ``radial`` (k1, k2) or ``full``
    (k1, k2, p1, p2); k3 stays 0 (a few photos do not determine it)."""
    import cv2

    from svflash.progress import progress_bar

    objects, images, sizes = [], [], set()
    for path in progress_bar(files, "checkerboard corners", enabled=progress):
        corners, size = _corners_or_error(path, pattern, key)
        objects.append(board_points(pattern, square))
        images.append(corners.astype(np.float32).reshape(-1, 1, 2))
        sizes.add(size)
    if len(sizes) != 1:
        raise CalibrationError(f"{key}: photos have different sizes {sorted(sizes)}; use photos of one camera setting")
    if len(files) < 3:
        raise CalibrationError(f"{key}: {len(files)} checkerboard photo(s); Zhang's method needs at least 3 "
                               "views of the board at different tilts")
    width, height = sizes.pop()
    flags = 0
    for name in DISTORTION_FLAGS[distortion]:
        flags |= getattr(cv2, name)
    rms, matrix, distortion, rotations, translations = cv2.calibrateCamera(objects, images, (width, height), None,
                                                                            None, flags=flags)
    per_photo = []
    for obj, img, rvec, tvec in zip(objects, images, rotations, translations):
        projected, _ = cv2.projectPoints(obj, rvec, tvec, matrix, distortion)
        per_photo.append(float(np.sqrt(np.mean(np.sum((projected - img).reshape(-1, 2) ** 2, axis=1)))))
    return Intrinsics(matrix, distortion.reshape(-1)[:5], float(rms), tuple(per_photo), tuple(str(f) for f in files),
                      width, height)


def board_pose(corners: np.ndarray, pattern: Tuple[int, int], square: float, intrinsics: Intrinsics) -> np.ndarray:
    """``(4, 4)`` board-to-camera transform (millimetres) from the corners by ``cv2.solvePnP``."""
    import cv2

    ok, rvec, tvec = cv2.solvePnP(board_points(pattern, square), corners.reshape(-1, 1, 2), intrinsics.matrix,
                                  intrinsics.distortion, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError("solvePnP failed on the board corners")
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec.reshape(3)
    return pose


def colmap_matrix(matrix: np.ndarray) -> np.ndarray:
    """K in the capture format's pixel convention (centre of pixel (0, 0) at (0.5, 0.5))."""
    shifted = np.array(matrix, dtype=np.float64)
    shifted[0, 2] += 0.5
    shifted[1, 2] += 0.5
    return shifted


def pixel_rays(pixels: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """``(N, 3)`` unit camera-frame rays through pixel positions ``(N, 2)``, undistorted.

    Pixels are in OpenCV's convention (pixel (0, 0)'s centre at (0, 0)), as returned by
    ``findChessboardCorners`` and used throughout this package's calibration; the capture
    format (COLMAP) puts that centre at (0.5, 0.5), see ``colmap_matrix``."""
    import cv2

    points = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    normalised = cv2.undistortPoints(points, intrinsics.matrix, intrinsics.distortion).reshape(-1, 2)
    rays = np.hstack([normalised, np.ones((len(normalised), 1))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)
