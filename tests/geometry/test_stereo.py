"""Multi-view stereo (svflash.geometry.stereo, init=mvs) on a textured sphere with a dent that
the visual hull cannot see, rendered by the package's renderer (Lambertian texture, flash)."""
import math

import numpy as np
import pytest
import torch

from svflash.geometry import stereo


def dented_sphere(subdivisions: int = 5, radius: float = 0.05, depth: float = 0.012):
    """An icosphere with a smooth dent ``depth`` deep around +x (a bowl the hull bridges)."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    vertices = np.asarray(mesh.vertices, np.float64)
    direction = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    angle = np.arccos(np.clip(direction[:, 0], -1, 1))
    dent = depth * np.clip(1 - angle / 0.6, 0, None) ** 2 * (3 - 2 * np.clip(1 - angle / 0.6, 0, None))
    return vertices - direction * dent[:, None], np.asarray(mesh.faces, np.int64), angle < 0.6


@pytest.fixture(scope="module")
def capture_and_truth():
    from support import flash_capture

    from svflash.reflectance import unit_diffuse_bases
    from svflash.types import State

    vertices, faces, in_dent = dented_sphere()
    generator = np.random.default_rng(0)
    albedo = generator.uniform(0.1, 0.9, size=(len(vertices), 3))   # a speckle of colours
    state = State(vertices=torch.as_tensor(vertices), faces=torch.as_tensor(faces),
                  basis=unit_diffuse_bases(3, 90), weights=torch.as_tensor(albedo))
    capture = flash_capture(state, seed=2)
    return capture, (vertices, faces, in_dent)


def test_neighbours_lie_in_the_angle_range():
    centres = torch.tensor([[1.0, 0, 0], [math.cos(0.2), math.sin(0.2), 0], [math.cos(0.5), math.sin(0.5), 0],
                            [math.cos(1.5), math.sin(1.5), 0], [1.0, 0.001, 0]], dtype=torch.float64)
    chosen = stereo.choose_neighbours(centres, torch.zeros(3, dtype=torch.float64), 3, 5.0, 45.0)
    assert chosen[0] == [1, 2]          # 11.5 and 28.6 degrees; 86 and 0.06 degrees are out of range
    assert 4 not in chosen[0] and 3 not in chosen[0]


def test_chromaticity_ignores_shading_and_its_axis_follows_the_texture():
    generator = torch.Generator().manual_seed(0)
    albedo = torch.rand(3, 20, 20, generator=generator, dtype=torch.float64) + 0.1
    shading = torch.linspace(0.2, 1.0, 20, dtype=torch.float64).view(1, 1, 20)
    assert torch.allclose(stereo.log_chromaticity(albedo * shading, floor=0.0),
                          stereo.log_chromaticity(albedo, floor=0.0))
    # texture that varies only from red to blue: the axis is log(r/mean) - log(g/mean) free of green
    t = torch.linspace(0, 1, 400, dtype=torch.float64).view(20, 20)
    photo = torch.stack([0.2 + 0.6 * t, torch.full_like(t, 0.4), 0.8 - 0.6 * t])
    axis = stereo.chromatic_axis(photo[None], torch.ones(1, 20, 20, dtype=torch.bool))
    values = stereo.matching_image(photo, torch.ones(20, 20, dtype=torch.bool), 1.0, "chroma", axis)[0]
    chroma = stereo.log_chromaticity(photo).flatten(1)                         # (2, N)
    across = torch.stack([-axis[1], axis[0]]) @ chroma
    assert float(values.std()) > 10 * float(across.std())                    # the axis carries the texture
    assert abs(float(torch.corrcoef(torch.stack([values.flatten(), t.flatten()]))[0, 1])) > 0.95


def test_window_statistics_match_a_direct_computation():
    generator = torch.Generator().manual_seed(0)
    values = torch.rand(12, 14, generator=generator, dtype=torch.float64)
    valid = torch.rand(12, 14, generator=generator) > 0.3
    share, mean, variance = stereo.window_statistics(values, valid, 3)
    y, x = 5, 7
    patch, ok = values[y - 1:y + 2, x - 1:x + 2], valid[y - 1:y + 2, x - 1:x + 2]
    assert math.isclose(float(share[y, x]), float(ok.double().mean()), rel_tol=1e-12)
    assert math.isclose(float(mean[y, x]), float(patch[ok].mean()), rel_tol=1e-12)
    assert math.isclose(float(variance[y, x]), float(patch[ok].var(unbiased=False)), rel_tol=1e-9)


def test_hull_membership_agrees_with_the_carved_grid(capture_and_truth):
    from svflash.geometry.visual_hull import carve
    from svflash_plugins.init_mvs import hull_membership

    capture, _ = capture_and_truth
    grid = carve(capture.masks, capture.cameras.intrinsics, capture.cameras.world_to_camera, resolution=48,
                 min_views=12)
    inside = hull_membership(grid, 0.0)
    index = torch.stack(torch.meshgrid(*[torch.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    centres = grid.origin + grid.voxel_size * index.double()
    assert torch.equal(inside(centres).reshape(grid.shape), grid.field < 0)
    assert not bool(inside(torch.tensor([[10.0, 0.0, 0.0]], dtype=torch.float64)).any())


def test_sweep_finds_the_dent_the_hull_bridges(capture_and_truth):
    """Depths recovered in a view looking into the dent: close to the true surface, and far
    from the hull where the dent is."""
    from svflash.geometry.visual_hull import carve, hull_surface
    from svflash.render.rasterize import Rasterizer
    from svflash_plugins.init_mvs import hull_membership

    capture, (vertices, faces, _) = capture_and_truth
    grid = carve(capture.masks, capture.cameras.intrinsics, capture.cameras.world_to_camera, resolution=96,
                 min_views=12)
    hull_vertices, hull_faces = hull_surface(grid, 0.5)
    centres = capture.cameras.centres
    reference = int(torch.argmax(centres[:, 0] / centres.norm(dim=-1)))          # the camera nearest +x
    options = stereo.MatchOptions(window=5, steps=40, front_margin=0.002, max_depth=0.02, min_ncc=0.6,
                                  signal="chroma", min_texture=0.02)
    neighbours = stereo.choose_neighbours(centres, torch.zeros(3, dtype=torch.float64), 4)
    axis = stereo.chromatic_axis(capture.photos, capture.masks)
    images, usable = zip(*[stereo.matching_image(p, m, 1.0, "chroma", axis)
                           for p, m in zip(capture.photos, capture.masks)])
    images, usable = torch.stack(images), torch.stack(usable)
    k, pose = capture.cameras.intrinsics, capture.cameras.world_to_camera
    with Rasterizer(hull_vertices, hull_faces, 128, 128, face_ids=False) as raster:
        front = torch.from_numpy(raster.depth(k[reference], pose[reference])).double()
    with Rasterizer(vertices, faces, 128, 128, face_ids=False) as raster:
        true_depth = torch.from_numpy(raster.depth(k[reference], pose[reference])).double()
    depth, score = stereo.sweep_depth(reference, images, usable, capture.masks, k, pose, front,
                                      neighbours[reference], hull_membership(grid, 0.004), options)
    matched = (depth > 0) & (true_depth > 0)
    assert float(matched.double().sum() / (true_depth > 0).sum()) > 0.5
    error = (depth - true_depth)[matched].abs()
    assert float(error.median()) < 0.001, float(error.median())            # 1 mm on a 10 cm sphere
    dent = matched & ((true_depth - front) > 0.004)                          # pixels where the hull is 4+ mm off
    assert int(dent.sum()) > 20
    assert float((depth - true_depth)[dent].abs().median()) < 0.5 * float((front - true_depth)[dent].abs().median())


def test_mvs_init_is_closer_to_the_truth_than_the_hull(capture_and_truth):
    from svflash.geometry.surface import hausdorff
    from svflash.registry import get_stage

    capture, (vertices, faces, in_dent) = capture_and_truth
    hull = get_stage("init", "visual_hull")({"resolution": 96, "target_vertices": 8000})(capture, None)
    mvs = get_stage("init", "mvs")({"resolution": 96, "target_vertices": 8000, "scale": 1.0, "window": 5,
                                    "steps": 40})(capture, None)
    assert mvs.info["stereo_points"] > 1000
    dent_vertices = vertices[in_dent]

    def dent_distance(state) -> float:
        """Mean distance from the dent's true vertices to the mesh."""
        import trimesh
        mesh = trimesh.Trimesh(state.vertices.numpy(), state.faces.numpy(), process=False)
        return float(np.abs(trimesh.proximity.signed_distance(mesh, dent_vertices)).mean())

    assert dent_distance(mvs) < 0.5 * dent_distance(hull), (dent_distance(mvs), dent_distance(hull))
    overall_mvs = hausdorff(vertices, faces, mvs.vertices.numpy(), mvs.faces.numpy())["mean"]
    overall_hull = hausdorff(vertices, faces, hull.vertices.numpy(), hull.faces.numpy())["mean"]
    assert overall_mvs < overall_hull
