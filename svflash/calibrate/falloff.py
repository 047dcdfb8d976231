"""The flash's angular falloff from photos of a white diffuse board carrying the checkerboard.

With the board pose from its corners (solvePnP) and the flash position known, a board
point X (camera frame) lit by the flash at F has the Lambertian value
``albedo · I(θ) · cos(θ_board) / d²`` with ``d = |X − F|``, ``θ_board`` the angle between the
board normal and ``F − X``, and θ the angle between ``X − F`` and the camera's +z axis. The
ratio ``value · d² / cos(θ_board)`` is then proportional to ``I(θ)`` on white pixels: the
board's margins and the white squares (away from their edges). The medians of the ratio
in angle bins, scaled to 1 at 0°, form the falloff table of ``flash.yaml``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence, Tuple

import numpy as np

from svflash.calibrate.intrinsics import CalibrationError, Intrinsics, board_pose, find_corners, pixel_rays, read_grey

__all__ = ["white_board_samples", "falloff_table", "fit_falloff_from_photos"]


def white_board_samples(grey: np.ndarray, board_to_camera: np.ndarray, intrinsics: Intrinsics,
                        flash: np.ndarray, pattern: Tuple[int, int], square: float, step: int = 2,
                        edge_fraction: float = 0.2) -> Tuple[np.ndarray, np.ndarray]:
    """Angles from the camera axis ``(N,)`` (radians) and falloff ratios ``(N,)`` of the white
    board pixels of one photo (every ``step``-th pixel)."""
    height, width = grey.shape
    ys, xs = np.mgrid[0:height:step, 0:width:step]
    pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    rays = pixel_rays(pixels, intrinsics)
    rotation, origin = board_to_camera[:3, :3], board_to_camera[:3, 3]
    normal = rotation[:, 2]
    depth = (normal @ origin) / (rays @ normal)
    points = rays * depth[:, None]                                  # camera frame, on the board plane
    board = (points - origin) @ rotation                            # board frame (u, v, 0)
    u, v = board[:, 0] / square, board[:, 1] / square
    columns, rows = pattern
    in_pattern = (u >= -1) & (u < columns) & (v >= -1) & (v < rows)
    parity = (np.floor(u) + np.floor(v)).astype(np.int64) % 2
    near_edge = (np.abs(u - np.round(u)) < edge_fraction) | (np.abs(v - np.round(v)) < edge_fraction)
    to_flash = flash[None] - points
    distance = np.linalg.norm(to_flash, axis=1)
    cos_board = np.abs(to_flash @ normal) / distance
    values = grey[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
    ratio = values * distance ** 2 / np.maximum(cos_board, 1e-6)
    angle = np.arccos(np.clip(-to_flash[:, 2] / distance, -1.0, 1.0))
    front = (depth > 0) & (values < 0.98)
    # which parity is white: the brighter median inside the pattern
    white_parity = int(np.median(ratio[front & in_pattern & ~near_edge & (parity == 1)]) >
                       np.median(ratio[front & in_pattern & ~near_edge & (parity == 0)]))
    squares = front & in_pattern & ~near_edge & (parity == white_parity)
    reference = np.median(ratio[squares])
    margin = front & ~in_pattern & ~((u >= -1 - edge_fraction) & (u < columns + edge_fraction) &
                                     (v >= -1 - edge_fraction) & (v < rows + edge_fraction))
    margin &= ratio > 0.25 * reference                               # off the board (dark) is not white
    usable = squares | margin
    return angle[usable], ratio[usable]


def falloff_table(angles: np.ndarray, ratios: np.ndarray, bins: int) -> Tuple[np.ndarray, np.ndarray]:
    """``(angles_deg, values)``: medians of ``ratios`` in ``bins`` equal angle bins up to the
    largest angle seen, with 0° prepended (extrapolated as a + b·angle² from the first three bins)
    and everything scaled to 1 there."""
    if len(angles) < 10 * bins:
        raise CalibrationError(f"only {len(angles)} white board pixels for {bins} falloff bins; photograph the "
                               "white board filling the frame, or lower falloff_bins=")
    edges = np.linspace(0.0, angles.max(), bins + 1)
    centres, medians = [], []
    for low, high in zip(edges[:-1], edges[1:]):
        inside = (angles >= low) & (angles < high)
        if inside.sum() >= 10:
            centres.append(np.degrees(np.median(angles[inside])))
            medians.append(np.median(ratios[inside]))
    if len(centres) < 2:
        raise CalibrationError("the white board photos cover too narrow a range of angles for a falloff table")
    centres, medians = np.array(centres), np.array(medians)
    # the falloff is even in the angle: extrapolate to 0 deg with a + b angle^2 over the first bins
    first = slice(0, min(3, len(centres)))
    at_zero = np.polyfit(centres[first] ** 2, medians[first], 1)[1] if len(centres) > 2 else medians[0]
    if centres[0] > 0:
        centres, medians = np.concatenate([[0.0], centres]), np.concatenate([[at_zero], medians])
    return centres, medians / at_zero


def fit_falloff_from_photos(files: Sequence[Path], intrinsics: Intrinsics, flash: np.ndarray,
                            pattern: Tuple[int, int], square: float, bins: int = 8) -> Tuple[np.ndarray, np.ndarray]:
    """The falloff table from white-board photos (each showing the checkerboard; one exposure)."""
    angles, ratios = [], []
    for path in files:
        grey = read_grey(path)
        corners = find_corners(grey, pattern)
        if corners is None:
            raise CalibrationError(f"{path}: no checkerboard of {pattern[0]}x{pattern[1]} inner corners found on "
                                   "the white board; the falloff photos need the board's pattern for its pose")
        a, r = white_board_samples(grey, board_pose(corners, pattern, square, intrinsics), intrinsics,
                                   np.asarray(flash, dtype=np.float64), pattern, square)
        angles.append(a)
        ratios.append(r)
    return falloff_table(np.concatenate(angles), np.concatenate(ratios), bins)
