"""The flash position from photos of chrome balls (``estimate_flash``) and ``flash.yaml``
(``write_flash_yaml``); the command: ``svflash.commands.calibrate``.

Each ball's highlight gives a line from the camera through the reflected flash; the flash is
the point closest to all the lines (its residuals are reported per line).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from svflash.calibrate.chrome_ball import (
    BallObservation,
    centre_on_board,
    closest_point_to_lines,
    detect_balls,
    highlight_centroid,
    reflected_line,
    silhouette_points,
    sphere_from_silhouette,
)
from svflash.calibrate.intrinsics import (
    CalibrationError,
    Intrinsics,
    board_pose,
    find_corners,
    pixel_rays,
    read_grey,
)
from svflash.io.outputs import write_text_atomic

__all__ = ["FlashEstimate", "estimate_flash", "write_flash_yaml", "UNIT_PER_MM"]

UNIT_PER_MM = {"m": 1e-3, "cm": 0.1, "mm": 1.0}


@dataclass(frozen=True)
class FlashEstimate:
    """The flash position (camera frame, mm) and the lines it was triangulated from."""
    position: np.ndarray
    residuals: np.ndarray
    observations: tuple

    def as_dict(self) -> dict:
        lines = [{"photo": o.photo, "circle_px": [o.circle.x, o.circle.y, o.circle.radius],
                  "centre_mm": o.centre.tolist(), "highlight_px": o.highlight.tolist(),
                  "residual_mm": float(r)} for o, r in zip(self.observations, self.residuals)]
        return {"position_mm": self.position.tolist(), "residual_mm_rms": float(np.sqrt(np.mean(self.residuals ** 2))),
                "residual_mm_max": float(self.residuals.max()), "lines": lines}


def observe_balls(path: Path, intrinsics: Intrinsics, radius: float, pattern, square: float, on_board: bool,
                  min_radius_px: float) -> List[BallObservation]:
    """Every chrome ball of one photo with its line towards the flash."""
    grey = read_grey(path)
    pose = None
    if on_board:
        corners = find_corners(grey, pattern)
        if corners is None:
            raise CalibrationError(f"{path}: no checkerboard of {pattern[0]}x{pattern[1]} inner corners found "
                                   "beside the balls; check pattern=, or set balls_on_board=false to place the "
                                   "balls by their outline alone")
        pose = board_pose(corners, pattern, square, intrinsics)
    circles = detect_balls(grey, min_radius_px)
    if not circles:
        raise CalibrationError(f"{path}: no chrome ball found (a round dark disc of radius >= {min_radius_px} px "
                               "against a brighter background); photograph the balls in a dark room with the "
                               "flash only, or lower min_ball_radius_px=")
    found = []
    for circle in circles:
        edge = silhouette_points(grey, circle)
        centre, axis = sphere_from_silhouette(pixel_rays(edge, intrinsics), radius)
        if pose is not None:
            centre = centre_on_board(axis, radius, pose)
        highlight = highlight_centroid(grey, circle)
        if highlight is None:
            continue
        origin, direction = reflected_line(highlight, centre, radius, intrinsics)
        found.append(BallObservation(str(path), circle, centre, highlight, origin, direction))
    return found


def estimate_flash(files, intrinsics: Intrinsics, radius: float, pattern, square: float, on_board: bool = True,
                   min_radius_px: float = 8.0, progress: bool = True) -> FlashEstimate:
    """Triangulate the flash (camera frame, mm) from the chrome-ball photos ``files``."""
    from svflash.progress import progress_bar

    observations = []
    for path in progress_bar(files, "chrome balls", enabled=progress):
        observations += observe_balls(Path(path), intrinsics, radius, pattern, square, on_board, min_radius_px)
    origins = np.array([o.origin for o in observations]).reshape(-1, 3)
    directions = np.array([o.direction for o in observations]).reshape(-1, 3)
    position, residuals = closest_point_to_lines(origins, directions)
    return FlashEstimate(position, residuals, tuple(observations))


def write_flash_yaml(path: Path, position_mm: np.ndarray, intensity: List[float], units: str,
                     falloff: Optional[tuple] = None) -> None:
    """``flash.yaml`` in the capture format (position converted from mm to ``units``)."""
    import yaml

    data = {"position": [float(v) * UNIT_PER_MM[units] for v in position_mm],
            "intensity": [float(v) for v in intensity]}
    if falloff is not None:
        data["falloff"] = {"angles_deg": [float(a) for a in falloff[0]], "values": [float(v) for v in falloff[1]]}
    header = f"# svflash calibrate: the flash in the camera frame (x right, y down, z forward), {units}\n"
    write_text_atomic(path, header + yaml.safe_dump(data, default_flow_style=None, sort_keys=False))
