"""svflash.geometry.sfm (pycolmap SfM on CPU), its undistortion, similarity, poses and CUDA probe
modules, and init=colmap on a textured synthetic scene."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import svflash_plugins.init_colmap as plugin  # registers init=colmap
from svflash.errors import UserError
from svflash.geometry import sfm
from svflash.geometry.cuda_probe import cuda_mvs_available
from svflash.geometry.poses import ensure_poses
from svflash.geometry.similarity import scale_to_camera_distance, similarity_transform
from svflash.geometry.undistort import undistort_to_pinhole
from svflash.synth import orbit_cameras

COUNT, RESOLUTION, DISTANCE, FOV = 40, 256, 0.35, 30.0


def render_scene(out: Path, count: int = COUNT, seed: int = 0):
    """A bumpy sphere with a random colour per face (about 6 px per face: texture SIFT can
    match), rendered unlit by svflash's face-id rasterizer from ``orbit_cameras`` poses.
    Writes ``out/images/view_KKK.png`` and ``out/masks/``; returns the true cameras."""
    import trimesh

    from svflash.io.images import write_png
    from svflash.render.rasterize import Rasterizer

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    points = sphere.vertices
    vertices = points * (1 + 0.08 * np.sin(140 * points[:, [0]]) * np.cos(100 * points[:, [1]]))
    rng = np.random.default_rng(seed)
    colours = rng.uniform(0.02, 1.0, size=(len(sphere.faces), 3))
    cameras = orbit_cameras(count, DISTANCE, RESOLUTION, FOV, seed)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    with Rasterizer(torch.as_tensor(vertices), torch.as_tensor(sphere.faces), RESOLUTION, RESOLUTION) as raster:
        for k in range(count):
            ids = raster.face_ids(cameras.intrinsics[k], cameras.world_to_camera[k])[0]
            image = np.where((ids >= 0)[..., None], colours[np.clip(ids, 0, None)], 0.0)
            write_png(out / "images" / f"view_{k:03d}.png", image, srgb=False)
            write_png(out / "masks" / f"view_{k:03d}.png", (ids >= 0).astype(np.float64), srgb=False)
    return cameras


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm_scene")
    cameras = render_scene(root)
    (root / "flash.yaml").write_text("position: [0.0, 0.0, 0.0]\nintensity: [0.05, 0.05, 0.05]\n")
    return root, cameras


@pytest.fixture(scope="module")
def sfm_result(scene, tmp_path_factory):
    root, _ = scene
    return sfm.run_sfm(root / "images", tmp_path_factory.mktemp("sfm_work"), camera_model="PINHOLE", progress=False)


def test_registers_and_recovers_poses(scene, sfm_result):
    from svflash.io.colmap import read_model

    root, cameras = scene
    result = sfm_result
    assert len(result["registered"]) >= 0.9 * COUNT, result
    assert result["unregistered"] == sorted(set(f"view_{k:03d}.png" for k in range(COUNT)) - set(result["registered"]))
    assert result["num_points3D"] > 100 and result["mean_reprojection_error"] < 1.0
    # per-image focals were tried by a last BA and rejected: one focal fits this scene
    assert result["per_image_focal_gain"] is not None and not result["per_image_focal"]
    poses = read_model(result["model_dir"])  # svflash's own reader accepts the model
    assert sorted(poses) == result["registered"]
    index = [int(name[5:8]) for name in result["registered"]]
    true_centres = cameras.centres.numpy()[index]
    recovered = np.stack([poses[n].centre for n in result["registered"]])
    scale, rotation, shift = similarity_transform(recovered, true_centres)
    aligned = scale * recovered @ rotation.T + shift
    residual = np.linalg.norm(aligned - true_centres, axis=1)
    print(f"registered {len(poses)}/{COUNT}, centre residual RMS {np.sqrt((residual ** 2).mean()) / DISTANCE:.2%} "
          f"max {residual.max() / DISTANCE:.2%} of the camera distance; {result['seconds']}")
    assert np.sqrt((residual ** 2).mean()) < 0.02 * DISTANCE
    assert residual.max() < 0.05 * DISTANCE
    # focal lengths refined per image stay near the truth
    true_focal = 0.5 * RESOLUTION / math.tan(math.radians(FOV) / 2)
    focals = np.array([p.intrinsics[0, 0] for p in poses.values()])
    assert np.abs(focals / true_focal - 1).max() < 0.05, focals


def test_scale_to_camera_distance_gives_capture_units(scene, sfm_result, tmp_path):
    """After scaling to the measured camera distance, the similarity to the true cameras has scale 1."""
    from svflash.io.colmap import read_model

    _, cameras = scene
    model = tmp_path / "model"
    shutil.copytree(sfm_result["model_dir"], model)
    factor = scale_to_camera_distance(model, DISTANCE)
    poses = read_model(model)
    names = sorted(poses)
    recovered = np.stack([poses[n].centre for n in names])
    true_centres = cameras.centres.numpy()[[int(n[5:8]) for n in names]]
    scale, _, _ = similarity_transform(recovered, true_centres)
    assert factor > 0 and abs(scale - 1.0) < 0.02, (factor, scale)
    with pytest.raises(UserError, match="camera_distance"):
        scale_to_camera_distance(model, 0.0)


def test_known_intrinsics_stay_fixed(scene, tmp_path):
    """Given the true intrinsics with refine_intrinsics=False, every camera keeps them exactly
    (no per-image focal lengths) and the poses are as good as with estimated intrinsics."""
    from svflash.io.colmap import read_model

    root, cameras = scene
    known = [float(v) for v in (cameras.intrinsics[0, 0, 0], cameras.intrinsics[0, 1, 1],
                                cameras.intrinsics[0, 0, 2], cameras.intrinsics[0, 1, 2])]
    result = sfm.run_sfm(root / "images", tmp_path, camera_model="PINHOLE", progress=False,
                         camera_params=known, refine_intrinsics=False)
    assert len(result["registered"]) >= 0.9 * COUNT, result
    assert result["per_image_focal_gain"] is None and not result["per_image_focal"]
    poses = read_model(result["model_dir"])
    for pose in poses.values():
        assert np.allclose(pose.intrinsics[[0, 1, 0, 1], [0, 1, 2, 2]], known, rtol=0, atol=1e-9)
    names = sorted(poses)
    recovered = np.stack([poses[n].centre for n in names])
    true_centres = cameras.centres.numpy()[[int(n[5:8]) for n in names]]
    scale, rotation, shift = similarity_transform(recovered, true_centres)
    residual = np.linalg.norm(scale * recovered @ rotation.T + shift - true_centres, axis=1)
    assert np.sqrt((residual ** 2).mean()) < 0.02 * DISTANCE


@pytest.mark.parametrize("model, params, refine, message", [
    ("PINHOLE", [1.0, 2.0, 3.0], True, "4 numbers fx,fy,cx,cy"),
    ("PINHOLE", ["a", 1, 1, 1], True, "must be numbers"),
    ("PINHOLE", [300.0, -300.0, 128.0, 128.0], True, "is not a camera"),
    ("SIMPLE_RADIAL", [300.0, 300.0, 128.0, 128.0], True, "is not a camera"),   # fx,fy,cx,cy read as f,cx,cy,k
    ("PINHOLE", None, False, "needs the known intrinsics")])
def test_bad_camera_params_are_refused_before_any_work(scene, tmp_path, model, params, refine, message):
    root, _ = scene
    with pytest.raises(UserError, match=message):
        sfm.run_sfm(root / "images", tmp_path / "work", camera_model=model, progress=False,
                    camera_params=params, refine_intrinsics=refine)
    assert not (tmp_path / "work").exists()


def test_camera_params_principal_point_must_lie_in_the_photos(scene, tmp_path):
    root, _ = scene
    with pytest.raises(UserError, match="lies outside the 256x256 photos"):
        sfm.run_sfm(root / "images", tmp_path / "work", camera_model="PINHOLE", progress=False,
                    camera_params=[300.0, 300.0, 1000.0, 128.0], refine_intrinsics=False)


def test_noise_images_are_unregistered_and_left_out(scene, tmp_path):
    """ensure_poses: 2 pure-noise photos are listed as unregistered and not linked; the result
    loads with load_capture."""
    from svflash.io.capture import load_capture
    from svflash.io.images import write_png

    root, _ = scene
    capture = tmp_path / "capture"
    (capture / "images").mkdir(parents=True)
    for path in sorted((root / "images").iterdir())[:24]:
        shutil.copy(path, capture / "images" / path.name)
    shutil.copy(root / "flash.yaml", capture / "flash.yaml")
    rng = np.random.default_rng(7)
    for name in ("noise_a.png", "noise_b.png"):
        write_png(capture / "images" / name, rng.uniform(size=(RESOLUTION, RESOLUTION, 3)), srgb=False)
    report = {}
    out = ensure_poses(capture, tmp_path / "output", progress=False, report=report)
    assert set(report["unregistered"]) >= {"noise_a.png", "noise_b.png"}
    assert report["sfm_registered"] >= 22 and report["sfm_registered"] + report["sfm_unregistered"] == 26
    linked = sorted(p.name for p in (out / "images").iterdir())
    assert linked == report["registered"] and "noise_a.png" not in linked
    loaded = load_capture(out, progress=False)
    assert len(loaded) == report["sfm_registered"]
    # a capture with its own model is returned as is
    assert ensure_poses(out, tmp_path / "other", progress=False) == out


def test_too_few_photos_error(scene, tmp_path):
    root, _ = scene
    capture = tmp_path / "two"
    (capture / "images").mkdir(parents=True)
    for name in ("view_000.png", "view_001.png"):
        shutil.copy(root / "images" / name, capture / "images" / name)
    with pytest.raises(UserError, match=r"SfM registered [0-2] of 2 photos.*add more overlapping photos \(60\+"):
        ensure_poses(capture, tmp_path / "output", progress=False)


def test_undistort_to_pinhole(tmp_path):
    """A SIMPLE_RADIAL model becomes PINHOLE; the photo is resampled through the distortion:
    a point projected by the distorted camera lands where the pinhole camera projects it."""
    import pycolmap

    from svflash.io.images import read_image, write_exr

    width = height = 64
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=width, height=height, params=[60.0, 32.0, 32.0, -0.2],
                             camera_id=1)
    reconstruction.add_camera_with_trivial_rig(camera)
    image = pycolmap.Image(name="photo.exr", camera_id=1, image_id=1)
    reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    (tmp_path / "model").mkdir()
    reconstruction.write_text(str(tmp_path / "model"))
    point = np.array([0.3, -0.2, 1.0])
    distorted = camera.img_from_cam(point[None])[0]
    picture = np.zeros((height, width, 3), np.float32)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    picture[..., 0] = np.exp(-((u - distorted[0]) ** 2 + (v - distorted[1]) ** 2) / 4.0) * 5.0  # HDR > 1
    (tmp_path / "images").mkdir()
    write_exr(tmp_path / "images" / "photo.exr", picture)
    result = undistort_to_pinhole(tmp_path / "model", tmp_path / "images", tmp_path / "out")
    assert result["cameras_undistorted"] == 1
    new = pycolmap.Reconstruction(result["model_dir"])
    pinhole = new.cameras[1]
    assert pinhole.model.name == "PINHOLE"
    out = read_image(Path(result["image_dir"]) / "photo.exr")
    peak = np.unravel_index(np.argmax(out[..., 0]), out.shape[:2])
    expected = pinhole.img_from_cam(point[None])[0] - 0.5
    assert abs(peak[1] - expected[0]) <= 1 and abs(peak[0] - expected[1]) <= 1
    assert out[..., 0].max() > 3.0  # still linear HDR


def test_cuda_mvs_probe_is_a_bool():
    value = cuda_mvs_available()
    assert isinstance(value, bool)


def test_colmap_init_stage(scene, tmp_path, monkeypatch):
    """init=colmap: prepare() runs SfM, the stage builds the visual hull and records the counts."""
    from svflash.io.capture import load_capture
    from svflash.registry import get_stage

    root, _ = scene
    capture = tmp_path / "capture"
    capture.mkdir()
    for name in ("images", "masks", "flash.yaml"):
        (capture / name).symlink_to(root / name)
    assert get_stage("init", "colmap") is plugin.ColmapInit
    directory = plugin.ColmapInit.prepare(capture, tmp_path / "output", progress=False)
    loaded = load_capture(directory, dtype=torch.float64, progress=False)
    monkeypatch.setattr(plugin, "cuda_mvs_available", lambda: False)
    stage = plugin.ColmapInit({"resolution": 48, "target_vertices": 2000})
    try:
        state = stage(loaded, None)
    except UserError as error:  # init=visual_hull missing: the stage says so
        assert "init=visual_hull" in str(error)
        return
    print(state.info)
    assert state.info["sfm_registered"] == len(loaded) >= 36
    assert state.info["mvs"] is False and state.info["init_fallback"].startswith("visual_hull")
    assert len(state.faces) > 100


def test_run_from_photos_and_masks_alone(scene, tmp_path):
    """`svflash run capture=DIR output=OUT` with no poses and no mesh: init=auto runs SfM, starts
    from the visual hull (no CUDA here) and finishes an iteration."""
    import json

    from svflash.cli import main

    root, _ = scene
    capture = tmp_path / "photos_only"
    capture.mkdir()
    for name in ("images", "masks", "flash.yaml"):
        (capture / name).symlink_to(root / name)
    output = tmp_path / "out"
    code = main(["run", f"capture={capture}", f"output={output}", "pipeline.max_iterations=1", "progress=false",
                 "init.target_vertices=3000", "init.resolution=64"])
    assert code == 0
    metrics = json.loads((output / "metrics.json").read_text())
    assert metrics["init"]["init_choice"] == "colmap"
    assert metrics["init"]["sfm_registered"] >= 36 and metrics["init"]["mvs"] is False
    assert metrics["init"]["init_fallback"].startswith("visual_hull")
    assert (output / "sfm" / "sparse" / "0").is_dir() and (output / "mesh.ply").is_file()
    assert len(metrics["iterations"]) == 1 and metrics["iterations"][0]["test_rmse"] > 0
    assert not (capture / "sparse").exists()  # nothing written into the user's capture
