"""`svflash calibrate`: intrinsics and the flash position on synthetic photos with known truth."""
from __future__ import annotations

import json

import numpy as np
import pytest

from svflash.calibrate.chrome_ball import (
    Circle,
    closest_point_to_lines,
    highlight_centroid,
    reflected_line,
    sphere_from_silhouette,
)
from svflash.calibrate.intrinsics import CalibrationError, Intrinsics, calibrate_intrinsics, list_photos
from svflash.calibrate.synthetic import SceneOptions, camera_matrix, make_calibration_set

FLASH_MM = (30.0, 20.0, 0.0)
FOCAL = 800.0


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """4 photos of 3 chrome balls beside a 9x6 board at ~40 cm, and 3 steeper board-only photos."""
    root = tmp_path_factory.mktemp("calibration")
    scene = SceneOptions(flash_position=FLASH_MM)
    make_calibration_set(root / "balls", num_photos=4, focal=FOCAL, options=scene, tilt_degrees=30, seed=0)
    make_calibration_set(root / "board", num_photos=3, focal=FOCAL, options=SceneOptions(balls=False),
                         tilt_degrees=40, seed=1)
    return root


def pinhole(matrix: np.ndarray) -> Intrinsics:
    return Intrinsics(matrix, np.zeros(5), 0.0, (), (), 640, 480)


def opencv_truth() -> np.ndarray:
    """The renderer's K in OpenCV's pixel convention (pixel centres at integers)."""
    matrix = camera_matrix(640, 480, FOCAL)
    matrix[:2, 2] -= 0.5
    return matrix


def test_intrinsics_match_the_true_camera(photos):
    files = list_photos(str(photos / "board"), "checkerboard") + list_photos(str(photos / "balls"), "balls")
    intrinsics = calibrate_intrinsics(files, (9, 6), 20.0, progress=False)      # default: radial k1, k2
    truth = opencv_truth()
    assert abs(intrinsics.matrix[0, 0] / truth[0, 0] - 1) < 0.005
    assert abs(intrinsics.matrix[1, 1] / truth[1, 1] - 1) < 0.005
    assert np.abs(intrinsics.matrix[:2, 2] - truth[:2, 2]).max() < 1.0
    assert np.abs(intrinsics.distortion).max() < 0.05                           # the renders are distortion-free
    assert intrinsics.rms_px < 0.15


def test_flash_position_within_a_millimetre(photos, tmp_path):
    from svflash.cli import main
    from svflash.io.capture import read_flash

    out = tmp_path / "flash.yaml"
    code = main(["calibrate", f"checkerboard={photos / 'board'}", f"balls={photos / 'balls'}",
                 "ball_radius_mm=20", "square_mm=20", "pattern=9x6", f"out={out}",
                 "progress=false", f"board={photos / 'board'}", "falloff_bins=4"])
    assert code == 0
    flash = read_flash(out)                        # the capture format's own reader
    error_mm = np.linalg.norm(np.asarray(flash["position"]) * 1000.0 - FLASH_MM)
    assert error_mm <= 1.0, error_mm
    angles, values = flash["falloff"]               # these boards were lit without falloff
    assert len(angles) >= 3 and np.abs(values - 1).max() < 0.02
    report = json.loads((tmp_path / "calibration.json").read_text())
    assert len(report["flash"]["lines"]) == 12     # 3 balls x 4 photos
    assert report["flash"]["residual_mm_rms"] < 1.5


def test_closest_point_to_lines_against_scipy():
    from scipy.optimize import least_squares

    rng = np.random.default_rng(4)
    origins = rng.normal(size=(6, 3)) * 100
    directions = rng.normal(size=(6, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    point, residuals = closest_point_to_lines(origins, directions)

    def distances(x):
        offset = x - origins
        return np.linalg.norm(offset - np.sum(offset * directions, 1, keepdims=True) * directions, axis=1)

    def perpendiculars(x):                         # smooth residuals: the offsets from each line
        offset = x - origins
        return (offset - np.sum(offset * directions, 1, keepdims=True) * directions).ravel()

    reference = least_squares(perpendiculars, np.zeros(3), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    np.testing.assert_allclose(point, reference, atol=1e-4)           # the optimum is flat: cost ~1e5
    projectors = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    stacked = np.linalg.lstsq(projectors.reshape(-1, 3), np.einsum("lij,lj->li", projectors, origins).ravel(),
                              rcond=None)[0]                           # the same problem by SVD on stacked rows
    np.testing.assert_allclose(point, stacked, atol=1e-9)
    np.testing.assert_allclose(residuals, distances(point), atol=1e-9)
    exact_point = np.array([5.0, -3.0, 2.0])        # lines through one point meet there exactly
    through, residual = closest_point_to_lines(exact_point - 50 * directions, directions)
    np.testing.assert_allclose(through, exact_point, atol=1e-9)
    assert residual.max() < 1e-9


def test_sphere_from_exact_tangent_rays():
    centre, radius = np.array([40.0, -25.0, 380.0]), 20.0
    axis = centre / np.linalg.norm(centre)
    alpha = np.arcsin(radius / np.linalg.norm(centre))
    helper = np.cross(axis, [0.0, 1.0, 0.0])
    helper /= np.linalg.norm(helper)
    other = np.cross(axis, helper)
    angles = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    around = np.cos(angles)[:, None] * helper + np.sin(angles)[:, None] * other
    rays = np.cos(alpha) * axis[None] + np.sin(alpha) * around
    found, found_axis = sphere_from_silhouette(rays, radius)
    np.testing.assert_allclose(found, centre, atol=1e-8)
    np.testing.assert_allclose(found_axis, axis, atol=1e-12)


def test_reflected_line_passes_through_the_light():
    """Pick a sphere point, put the light on its mirror ray, project the point: the line from
    that pixel must pass through the light."""
    intrinsics = pinhole(opencv_truth())
    centre, radius = np.array([-30.0, 15.0, 400.0]), 20.0
    normal = np.array([0.2, -0.3, -1.0])
    normal /= np.linalg.norm(normal)
    point = centre + radius * normal
    view = point / np.linalg.norm(point)
    light = point + 300.0 * (view - 2 * (view @ normal) * normal)
    projected = intrinsics.matrix @ point
    origin, direction = reflected_line(projected[:2] / projected[2], centre, radius, intrinsics)
    np.testing.assert_allclose(origin, point, atol=1e-8)
    offset = light - origin
    assert np.linalg.norm(offset - (offset @ direction) * direction) < 1e-6


def test_highlight_centroid_of_a_gaussian_blob():
    ys, xs = np.mgrid[0:80, 0:80]
    spot = np.array([41.37, 37.81])
    image = 0.03 + 0.8 * np.exp(-((xs - spot[0]) ** 2 + (ys - spot[1]) ** 2) / (2 * 1.6 ** 2))
    found = highlight_centroid(image, Circle(40.0, 40.0, 30.0), threshold=0.02)
    assert np.linalg.norm(found - spot) < 0.02


def test_errors_name_the_file_and_the_fix(tmp_path, capsys):
    from svflash.cli import main
    from svflash.io.images import write_png

    blank = tmp_path / "blank"
    write_png(blank / "empty.png", np.full((120, 160), 0.5))
    with pytest.raises(CalibrationError, match=r"empty\.png: no checkerboard of 9x6"):
        calibrate_intrinsics(list_photos(str(blank), "checkerboard") * 3, (9, 6), 25.0, progress=False)
    assert main(["calibrate", f"checkerboard={blank}", "progress=false"]) == 2
    assert "empty.png" in capsys.readouterr().err
    assert main(["calibrate", f"balls={blank}", "progress=false"]) == 2           # no ball radius
    assert "ball_radius_mm" in capsys.readouterr().err
    assert main(["calibrate", "pattern=9by6", f"checkerboard={blank}"]) == 2
    assert "pattern" in capsys.readouterr().err
    with pytest.raises(CalibrationError, match="at least 2"):
        closest_point_to_lines(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))


def test_ball_not_found_is_reported(photos, tmp_path):
    from svflash.calibrate.flash import estimate_flash

    intrinsics = pinhole(opencv_truth())
    board_only = list_photos(str(photos / "board"), "balls")[:1]
    with pytest.raises(CalibrationError, match=r"photo_00\.png: no chrome ball found"):
        estimate_flash(board_only, intrinsics, 20.0, (9, 6), 20.0, progress=False)


def test_falloff_table_matches_the_rendered_falloff(tmp_path):
    from svflash.calibrate.falloff import fit_falloff_from_photos

    exponent = 4.0
    scene = SceneOptions(balls=False, falloff_exponent=exponent, flash_position=FLASH_MM)
    make_calibration_set(tmp_path, num_photos=2, distance=330.0, focal=FOCAL, options=scene, tilt_degrees=15, seed=2)
    angles, values = fit_falloff_from_photos(list_photos(str(tmp_path), "board"), pinhole(opencv_truth()),
                                             np.array(FLASH_MM), (9, 6), 20.0, bins=6)
    assert angles[0] == 0 and values[0] == 1 and angles[-1] > 15
    expected = np.cos(np.radians(angles)) ** exponent
    np.testing.assert_allclose(values, expected, atol=0.01)
