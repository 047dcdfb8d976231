"""`svflash check`: the report, the flash SNR, and the specular coverage map on synthetic captures."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from svflash.brdf import half_vector_angles
from svflash.check import (
    CheckOptions,
    _coverage,
    check_capture,
    fibonacci_sphere,
    flash_snr_db,
    suggest_directions,
    vertex_theta_h_range,
)
from svflash.commands.check import command_check
from svflash.io.capture import load_capture
from svflash.io.colmap import read_model, write_model
from svflash.io.images import read_image, write_exr


def test_half_angle_closed_forms():
    degrees = lambda light, view, normal: math.degrees(float(half_vector_angles(
        torch.tensor(light), torch.tensor(view), torch.tensor(normal)).theta_h[0]))
    normal = [[0.0, 0.0, 1.0]]
    for angle in (0.0, 0.3, 1.0):
        light = [[math.sin(angle), 0, math.cos(angle)]]
        mirror = [[-math.sin(angle), 0, math.cos(angle)]]
        assert degrees(light, mirror, normal) == pytest.approx(0.0, abs=1e-6)  # mirror configuration
        assert degrees(light, light, normal) == pytest.approx(math.degrees(angle))  # co-located


def test_theta_h_range_matches_a_loop():
    generator = np.random.default_rng(0)
    vertex = generator.integers(0, 7, 40)
    theta = generator.uniform(0, 90, 40)
    minimum, maximum, counts = vertex_theta_h_range(vertex, theta, 9)
    for p in range(9):
        values = [t for v, t in zip(vertex, theta) if v == p]
        assert counts[p] == len(values)
        assert minimum[p] == (min(values) if values else np.inf) and maximum[p] == (max(values) if values else -np.inf)


def test_flash_snr_closed_form():
    ambient = np.full((4, 5, 3), 0.2)
    assert flash_snr_db(ambient * 11, ambient) == pytest.approx(20.0)  # ||10 I2|| / ||I2|| = 10
    assert flash_snr_db(ambient * 1.1, ambient) == pytest.approx(-20.0)


def test_suggestions_cover_what_a_brute_force_count_says():
    generator = np.random.default_rng(1)
    around = lambda axis, n: axis + 0.1 * generator.normal(size=(n, 3))
    normals = np.concatenate([around(np.array([1.0, 0, 0]), 40), around(np.array([0, 0, -1.0]), 30),
                              around(np.array([0, 1.0, 0]), 30)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    minimum = np.full(100, 5.0)  # the +x group is covered (5 deg < 20)
    minimum[40:70] = np.inf  # -z: never observed
    minimum[70:] = 60.0  # +y: seen, but never near the mirror direction
    suggestions = suggest_directions(normals, minimum, 20.0, 3, np.zeros(3), 2.0)
    assert suggestions[0]["direction"][2] < -0.9  # the unobserved side first
    assert suggestions[1]["direction"][1] > 0.9
    lacking = normals[40:]
    covered = np.zeros(len(lacking), bool)
    for s in suggestions:
        assert np.dot(s["direction"], [1.0, 0, 0]) < 0.5  # toward a lacking side, never the covered +x group
        inside = np.degrees(np.arccos(np.clip(lacking @ s["direction"], -1, 1))) <= 20.0
        assert s["covers"] > 0 and s["covers"] == pytest.approx((inside & ~covered).mean())  # newly covered only
        covered |= inside
        assert np.allclose(s["camera_position"], 2.0 * np.array(s["direction"]))
    assert sum(s["covers"] for s in suggestions) == pytest.approx(covered.mean())  # disjoint shares of the union
    assert suggestions[0]["covers_unobserved"] > 0.8
    assert np.allclose(np.linalg.norm(fibonacci_sphere(50), axis=1), 1)
    assert suggest_directions(normals, np.zeros(100), 20.0, 3, np.zeros(3), 2.0) == []


def one_sided(source: Path, target: Path) -> Path:
    """The capture with only the cameras on its +x side."""
    shutil.copytree(source, target)
    poses = read_model(target / "sparse" / "0")
    keep = [n for n, p in poses.items() if p.centre[0] > 0.05]
    for name in set(poses) - set(keep):
        (target / "images" / name).unlink()
    shutil.rmtree(target / "sparse")
    write_model(target / "sparse" / "0", keep, np.stack([poses[n].intrinsics for n in keep]),
                np.stack([poses[n].world_to_camera for n in keep]), 96, 96)
    return target


def test_coverage_theta_h_against_camera_geometry(synthetic_capture):
    from svflash.geometry.mesh import vertex_normals
    from svflash.io.result import load_mesh
    from svflash.render.observe import observe

    capture = load_capture(synthetic_capture, dtype=torch.float64)
    mesh = load_mesh(synthetic_capture / "mesh.ply")
    vertices, faces = torch.as_tensor(mesh["vertices"]), torch.as_tensor(mesh["faces"])
    rows = observe(capture, vertices, faces)
    normals = vertex_normals(vertices, faces).numpy()
    pose = capture.cameras.world_to_camera[rows.photo].numpy()
    rotation, translation = pose[:, :3, :3], pose[:, :3, 3]
    camera = -np.einsum("nji,nj->ni", rotation, translation)
    flash = np.einsum("nji,nj->ni", rotation, capture.flash.position[rows.photo].numpy() - translation)
    points = mesh["vertices"][rows.vertex.numpy()]
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)
    half = unit(unit(flash - points) + unit(camera - points))
    normal = normals[rows.vertex.numpy()]
    theta = np.degrees(np.arctan2(np.linalg.norm(np.cross(normal, half), axis=-1), (normal * half).sum(-1)))
    expected = np.full(len(normals), np.inf)
    np.minimum.at(expected, rows.vertex.numpy(), theta)
    assert np.isfinite(expected).any() and np.ptp(expected[np.isfinite(expected)]) > 5
    for given in (None, 3.0 * normals):  # the mesh's normals, when it has them, are normalised first
        coverage = _coverage(capture, mesh if given is None else {**mesh, "normals": given}, 20.0, 1)
        assert np.allclose(coverage["normals"], normals, atol=1e-12)
        seen = np.isfinite(expected)
        assert (np.isfinite(coverage["min_theta_h_deg"]) == seen).all()
        assert np.allclose(coverage["min_theta_h_deg"][seen], expected[seen], atol=1e-6)
        assert coverage["lacking_fraction"] == pytest.approx((~(expected <= 20.0)).mean())


def test_one_sided_capture_lacks_the_back_and_suggests_it(tmp_path, synthetic_capture):
    full, _ = check_capture(CheckOptions(capture=str(synthetic_capture), out=str(tmp_path / "full"), threshold_deg=20))
    capture = one_sided(synthetic_capture, tmp_path / "side")
    report, arrays = check_capture(CheckOptions(capture=str(capture), out=str(tmp_path / "side_out"),
                                                threshold_deg=20))
    back = arrays["normals"][:, 0] < -0.5
    assert arrays["lacking"][back].mean() > 0.95  # no camera saw the back
    assert report["coverage"]["lacking_fraction"] > full["coverage"]["lacking_fraction"] + 0.1
    top = report["coverage"]["suggested_directions"][0]
    assert top["direction"][0] < -0.7 and top["covers"] > 0.03 and top["covers_unobserved"] > 0.1
    import trimesh
    ply = trimesh.load(tmp_path / "side_out" / "coverage.ply", process=False)
    assert ply.visual.vertex_colors.shape == (len(back), 4)
    assert len(np.unique(ply.visual.vertex_colors[:, :3], axis=0)) > 3
    stored = ply.metadata["_ply_raw"]["vertex"]["data"]
    seen = np.isfinite(arrays["min_theta_h_deg"])
    assert np.allclose(stored["min_theta_h_deg"][seen], arrays["min_theta_h_deg"][seen], atol=1e-4)
    assert ((stored["min_theta_h_deg"][~seen] == -1).all()
            and (stored["max_theta_h_deg"] >= stored["min_theta_h_deg"]).all())
    assert (tmp_path / "side_out" / "coverage.png").stat().st_size > 10_000


def test_report_json_snr_and_exit_codes(tmp_path, synthetic_capture, capsys):
    capture = tmp_path / "c"
    shutil.copytree(synthetic_capture, capture)
    (capture / "no_flash").mkdir()
    photo = read_image(capture / "images" / "view_003.exr")
    write_exr(capture / "no_flash" / "view_003.exr", photo * 0.1)  # flash adds 0.9 I: SNR 20 log10 9
    report_path = tmp_path / "report.json"
    assert command_check([f"capture={capture}", f"json={report_path}", f"out={tmp_path / 'maps'}"]) == 0
    report = json.loads(report_path.read_text())
    assert report["photos"] == 10 and report["size"] == [96, 96] and report["errors"] == []
    assert report["flash_snr"][0]["photo"] == "view_003.exr"
    assert report["flash_snr"][0]["snr_db"] == pytest.approx(20 * math.log10(9), abs=1e-4)
    assert set(report["saturated_fraction"]) == set(report["exposures"])
    assert 0 <= report["coverage"]["lacking_fraction"] <= 1
    assert "specular coverage" in capsys.readouterr().out
    shutil.copy(capture / "images" / "view_000.exr", capture / "images" / "extra.exr")  # no pose
    assert command_check([f"capture={capture}", f"json={report_path}"]) == 1
    report = json.loads(report_path.read_text())
    assert report["unregistered"] == ["extra.exr"] and "exposures" in report


def test_bad_key_is_one_line_exit_2(capsys):
    from svflash.cli import main

    assert main(["check", "capture=/nonexistent", "colour=1"]) == 2
    assert "unknown key 'colour'" in capsys.readouterr().err
    assert main(["check", "capture=/nonexistent"]) == 2
    assert "no such directory" in capsys.readouterr().err


def test_bracket_photos_are_reported(tmp_path):
    from support import SHARED_DATA

    from svflash.synth import look_at

    root = tmp_path / "b"
    (root / "images").mkdir(parents=True)
    names = [f"IMG_260{i}.jpg" for i in range(3)]
    for name in names:
        shutil.copy(SHARED_DATA / "hdr_brackets" / name, root / "images")
    (root / "flash.yaml").write_text("position: [0, 0, 0]\nintensity: [1, 1, 1]\n")
    pose = look_at(np.array([0.0, -1.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    intrinsics = np.array([[500.0, 0, 320], [0, 500, 213], [0, 0, 1]])
    write_model(root / "sparse" / "0", names, np.stack([intrinsics] * 3), np.stack([pose] * 3), 640, 426)
    report, coverage = check_capture(CheckOptions(capture=str(root)))
    assert report["possible_brackets"] == {names[0]: names} and report["brackets"] == {}
    assert any("brackets: auto" in w for w in report["warnings"])
    assert [report["exposures"][n]["exposure_time"] for n in names] == pytest.approx([1 / 8, 1, 8])
    assert coverage is None and "coverage" not in report
    (root / "capture.yaml").write_text("brackets: auto\n")
    report, _ = check_capture(CheckOptions(capture=str(root)))
    assert report["brackets"] == {names[0]: names} and report["photos"] == 1 and report["files"] == 3
    assert 0 < report["saturated_fraction"][names[0]] < 0.2
