"""``svflash calibrate``: intrinsics from checkerboard photos, the flash from chrome balls.

    svflash calibrate checkerboard=DIR balls=DIR ball_radius_mm=25 [pattern=9x6 square_mm=25]
                      [board=DIR] [out=flash.yaml] [report=FILE.json] [units=m]

Writes ``flash.yaml`` in the capture format (the flash position in the camera frame, in
``units``; the intensity given by ``intensity=``; the angular falloff when ``board=`` photos
are given) and a JSON report (intrinsics, RMS reprojection error, every ball's line and its
residual). The estimation: ``svflash.calibrate.flash`` and ``svflash.calibrate.intrinsics``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

import numpy as np

from svflash.calibrate.flash import estimate_flash, write_flash_yaml
from svflash.calibrate.intrinsics import (
    CalibrationError,
    calibrate_intrinsics,
    colmap_matrix,
    list_photos,
    parse_pattern,
)
from svflash.config import CommandOptions, choices, output_path, parse_options, value_range
from svflash.io.outputs import write_json_summary, write_text_atomic

__all__ = ["CalibrateOptions", "command_calibrate"]


@dataclass
class CalibrateOptions(CommandOptions):
    """Options of ``svflash calibrate`` (its ``key=value`` arguments; the common ``progress``, and
    ``json``: the calibration report, the same as ``report=``'s, plus the files written)."""
    checkerboard: str = ""          # folder or glob of checkerboard photos (default: the ball photos)
    balls: str = ""                 # folder or glob of photos of chrome balls beside the checkerboard
    board: str = ""                 # optional: photos of a white diffuse board (with the checkerboard) for the falloff
    pattern: str = "9x6"            # inner corners, columns x rows
    square_mm: float = value_range(25.0, 1e-3, None)
    ball_radius_mm: float = value_range(0.0, 0.0, None)
    distortion: str = choices("radial", "none", "full", help="lens distortion model of the intrinsics")
    balls_on_board: bool = True     # the balls rest on the board: centre at one radius above its plane
    min_ball_radius_px: float = value_range(8.0, 2.0, None)
    falloff_bins: int = value_range(8, 2, 90)
    units: str = choices("m", "cm", "mm")
    intensity: List[float] = field(default_factory=lambda: [1.0, 1.0, 1.0], metadata={"length": 3, "positive": True})
    out: str = output_path("file", "flash.yaml")
    report: str = output_path("file")  # default: calibration.json beside out



def command_calibrate(arguments: List[str]) -> int:
    options = parse_options(CalibrateOptions, arguments, "calibrate")
    pattern = parse_pattern(options.pattern)
    if not options.checkerboard and not options.balls:
        raise CalibrationError("svflash calibrate needs checkerboard=DIR (intrinsics) and/or balls=DIR (the flash)")
    if options.balls and options.ball_radius_mm <= 0:
        raise CalibrationError("balls= needs ball_radius_mm=R, the chrome balls' radius in millimetres")
    ball_files = list_photos(options.balls, "balls") if options.balls else []
    files = list_photos(options.checkerboard, "checkerboard") if options.checkerboard else []
    files += ball_files if options.balls_on_board else []
    if not files:
        raise CalibrationError("balls_on_board=false needs checkerboard=DIR for the intrinsics")
    intrinsics = calibrate_intrinsics(files, pattern, options.square_mm, key="checkerboard/balls",
                                      distortion=options.distortion, progress=options.progress)
    print(f"intrinsics from {len(intrinsics.photos)} photos: fx {intrinsics.matrix[0, 0]:.2f} fy "
          f"{intrinsics.matrix[1, 1]:.2f} cx {intrinsics.matrix[0, 2]:.2f} cy {intrinsics.matrix[1, 2]:.2f} px "
          f"(OpenCV pixel centres), RMS reprojection {intrinsics.rms_px:.3f} px")
    colmap = colmap_matrix(intrinsics.matrix)
    print(f"for SfM with these intrinsics: svflash run ... init=colmap 'init.camera_params=[{colmap[0, 0]:.3f},"
          f"{colmap[1, 1]:.3f},{colmap[0, 2]:.3f},{colmap[1, 2]:.3f}]' init.refine_intrinsics=false "
          "(COLMAP pixel centres; PINHOLE drops the lens distortion)")
    report = {"intrinsics": intrinsics.as_dict(), "pattern": list(pattern), "square_mm": options.square_mm}
    out = Path(options.out)
    report_path = Path(options.report) if options.report else out.parent / "calibration.json"
    if options.balls:
        flash = estimate_flash(ball_files, intrinsics, options.ball_radius_mm, pattern,
                               options.square_mm, options.balls_on_board, options.min_ball_radius_px,
                               options.progress)
        falloff = None
        if options.board:
            from svflash.calibrate.falloff import fit_falloff_from_photos
            falloff = fit_falloff_from_photos(list_photos(options.board, "board"), intrinsics, flash.position,
                                              pattern, options.square_mm, options.falloff_bins)
            report["falloff"] = {"angles_deg": list(falloff[0]), "values": list(falloff[1])}
        write_flash_yaml(out, flash.position, options.intensity, options.units, falloff)
        report["flash"] = summary = flash.as_dict()
        print(f"flash at {np.round(flash.position, 2).tolist()} mm in the camera frame from {len(flash.residuals)} "
              f"lines; residual RMS {summary['residual_mm_rms']:.3f} mm, max {summary['residual_mm_max']:.3f} mm; "
              f"wrote {out}")
    write_text_atomic(report_path, json.dumps(report, indent=1))
    print(f"wrote {report_path}")
    write_json_summary(options.json, {**report, "report": str(report_path),
                                      "flash_yaml": str(out) if options.balls else None})
    return 0

