"""Mitsuba-rendered captures (benchmarks/mitsuba_capture.py): conventions checked against analytic
answers and against svflash's own renderer, and the written capture loads."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("mitsuba")

REPO = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("mitsuba_capture", REPO / "benchmarks" / "mitsuba_capture.py")
mc = importlib.util.module_from_spec(SPEC)
sys.modules["mitsuba_capture"] = mc
SPEC.loader.exec_module(mc)


@pytest.fixture()
def mi():
    return mc.use_variant("scalar_rgb")


def project(point: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """OpenCV projection of a world point ``(3,)`` to pixel coordinates ``(2,)`` (centres at +0.5)."""
    camera = world_to_camera[:3, :3] @ point + world_to_camera[:3, 3]
    pixel = intrinsics @ camera
    return pixel[:2] / pixel[2]


def look_at(centre, target, up) -> np.ndarray:
    from svflash.synth import look_at as synth_look_at

    return synth_look_at(np.asarray(centre, float), np.asarray(target, float), np.asarray(up, float))


def render_bright_dot(mi, point, intrinsics, pose, width, height, spp=64) -> np.ndarray:
    dot = {"type": "sphere", "center": [float(v) for v in point], "radius": 0.002,
           "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}}
    scene = mc.build_scene([], intensity=(0.0, 0.0, 0.0), extra={"dot": dot})
    sensor = mi.load_dict(mc.sensor_dict(intrinsics, pose, width, height, spp))
    return mc.render_radiance(scene, sensor)[..., 0]


def test_to_world_is_a_rotation_with_the_camera_centre(mi):
    pose = look_at([0.3, -0.1, 0.2], [0, 0, 0], [0, 0, 1])
    to_world = mc.opencv_to_mitsuba_to_world(pose)
    assert np.allclose(to_world[:3, :3] @ to_world[:3, :3].T, np.eye(3))
    assert np.isclose(np.linalg.det(to_world[:3, :3]), 1.0)
    assert np.allclose(to_world[:3, 3], [0.3, -0.1, 0.2])
    forward = pose[2, :3]  # OpenCV +z in the world
    assert np.allclose(to_world[:3, 2], forward)  # Mitsuba looks along its +z too
    assert np.allclose(to_world[:3, 0], -pose[0, :3])  # Mitsuba +x = OpenCV -x (left)


@pytest.mark.parametrize("width,height", [(64, 64), (80, 48)])
def test_known_point_lands_on_its_opencv_pixel(mi, width, height):
    """A tiny bright sphere renders where the OpenCV intrinsics and pose project its centre."""
    focal = 0.5 * width / math.tan(math.radians(15))
    intrinsics = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    pose = look_at([0.25, -0.2, 0.15], [0, 0, 0], [0.2, 0, 1])
    for point in (np.array([0.02, 0.01, -0.015]), np.array([-0.03, 0.02, 0.01])):
        expected = project(point, intrinsics, pose)
        assert 8 < expected[0] < width - 8 and 8 < expected[1] < height - 8
        image = render_bright_dot(mi, point, intrinsics, pose, width, height)
        assert image.sum() > 0
        ys, xs = np.mgrid[0:height, 0:width]
        centroid = np.array([(image * (xs + 0.5)).sum(), (image * (ys + 0.5)).sum()]) / image.sum()
        assert np.abs(centroid - expected).max() < 0.1, (centroid, expected)


def test_point_light_irradiance_on_diffuse_plane(mi):
    """Radiance of a Lambertian plane lit by a point light = albedo / pi * I cos / d^2 (I in W/sr)."""
    from svflash.render.shade import pixel_rays

    albedo, intensity = np.array([0.5, 0.3, 0.8]), np.array([0.2, 0.1, 0.05])
    light = np.array([0.03, -0.02, 0.3])
    plane = (np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * 0.3,
             np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0.0, 0.0, 1.0], (4, 1)),
             {"type": "diffuse", "reflectance": {"type": "rgb", "value": albedo.tolist()}})
    scene = mc.build_scene([plane], light_position=light, intensity=intensity)
    size = 32
    focal = 0.5 * size / math.tan(math.radians(25))
    intrinsics = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1.0]])
    pose = look_at([0.05, 0.1, 0.4], [0, 0, 0], [0, 1, 0])
    image = mc.render_radiance(scene, mi.load_dict(mc.sensor_dict(intrinsics, pose, size, size, 256)))

    expected = np.zeros((size, size, 3))
    sub = 8  # the box filter averages over the pixel: average the analytic radiance over 8x8 points too
    for offset in np.ndindex(sub, sub):
        ys, xs = np.mgrid[0:size, 0:size]
        pixels = np.stack([xs.ravel(), ys.ravel()], -1) + (np.array(offset[::-1]) + 0.5) / sub
        origin, directions = pixel_rays(torch.as_tensor(pixels), torch.as_tensor(intrinsics), torch.as_tensor(pose))
        origin, directions = origin.numpy(), directions.numpy()
        hits = origin - directions * (origin[2] / directions[:, 2])[:, None]
        assert np.all(np.abs(hits[:, :2]) < 0.3), "the plane must fill the view"
        to_light = light - hits
        distance = np.linalg.norm(to_light, axis=1)
        cosine = to_light[:, 2] / distance
        radiance = albedo / math.pi * intensity * (cosine / distance ** 2)[:, None]
        expected += radiance.reshape(size, size, 3) / sub ** 2
    relative = np.abs(image / expected - 1)
    assert abs(float((image / expected).mean()) - 1) < 5e-4  # no bias: I is W/sr, no hidden factor
    assert relative.max() < 5e-3, relative.max()  # only the pixel-position noise of 256 samples


def diffuse_scene_and_state(colour, subdivisions=3):
    from svflash.brdf import make_basis
    from svflash.types import State

    vertices, faces, normals = mc.prepare_geometry("bumpy_sphere", subdivisions=subdivisions)
    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(colour)}}
    scene = mc.build_scene([(vertices, faces, normals, bsdf)], intensity=[mc.well_exposed_intensity()] * 3)
    basis = make_basis(torch.tensor([colour], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64),
                       torch.tensor([0.2], dtype=torch.float64))
    state = State(vertices=torch.as_tensor(vertices), faces=torch.as_tensor(faces), normals=torch.as_tensor(normals),
                  basis=basis, weights=torch.ones(len(vertices), 1, dtype=torch.float64))
    return scene, state


def erode(mask: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool minus its one-pixel border (4-neighbourhood)."""
    padded = np.pad(mask, 1)
    return mask & padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]


def test_pure_diffuse_mitsuba_matches_svflash_renderer(mi):
    """Same mesh, normals, cameras and flash: Mitsuba's Lambertian vs svflash's render_view."""
    from svflash.render.rasterize import Rasterizer
    from svflash.render.shade import PointLight, render_view
    from svflash.synth import orbit_cameras

    colour = (0.6, 0.45, 0.3)
    scene, state = diffuse_scene_and_state(colour)
    size = 64
    cameras = orbit_cameras(3, mc.DISTANCE, size, mc.FOV_DEGREES, seed=2)
    intrinsics, poses = cameras.intrinsics.numpy(), cameras.world_to_camera.numpy()
    intensity = torch.full((3,), mc.well_exposed_intensity(), dtype=torch.float64)
    with Rasterizer(state.vertices, state.faces, size, size) as raster:
        for index, image, coverage in mc.render_views(scene, intrinsics, poses, size, size, spp=16):
            light = PointLight(torch.as_tensor(mc.flash_world_position(poses[index])), intensity)
            reference, covered = render_view(state, cameras.intrinsics[index], cameras.world_to_camera[index],
                                             size, size, light, rasterizer=raster)
            covered = covered.numpy()
            assert (coverage != covered).sum() <= 0.01 * covered.sum(), "pixel-centre coverage differs"
            inside = erode(coverage & covered)
            ours = image[inside]
            theirs = reference.permute(1, 2, 0).numpy()[inside]
            peak = np.quantile(theirs, 0.99)
            psnr = 20 * math.log10(peak / np.sqrt(np.mean((ours - theirs) ** 2)))
            assert psnr > 35, psnr
            assert abs(ours.mean() / theirs.mean() - 1) < 0.01


def test_relief_adds_bumps_of_the_given_height():
    height = 0.0005
    vertices, faces, normals = mc.prepare_geometry("sphere", relief=height, seed=1)
    base, _, _ = mc.prepare_geometry("sphere", relief=0.0, seed=1)
    edges = vertices[faces] - vertices[np.roll(faces, 1, axis=1)]
    assert np.linalg.norm(edges, axis=-1).mean() <= mc.RELIEF_WAVELENGTH / 8
    radial = np.linalg.norm(vertices, axis=1) - np.linalg.norm(base, axis=1).mean()
    assert -1e-5 < radial.min() < 0.2 * height and 0.8 * height < radial.max() < height + 1e-5
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    heights = mc.relief_heights(vertices, height, seed=1)
    assert heights.min() >= 0 and heights.max() <= height


def test_material_labels_are_smooth_regions_using_every_material():
    vertices, faces, _ = mc.prepare_geometry("bumpy_sphere")
    labels = mc.material_labels(vertices, 3, seed=0)
    face_labels = mc.material_labels(vertices[faces].mean(1), 3, seed=0)
    assert set(np.unique(labels)) == {0, 1, 2}
    agree = (labels[faces] == face_labels[:, None]).all(1).mean()
    assert agree > 0.9, agree
    parts = mc.split_by_label(vertices, faces, np.zeros_like(vertices), face_labels)
    assert sum(len(f) for _, f, _ in parts.values()) == len(faces)
    materials = mc.random_materials(3, seed=0)
    assert all(0.1 <= m["alpha"] <= 0.4 for m in materials)
    assert len({tuple(m["diffuse_reflectance"]) for m in materials}) == 3


def test_render_capture_writes_a_loadable_capture(mi, tmp_path):
    from svflash.io.capture import load_capture
    from svflash.io.result import load_mesh
    from svflash.synth import orbit_cameras

    out = tmp_path / "mitsuba"
    summary = mc.render_capture(out, photos=3, test_photos=2, resolution=48, spp=4, materials=3, seed=1,
                                progress=False)
    capture = load_capture(out)
    assert len(capture) == 3 and capture.photos.shape == (3, 3, 48, 48) and capture.units == "m"
    assert capture.masks.any(dim=(1, 2)).all() and not capture.masks.all()
    assert torch.allclose(capture.flash.position[0], torch.tensor([0.02, 0.0, 0.0]))
    from svflash.render.observe import flash_positions
    ours = np.stack([mc.flash_world_position(pose) for pose in capture.cameras.world_to_camera.double().numpy()])
    assert np.allclose(ours, flash_positions(capture.to(dtype=torch.float64)).numpy(), atol=1e-6)
    assert float(capture.photos[capture.masks.unsqueeze(1).expand_as(capture.photos)].mean()) > 0.05
    cameras = orbit_cameras(3, mc.DISTANCE, 48, mc.FOV_DEGREES, seed=1)
    assert torch.allclose(capture.cameras.world_to_camera.double(), cameras.world_to_camera, atol=1e-5)
    held_out = load_capture(out / "test_views")
    assert len(held_out) == 2
    assert not torch.allclose(held_out.cameras.world_to_camera[:2], capture.cameras.world_to_camera[:2])
    truth = load_mesh(out / "ground_truth" / "mesh.ply")
    given = load_mesh(out / "mesh.ply")
    assert np.allclose(truth["vertices"], given["vertices"]) and "normals" in truth
    labels = np.load(out / "ground_truth" / "labels.npy")
    assert labels.shape == (len(truth["vertices"]),) and set(np.unique(labels)) <= {0, 1, 2}
    materials = json.loads((out / "ground_truth" / "materials.json").read_text())["materials"]
    assert len(materials) == 3 and all(m["type"] == "roughplastic" for m in materials)
    assert all(0 < d < 1 for m in materials for d in m["svflash_equivalent"]["diffuse"])
    assert summary["photos"] == 3 and 0 <= summary["radiance"]["clipped_fraction"] < 0.05


@pytest.mark.skipif(not Path(mc.LLVM_LIBRARY).exists() and "DRJIT_LIBLLVM_PATH" not in os.environ,
                    reason="llvm_ad_rgb needs libLLVM-19 (apt-get install libllvm19)")
def test_llvm_variant_matches_scalar(tmp_path):
    images = {}
    for variant in ("llvm_ad_rgb", "scalar_rgb"):
        mc.use_variant(variant)
        scene, _ = diffuse_scene_and_state((0.5, 0.5, 0.5), subdivisions=2)
        from svflash.synth import orbit_cameras
        cameras = orbit_cameras(1, mc.DISTANCE, 32, mc.FOV_DEGREES, seed=0)
        _, image, coverage = next(mc.render_views(scene, cameras.intrinsics.numpy(),
                                                  cameras.world_to_camera.numpy(), 32, 32, spp=16))
        images[variant] = image, coverage
    (llvm, llvm_coverage), (scalar, scalar_coverage) = images["llvm_ad_rgb"], images["scalar_rgb"]
    assert (llvm_coverage == scalar_coverage).all()
    inside = erode(scalar_coverage)  # silhouettes differ by Monte Carlo noise: other random sequences
    assert abs(llvm[inside].mean() / scalar[inside].mean() - 1) < 0.005
    assert np.sqrt(np.mean((llvm[inside] - scalar[inside]) ** 2)) < 0.03 * scalar[inside].mean()
