"""``svflash calibrate``: camera intrinsics and the flash of a capture.

- ``intrinsics``: Zhang's checkerboard calibration with OpenCV (corners, sub-pixel
  refinement, ``calibrateCamera``, RMS reprojection error) and board poses (solvePnP).
- ``chrome_ball``: the flash position in the camera frame from photos of chrome balls of
  known radius beside the board: ball outline -> sphere centre, highlight -> mirrored ray,
  least-squares point of all rays, residual per ray.
- ``falloff``: the flash's angular falloff from photos of a white board.
- ``synthetic``: closed-form ray-traced calibration photos with known camera and flash
  (``python -m svflash.calibrate.synthetic --out DIR``), for tests and measurements.
- ``flash``: the flash from the balls' lines (``estimate_flash``) and ``flash.yaml`` (``write_flash_yaml``);
  the command (``svflash.commands.calibrate``) also writes a JSON report.

Lengths are millimetres inside this package; ``flash.yaml`` is written in ``units=``.
"""
