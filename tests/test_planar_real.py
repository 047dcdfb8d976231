"""benchmarks/planar_real.py and svflash.io.planar: the planar flash-photo format, leave-one-out."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
BATH_TILE = REPO.parent / "shared" / "data" / "flash_planar" / "bath_tile"
sys.path.insert(0, str(REPO / "benchmarks"))

import planar_real  # noqa: E402

from svflash.io.planar import grid_mesh, grid_points, load_planar, planar_observations, resample, write_planar  # noqa: E402


def test_grid_points_follow_the_documented_mapping():
    size, resolution = 11.136, 5
    points = grid_points(resolution, size)
    for i in range(resolution):             # per-element loop over the formula of SOURCES.md
        for j in range(resolution):
            x = ((j + 0.5) / resolution - 0.5) * size
            y = -((i + 0.5) / resolution - 0.5) * size
            np.testing.assert_allclose(points[i * resolution + j], [x, y, 0.0], atol=1e-12)
    vertices, faces = grid_mesh(resolution, size)
    edges = vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    assert (np.cross(*edges)[:, 2] > 0).all()        # counter-clockwise seen from +z


def synthetic_planar(root: Path, resolution: int = 24, photos: int = 5) -> dict:
    """A planar folder rendered with a known two-basis SVBRDF (the package's own model): a
    pattern of two materials; cameras and flashes 20-25 cm above the sample like bath_tile."""
    from svflash.brdf import make_basis, shade

    basis = make_basis(torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.2, 0.4]], dtype=torch.float64),
                       torch.tensor([[0.3, 0.3, 0.3], [0.8, 0.8, 0.8]], dtype=torch.float64),
                       torch.tensor([0.3, 0.15], dtype=torch.float64), num_bins=90)
    size = 10.0
    points = grid_points(resolution, size)
    blend = (np.sin(points[:, 0] * 0.9) * np.cos(points[:, 1] * 0.6) > 0).astype(np.float64)   # two tiles
    weights = torch.as_tensor(np.stack([blend, 1 - blend], 1))
    rng = np.random.default_rng(0)
    camera = np.column_stack([rng.uniform(-4, 4, photos), rng.uniform(-4, 4, photos), rng.uniform(20, 25, photos)])
    light = camera + [1.5, 0.5, 0.0]
    power = [100.0] * 3                                # the highlight peaks below 1 (no clipping)
    images = []
    for k in range(photos):
        to_light = light[k] - points
        distance = np.linalg.norm(to_light, axis=1, keepdims=True)
        view = camera[k] - points
        normal = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(len(points), 3)
        view = view / np.linalg.norm(view, axis=1, keepdims=True)
        value = shade(basis, weights, torch.as_tensor(to_light / distance), torch.as_tensor(view),
                      normal, torch.as_tensor(np.asarray(power)[None] / distance ** 2))
        images.append(value.numpy().reshape(resolution, resolution, 3))
    write_planar(root, np.stack(images), size, camera, light, power)
    return {"images": np.stack(images), "camera": camera, "light": light}


def test_loader_reads_back_what_was_written(tmp_path):
    truth = synthetic_planar(tmp_path, resolution=16, photos=3)
    planar = load_planar(tmp_path)
    assert planar.names == ("00.png", "01.png", "02.png")
    np.testing.assert_allclose(planar.camera, truth["camera"])
    stored = np.round(np.clip(truth["images"], 0, 1) ** (1 / 2.2) * 255) / 255
    np.testing.assert_allclose(planar.images, stored ** 2.2, atol=1e-12)       # gamma 2.2 decoded
    halved, _ = resample(planar, 8)
    np.testing.assert_allclose(halved[1, 2, 3], planar.images[1, 4:6, 6:8].mean(axis=(0, 1)), atol=1e-6)


def test_observations_geometry(tmp_path):
    synthetic_planar(tmp_path, resolution=8, photos=2)
    planar = load_planar(tmp_path)
    points = grid_points(8, planar.size)
    usable = np.ones((2, 8, 8), dtype=bool)
    usable[1, 3, 4] = False
    observations = planar_observations(points, planar.images, usable, planar.camera, planar.light, planar.power)
    assert len(observations) == 2 * 64 - 1
    assert (torch.diff(observations.vertex) >= 0).all()
    row = int(((observations.vertex == 3 * 8 + 4) & (observations.photo == 0)).nonzero())
    to_light = planar.light[0] - points[3 * 8 + 4]
    np.testing.assert_allclose(observations.light[row].numpy(), to_light / np.linalg.norm(to_light))
    np.testing.assert_allclose(observations.irradiance[row].numpy(), planar.power / np.sum(to_light ** 2))
    np.testing.assert_allclose(observations.radiance[row].numpy(), planar.images[0, 3, 4])


def test_leave_one_out_recovers_a_known_svbrdf(tmp_path):
    synthetic_planar(tmp_path / "synthetic", resolution=20, photos=6)
    out = planar_real.leave_one_out(tmp_path / "synthetic", resolution=20, num_basis=2, iterations=2,
                                    progress=False)
    summary = out["summary"]
    assert len(summary["photos"]) == 6
    assert summary["mean_loo_psnr_db"] > 35.0, summary["photos"]


def test_script_on_a_subsampled_copy_of_bath_tile(tmp_path):
    if not BATH_TILE.is_dir():
        pytest.skip(f"the real planar set is not at {BATH_TILE} (see ../shared/data/SOURCES.md)")
    planar = load_planar(BATH_TILE)
    count, resolution = 5, 24
    small, _ = resample(planar, resolution)           # averaged in linear values: the copy has no clipping
    copy = tmp_path / "bath_tile_small"
    write_planar(copy, small[:count], planar.size, planar.camera[:count], planar.light[:count], planar.power.tolist())
    json_path, png_path = tmp_path / "loo.json", tmp_path / "loo.png"
    code = planar_real.main(["--capture", str(copy), "--json", str(json_path), "--png", str(png_path),
                             "--resolution", str(resolution), "--num-basis", "3", "--iterations", "2", "--no-progress"])
    assert code == 0
    summary = json.loads(json_path.read_text())
    assert set(summary["photos"][0]) >= {"name", "psnr_db"}
    assert [p["name"] for p in summary["photos"]] == [f"{k:02d}.png" for k in range(count)]
    assert math.isclose(summary["mean_loo_psnr_db"], np.mean([p["psnr_db"] for p in summary["photos"]]))
    # a sane floor, and better than predicting each photo by the mean of the others
    assert summary["mean_loo_psnr_db"] > 17.0                   # measured 19.7 dB
    assert summary["mean_loo_psnr_db"] > summary["mean_baseline_psnr_db"] + 2.0     # baseline 16.1 dB
    from svflash.io.images import read_image
    assert read_image(png_path).shape == (count * resolution + (count - 1) * 4, 3 * resolution + 2 * 4, 3)


def test_bad_folder_is_a_user_error(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    assert planar_real.main(["--capture", str(tmp_path), "--no-progress"]) == 2
    assert "parameters.json" in capsys.readouterr().err
