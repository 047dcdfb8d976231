"""Synthetic calibration photos with a known camera and flash, by closed-form ray tracing.

The scene, in the board frame (millimetres; the board is the plane z = 0, the camera on
its z < 0 side): a plate with a checkerboard whose inner corners are the OpenCV object
points ``(i * square, j * square, 0)``, white margins, and chrome balls of radius R resting
on the plate (centres at z = -R) beside the pattern. The flash is a point light at a known
position in the camera frame; the board is Lambertian (albedo 0.8 white, 0.04 black) lit
by it (cos / d²), the balls are mirrors of a dark room (0.03) that show the flash as a
small Gaussian lobe around the exact mirror direction. Edge pixels are supersampled,
then a Gaussian lens blur is applied.

Used by the tests of ``svflash calibrate`` and by ``make_calibration_set`` to write a set
of PNG photos with their ground truth.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import List, Sequence, Tuple

import numpy as np

__all__ = ["SceneOptions", "camera_matrix", "look_at_pose", "ball_centres", "shade_rays", "render_photo",
           "default_poses", "make_calibration_set"]

WHITE, BLACK, ROOM = 0.8, 0.04, 0.03


@dataclass(frozen=True)
class SceneOptions:
    """The synthetic calibration scene (lengths in millimetres)."""
    pattern: Tuple[int, int] = (9, 6)          # inner corners (columns, rows)
    square: float = 20.0
    ball_radius: float = 20.0
    num_balls: int = 3
    balls: bool = True
    flash_position: Tuple[float, float, float] = (30.0, 20.0, 0.0)   # camera frame
    highlight_width: float = 0.06            # std of the highlight lobe (radians of reflected-ray angle)
    exposure: float = 0.7 / 0.8 * 400.0 ** 2   # a white board straight on at 400 mm reads 0.7
    supersample: int = 3                     # edge pixels get (2 x supersample)^2 rays
    falloff_exponent: float = 0.0            # flash intensity ~ cos(angle from the camera axis) ** exponent
    blur_px: float = 0.5                     # Gaussian lens blur (pixels) before the box filter


def camera_matrix(width: int = 640, height: int = 480, focal: float = 800.0) -> np.ndarray:
    """``(3, 3)`` pinhole K with the principal point at the image centre."""
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def look_at_pose(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, -1.0, 0.0)) -> np.ndarray:
    """``(4, 4)`` board-to-camera transform of a camera at ``eye`` looking at ``target``
    (board frame), OpenCV axes (x right, y down, z forward); ``up`` is the board direction
    that appears up in the image."""
    from svflash.synth import look_at

    return look_at(*(np.asarray(v, dtype=np.float64) for v in (eye, target, up)))


def ball_centres(options: SceneOptions) -> np.ndarray:
    """``(num_balls, 3)`` ball centres in the board frame: a row below the pattern."""
    columns, rows = options.pattern
    radius = options.ball_radius
    row_y = rows * options.square + radius + 10.0
    xs = np.linspace(0.0, (columns - 1) * options.square, options.num_balls)
    return np.stack([xs, np.full_like(xs, row_y), np.full_like(xs, -radius)], axis=1)


def _plate_colour(points: np.ndarray, options: SceneOptions) -> np.ndarray:
    """``(N,)`` albedo of board-frame points on z = 0 (NaN outside the plate)."""
    columns, rows = options.pattern
    square = options.square
    u, v = points[:, 0], points[:, 1]
    in_pattern = (u >= -square) & (u < columns * square) & (v >= -square) & (v < rows * square)
    parity = (np.floor(u / square) + np.floor(v / square)).astype(np.int64) % 2
    albedo = np.where(in_pattern & (parity == 0), BLACK, WHITE)
    bottom = rows * square + 2 * options.ball_radius + 70.0 if options.balls else rows * square + 2 * square
    on_plate = (u >= -3 * square) & (u < (columns + 2) * square) & (v >= -3 * square) & (v < bottom)
    return np.where(on_plate, albedo, np.nan)


def _sphere_hits(origin: np.ndarray, directions: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """``(N,)`` ray parameter of the nearest hit of unit rays with a sphere (inf if none)."""
    offset = origin - centre
    b = directions @ offset
    c = offset @ offset - radius ** 2
    disc = b * b - c
    t = -b - np.sqrt(np.clip(disc, 0.0, None))
    return np.where((disc > 0) & (t > 0), t, np.inf)


def shade_rays(camera_rays: np.ndarray, board_to_camera: np.ndarray, options: SceneOptions) -> np.ndarray:
    """``(N,)`` linear values seen along unit camera-frame rays ``(N, 3)``."""
    from svflash.types import camera_centres

    rotation, translation = board_to_camera[:3, :3], board_to_camera[:3, 3]
    eye = camera_centres(board_to_camera)               # board frame
    rays = camera_rays @ rotation                       # board frame
    flash = rotation.T @ (np.asarray(options.flash_position) - translation)
    image = np.zeros(len(rays))

    plane_t = np.where(np.abs(rays[:, 2]) > 1e-12, -eye[2] / rays[:, 2], np.inf)
    plane_t = np.where(plane_t > 0, plane_t, np.inf)
    nearest_ball = np.full(len(rays), np.inf)
    ball_index = np.full(len(rays), -1)
    centres = ball_centres(options) if options.balls else np.zeros((0, 3))
    for index, centre in enumerate(centres):
        t = _sphere_hits(eye, rays, centre, options.ball_radius)
        closer = t < nearest_ball
        nearest_ball[closer], ball_index[closer] = t[closer], index

    on_plate = np.isfinite(plane_t) & (plane_t < nearest_ball)
    points = eye + rays[on_plate] * plane_t[on_plate, None]
    albedo = _plate_colour(points, options)
    to_light = flash - points
    distance = np.linalg.norm(to_light, axis=1)
    cos_light = np.abs(to_light[:, 2]) / distance
    from_flash = (points - flash) @ rotation.T                       # camera-frame directions from the flash
    falloff = np.clip(from_flash[:, 2] / distance, 0.0, 1.0) ** options.falloff_exponent
    image[on_plate] = np.where(np.isnan(albedo), 0.0,
                               np.nan_to_num(albedo) * falloff * cos_light / distance ** 2 * options.exposure)

    on_ball = np.isfinite(nearest_ball) & ~on_plate
    hits = eye + rays[on_ball] * nearest_ball[on_ball, None]
    normals = (hits - centres[ball_index[on_ball]]) / options.ball_radius
    incoming = rays[on_ball]
    reflected = incoming - 2 * np.sum(incoming * normals, axis=1, keepdims=True) * normals
    to_flash = flash - hits
    to_flash /= np.linalg.norm(to_flash, axis=1, keepdims=True)
    angle = np.arccos(np.clip(np.sum(reflected * to_flash, axis=1), -1.0, 1.0))
    image[on_ball] = ROOM + 0.9 * np.exp(-0.5 * (angle / options.highlight_width) ** 2)
    return image


def _pixel_rays(xs: np.ndarray, ys: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Unit camera rays through image positions (pixel (0, 0)'s centre at (0.5, 0.5))."""
    pixels = np.stack([xs, ys, np.ones_like(xs)], axis=1)
    rays = pixels @ np.linalg.inv(intrinsics).T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def render_photo(intrinsics: np.ndarray, board_to_camera: np.ndarray, width: int, height: int,
                 options: SceneOptions = SceneOptions()) -> np.ndarray:
    """Linear grey image ``(H, W)`` of the scene seen by the camera ``board_to_camera``.

    Adaptive anti-aliasing: one ray per pixel centre, then the pixels whose 3x3
    neighbourhood varies (edges, highlights) are replaced by the mean of
    ``(2 supersample)²`` sub-pixel rays; then the optional Gaussian lens blur."""
    from scipy.ndimage import gaussian_filter, maximum_filter, minimum_filter

    ys, xs = np.mgrid[0:height, 0:width]
    image = shade_rays(_pixel_rays(xs.ravel() + 0.5, ys.ravel() + 0.5, intrinsics), board_to_camera,
                       options).reshape(height, width)
    varies = (maximum_filter(image, 3) - minimum_filter(image, 3)) > 0.01
    step = 2 * options.supersample
    offsets = (np.arange(step) + 0.5) / step
    sub_x, sub_y = np.meshgrid(offsets, offsets)
    rows, columns = np.nonzero(varies)
    chunk = max(1, 200000 // (step * step))
    for begin in range(0, len(rows), chunk):
        r, c = rows[begin:begin + chunk], columns[begin:begin + chunk]
        xs_sub = (c[:, None] + sub_x.ravel()[None]).ravel()
        ys_sub = (r[:, None] + sub_y.ravel()[None]).ravel()
        values = shade_rays(_pixel_rays(xs_sub, ys_sub, intrinsics), board_to_camera, options)
        image[r, c] = values.reshape(len(r), -1).mean(axis=1)
    if options.blur_px > 0:
        image = gaussian_filter(image, options.blur_px, mode="nearest")
    return image.clip(0.0, 1.0)


def default_poses(count: int, distance: float, options: SceneOptions, tilt_degrees: float = 25.0,
                  seed: int = 0) -> List[np.ndarray]:
    """``count`` board-to-camera poses around the scene centre at about ``distance`` mm,
    tilted up to ``tilt_degrees`` from the board normal."""
    rng = np.random.default_rng(seed)
    columns, rows = options.pattern
    bottom = rows * options.square + (2 * options.ball_radius + 10.0 if options.balls else 0.0)
    target = np.array([(columns - 1) * options.square / 2, (bottom - options.square) / 2, 0.0])
    poses = []
    for k in range(count):
        azimuth = 2 * np.pi * (k + rng.uniform(0, 0.5)) / count
        tilt = np.radians(tilt_degrees) * (0.5 + 0.5 * rng.uniform())
        direction = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
        eye = target + distance * direction
        poses.append(look_at_pose(eye, target + rng.normal(0, 3.0, 3) * [1, 1, 0]))
    return poses


def make_calibration_set(out: str | Path, num_photos: int = 4, distance: float = 400.0, width: int = 640,
                         height: int = 480, focal: float = 800.0, options: SceneOptions = SceneOptions(),
                         seed: int = 0, tilt_degrees: float = 25.0) -> dict:
    """Write ``out/photo_XX.png`` (8-bit sRGB) and ``out/truth.json`` (K, poses, flash);
    returns the truth."""
    from svflash.io.images import write_png

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    intrinsics = camera_matrix(width, height, focal)
    poses = default_poses(num_photos, distance, options, tilt_degrees, seed)
    for k, pose in enumerate(poses):
        write_png(out / f"photo_{k:02d}.png", render_photo(intrinsics, pose, width, height, options))
    truth = {"intrinsics": intrinsics.tolist(), "board_to_camera": [p.tolist() for p in poses],
             "flash_position_mm": list(options.flash_position), "ball_radius_mm": options.ball_radius,
             "square_mm": options.square, "pattern": list(options.pattern)}
    (out / "truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def main(argv=None) -> int:
    """``python -m svflash.calibrate.synthetic --out DIR [--photos 4] [--no-balls] ...``"""
    import argparse

    parser = argparse.ArgumentParser(description="synthetic calibration photos with their truth")
    parser.add_argument("--out", required=True)
    parser.add_argument("--photos", type=int, default=4)
    parser.add_argument("--distance", type=float, default=400.0, help="mm")
    parser.add_argument("--tilt", type=float, default=30.0, help="largest tilt from the board normal, degrees")
    parser.add_argument("--flash", type=float, nargs=3, default=[30.0, 20.0, 0.0], help="camera frame, mm")
    parser.add_argument("--falloff-exponent", type=float, default=0.0)
    parser.add_argument("--no-balls", action="store_true", help="the checkerboard alone")
    parser.add_argument("--supersample", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    options = SceneOptions(balls=not args.no_balls, flash_position=tuple(args.flash),
                           falloff_exponent=args.falloff_exponent, supersample=args.supersample)
    make_calibration_set(args.out, args.photos, args.distance, options=options, seed=args.seed,
                         tilt_degrees=args.tilt)
    print(f"wrote {args.photos} photos and truth.json to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
