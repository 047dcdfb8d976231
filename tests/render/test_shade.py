"""Per-pixel rendering: pyrender ids + barycentrics vs embree ray casting; ground truth reproduction."""
import json
import math
import subprocess
import sys

import numpy as np
import torch

from svflash.brdf import shade
from svflash.geometry.mesh import safe_normalize
from svflash.io.images import read_image
from svflash.render.shade import PointLight, pixel_rays, render_view


def embree_render(state, intrinsics, world_to_camera, width, height, light):
    """Reference: trimesh/embree ray casting, barycentrics from trimesh, the same BRDF."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(state.vertices.numpy(), state.faces.numpy(), process=False)
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = torch.as_tensor(np.stack([xs.ravel(), ys.ravel()], -1) + 0.5, dtype=torch.float64)
    origin, directions = pixel_rays(pixels, intrinsics, world_to_camera)
    origins = np.repeat(origin.numpy()[None], len(pixels), 0)
    locations, rays, triangles = RayMeshIntersector(mesh).intersects_location(origins, directions.numpy(),
                                                                              multiple_hits=False)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[triangles], locations)
    bary = torch.as_tensor(bary)
    faces = state.faces[torch.as_tensor(triangles)]
    normal = safe_normalize((state.normals[faces] * bary.unsqueeze(-1)).sum(1))
    weights = (state.weights[faces] * bary.unsqueeze(-1)).sum(1)
    points = torch.as_tensor(locations)
    to_light = light.position - points
    distance = to_light.norm(dim=-1, keepdim=True)
    values = shade(state.basis, weights, to_light / distance, -directions[torch.as_tensor(rays)], normal,
                   light.intensity / distance ** 2)
    image = torch.zeros(3, height * width, dtype=torch.float64)
    image[:, torch.as_tensor(rays)] = values.T
    covered = torch.zeros(height * width, dtype=torch.bool)
    covered[torch.as_tensor(rays)] = True
    return image.view(3, height, width), covered.view(height, width)


def test_render_matches_ray_cast_reference(small_scene):
    capture, truth = small_scene
    light = PointLight(torch.tensor([0.3, -0.2, 0.25], dtype=torch.float64), torch.tensor([0.05, 0.04, 0.03]).double())
    for k in range(2):
        args = (capture.cameras.intrinsics[k], capture.cameras.world_to_camera[k], 64, 64)
        ours, ours_covered = render_view(truth, *args, light)
        reference, covered = embree_render(truth, *args, light)
        both = ours_covered & covered
        assert (ours_covered == covered).float().mean() > 0.995  # silhouette pixels may differ
        error = (ours - reference)[:, both].abs().amax(0) / reference.max()
        # exact up to rounding, except where the two pick different triangles at an edge
        assert (error < 1e-9).float().mean() > 0.995
        assert error.max() < 1e-3


def test_render_reproduces_synthetic_photos_through_the_cli(tmp_path, synthetic_capture):
    # svflash synth renders one sample per pixel, so the render that reproduces it does too
    out = tmp_path / "render"
    result = subprocess.run([sys.executable, "-m", "svflash.cli", "render",
                             f"result={synthetic_capture / 'ground_truth'}",
                             f"cameras={synthetic_capture / 'sparse' / '0'}", f"out={out}",
                             f"json={tmp_path / 's.json'}",
                             "supersample=1"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert len(summary["images"]) == 10
    for name in summary["images"]:
        photo = read_image(synthetic_capture / "images" / name)
        render = read_image(out / name)
        mask = read_image(synthetic_capture / "masks" / name.replace(".exr", ".png"), "linear")[..., 0] > 0
        rmse = np.sqrt(np.mean((photo - render)[mask] ** 2))
        psnr = 20 * math.log10(np.percentile(photo[mask], 99) / rmse)
        assert psnr >= 40.0, f"{name}: {psnr:.1f} dB"
        assert (out / "preview" / name.replace(".exr", ".png")).is_file()


def test_render_with_lights_json_uses_the_given_light(tmp_path, synthetic_capture):
    lights = tmp_path / "lights.json"
    lights.write_text(json.dumps({"view_000.exr": {"position": [0.0, 0.0, 10.0], "intensity": [1e-9, 1e-9, 1e-9]}}))
    out = tmp_path / "render"
    result = subprocess.run([sys.executable, "-m", "svflash.cli", "render",
                             f"result={synthetic_capture / 'ground_truth'}",
                             f"cameras={synthetic_capture / 'sparse' / '0'}", f"out={out}", f"lights={lights}"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    dim = read_image(out / "view_000.exr")
    lit = read_image(out / "view_001.exr")
    assert dim.max() < 1e-6 and lit.max() > 0.05


def test_supersampled_render_is_the_mean_of_shifted_single_sample_renders(small_scene):
    """Reference: s² one-sample renders, each with the principal point moved so that its pixel
    centres fall on one sub-pixel of the grid, averaged (a per-sub-pixel loop)."""
    from svflash.render.shade import render_view

    capture, truth = small_scene
    light = PointLight(torch.tensor([0.3, -0.2, 0.25], dtype=torch.float64), torch.tensor([0.05, 0.04, 0.03]).double())
    factor, size = 3, 48
    intrinsics, world_to_camera = capture.cameras.intrinsics[0], capture.cameras.world_to_camera[0]
    ours, covered = render_view(truth, intrinsics, world_to_camera, size, size, light, supersample=factor)
    total = torch.zeros_like(ours)
    any_covered = torch.zeros_like(covered)
    for a in range(factor):
        for b in range(factor):
            shifted = intrinsics.clone()
            shifted[0, 2] -= (a + 0.5) / factor - 0.5
            shifted[1, 2] -= (b + 0.5) / factor - 0.5
            image, hit = render_view(truth, shifted, world_to_camera, size, size, light)
            total += image
            any_covered |= hit
    reference = total / factor ** 2
    assert torch.equal(covered, any_covered)
    error = (ours - reference).abs().amax(0)[covered] / reference.max()
    # exact up to rounding, except where pyrender's float32 raster picks the neighbouring triangle of
    # a sub-pixel on an edge (its value then differs by ~1e-5: the same surface, other barycentrics)
    assert (error < 1e-9).float().mean() > 0.95
    assert (error < 1e-4).float().mean() > 0.995
    assert error.max() < 1e-3
    # the silhouette is antialiased: some pixels are partly covered (between 0 and full radiance)
    single, _ = render_view(truth, intrinsics, world_to_camera, size, size, light)
    assert (ours - single).abs().amax(0)[covered].max() > 1e-3 * reference.max()


def test_supersample_is_checked_before_rendering(small_scene):
    import pytest

    from svflash.render.rasterize import Rasterizer
    from svflash.render.shade import render_view

    capture, truth = small_scene
    light = PointLight(torch.tensor([0.3, -0.2, 0.25], dtype=torch.float64), torch.tensor([0.05, 0.04, 0.03]).double())
    view = (capture.cameras.intrinsics[0], capture.cameras.world_to_camera[0], 32, 32, light)
    with pytest.raises(ValueError, match="supersample=0"):
        render_view(truth, *view, supersample=0)
    with Rasterizer(truth.vertices, truth.faces, 32, 32) as raster, pytest.raises(ValueError, match="64x64"):
        render_view(truth, *view, rasterizer=raster, supersample=2)
