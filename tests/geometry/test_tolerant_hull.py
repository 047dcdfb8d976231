"""A visual hull that tolerates a few masks' misses (issue 15): ``max_rejections``.

The scene: a sphere with a thin cylinder 'leg' below it, seen by 30 photos; the leg is erased
from the 3 masks where it shows most (10%), as thresholding erases a dark leg."""
from __future__ import annotations

import dataclasses
import logging
import math
from typing import Tuple

import numpy as np
import pytest
import torch
import trimesh
from scipy.ndimage import binary_dilation

from svflash.config import ConfigError
from svflash.geometry import visual_hull as vh
from svflash.render.rasterize import Rasterizer
from svflash.synth import orbit_cameras, view_names
from svflash.types import Cameras, Capture, Flash
from svflash_plugins.init_auto import AutoInit, forwarded_options
from svflash_plugins.init_colmap import ColmapInit
from svflash_plugins.init_visual_hull import VisualHullInit, most_rejecting

LEG_RADIUS = 0.01
LEG_BOTTOM, LEG_TOP = -0.11, -0.03          # the sphere (radius 0.05) ends at z = -0.05
BOUNDS = torch.tensor([[-0.065, -0.065, -0.12], [0.065, 0.065, 0.065]])
RESOLUTION = 64
MIN_VIEWS = 15
TOLERANCE = 0.15                            # floor(0.15 * 30) = 4 of the 30 photos may reject a voxel


def _coverage(mesh: trimesh.Trimesh, cameras) -> torch.Tensor:
    """``(K, H, W)`` bool: the mesh's pixels in each camera."""
    with Rasterizer(mesh.vertices, mesh.faces, cameras.width, cameras.height) as raster:
        ids = [raster.face_ids(cameras.intrinsics[k], cameras.world_to_camera[k])[0] for k in range(len(cameras))]
    return torch.from_numpy(np.stack(ids) >= 0)


def _horse() -> Tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The body (a sphere of radius 0.05 at the origin) and the leg (a cylinder below it)."""
    leg = trimesh.creation.cylinder(radius=LEG_RADIUS, height=LEG_TOP - LEG_BOTTOM, sections=32)
    leg.apply_translation([0.0, 0.0, 0.5 * (LEG_TOP + LEG_BOTTOM)])
    return trimesh.creation.icosphere(subdivisions=4, radius=0.05), leg


def _masks(cameras: Cameras) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(K, H, W)`` bool masks of the body and of the leg in each camera."""
    body, leg = _horse()
    return _coverage(body, cameras), _coverage(leg, cameras)


@pytest.fixture(scope="module")
def leg_scene():
    """Cameras, clean masks, masks with the leg erased in 3 photos, and those photos' indices."""
    cameras = orbit_cameras(30, 0.35, 128, 45.0, seed=0)
    body, limb = _masks(cameras)
    clean = body | limb
    shown = (limb & ~body).flatten(1).sum(1)
    missing = shown.argsort(descending=True)[:3]
    assert int(shown[missing].min()) > 200, "the erased photos must show the leg well"
    erased = clean.clone()
    erased[missing] = body[missing]
    return cameras, clean, erased, sorted(missing.tolist())


def _carve(cameras, masks, max_rejections=0.0, bounds=BOUNDS, **kwargs):
    return vh.carve(masks, cameras.intrinsics, cameras.world_to_camera, bounds, RESOLUTION, MIN_VIEWS,
                    max_rejections=max_rejections, **kwargs)


def _leg_core(grid: vh.HullGrid) -> torch.Tensor:
    """``(X, Y, Z)`` bool: voxel centres a voxel inside the leg, away from the sphere."""
    dims = grid.shape
    index = torch.stack(torch.meshgrid(*[torch.arange(n) for n in dims], indexing="ij"), dim=-1)
    centres = grid.origin + grid.voxel_size * index.to(torch.float64)
    radial = centres[..., :2].norm(dim=-1)
    height = centres[..., 2]
    return (radial < LEG_RADIUS - grid.voxel_size) & (height > LEG_BOTTOM + grid.voxel_size) & (height < -0.06)


@pytest.fixture(scope="module")
def hulls(leg_scene):
    cameras, clean, erased, _ = leg_scene
    return {"clean": _carve(cameras, clean), "erased": _carve(cameras, erased),
            "erased, tolerant": _carve(cameras, erased, TOLERANCE),
            "clean, tolerant": _carve(cameras, clean, TOLERANCE)}


def test_the_strict_hull_loses_the_leg_and_the_tolerant_hull_keeps_it(hulls):
    core = _leg_core(hulls["clean"])
    assert int(core.sum()) > 200
    share = {name: float(grid.occupancy[core].float().mean()) for name, grid in hulls.items()}
    assert share["clean"] > 0.99, share
    assert share["erased"] < 0.05, f"3 masks without the leg should cut it off: {share}"
    assert share["erased, tolerant"] >= 0.99 * share["clean"], share


def test_the_tolerant_bounds_hold_the_leg(leg_scene):
    """Without a box the bounds come from the same tolerant carving, so the leg is in them."""
    cameras, _, erased, _ = leg_scene
    grid = _carve(cameras, erased, TOLERANCE, bounds=None)
    assert float(grid.bounds[0, 2]) < LEG_BOTTOM
    index = torch.nonzero(grid.occupancy)
    lowest = float(grid.origin[2] + grid.voxel_size * index[:, 2].min())
    assert lowest < LEG_BOTTOM + 2 * grid.voxel_size


def test_with_clean_masks_the_tolerant_hull_is_within_a_voxel_of_the_strict_one(hulls):
    strict, tolerant = hulls["clean"], hulls["clean, tolerant"]
    assert bool((strict.occupancy <= tolerant.occupancy).all()), "allowing rejections must never carve more"
    extra = tolerant.occupancy & ~strict.occupancy
    assert int(extra.sum()) < 0.1 * int(strict.occupancy.sum())
    # every extra voxel touches the strict hull (26-neighbours) and lies within a voxel of its surface
    touching = torch.from_numpy(binary_dilation(strict.occupancy.numpy(), np.ones((3, 3, 3), bool)))
    assert bool((extra <= touching).all())
    assert float(strict.field[extra].max()) < strict.voxel_size


def test_narrow_band_tolerant_carving_equals_dense_carving(leg_scene, hulls):
    cameras, _, erased, _ = leg_scene
    dense = _carve(cameras, erased, TOLERANCE, narrow_band=False)
    band = hulls["erased, tolerant"]
    assert torch.equal(band.occupancy, dense.occupancy)
    assert torch.allclose(band.field, dense.field, atol=1e-7)


def test_no_allowed_rejection_is_the_strict_field_bit_for_bit(leg_scene, hulls):
    """0.02 * 30 views < 1: the top-k path with k = 0 everywhere gives the maximum exactly."""
    cameras, _, erased, _ = leg_scene
    assert torch.equal(_carve(cameras, erased, 0.02).field, hulls["erased"].field)
    assert torch.equal(_carve(cameras, erased, 0.0).field, hulls["erased"].field)


def test_the_report_names_the_masks_that_miss_the_leg(leg_scene, hulls):
    cameras, _, erased, missing = leg_scene
    grid = hulls["erased, tolerant"]
    tolerated, per_photo = vh.tolerated_voxels(grid, erased, cameras.intrinsics, cameras.world_to_camera)
    core = _leg_core(grid)
    assert bool(tolerated[core].all()), "the leg is inside only thanks to the tolerance"
    assert bool((tolerated <= grid.occupancy).all())
    assert sorted(per_photo.argsort(descending=True)[:3].tolist()) == missing
    assert int(per_photo[missing].min()) >= int(core.sum())         # each rejects the whole leg
    # the strict hull has nothing that a photo rejects
    strict, _ = vh.tolerated_voxels(hulls["erased"], erased, cameras.intrinsics, cameras.world_to_camera)
    assert int(strict.sum()) < 0.001 * int(hulls["erased"].occupancy.sum())


# ------------------------------------------------------------------------------------------------
# the k-th largest field against a slow reference

def _reference_field(masks, cameras, grid, max_rejections, min_views, band):
    """Per voxel, per photo: project (float64), sample the distance map bilinearly, sort."""
    maps = vh.mask_distance_maps(masks).numpy().astype(np.float64)
    height, width = masks.shape[1:]
    intrinsics, poses = cameras.intrinsics.numpy(), cameras.world_to_camera.numpy()
    field = np.empty(grid.shape)
    for index in np.ndindex(*grid.shape):
        point = grid.origin.numpy() + grid.voxel_size * np.asarray(index, np.float64)
        lateral = []
        for k in range(len(masks)):
            camera = poses[k, :3, :3] @ point + poses[k, :3, 3]
            u, v = (intrinsics[k, :2, :2] @ (camera[:2] / camera[2])) + intrinsics[k, :2, 2]
            if camera[2] <= 0 or not (0 < u < width and 0 < v < height):
                continue
            x, y = min(max(u - 0.5, 0), width - 1), min(max(v - 0.5, 0), height - 1)   # border padding
            x0, y0 = min(int(x), width - 2), min(int(y), height - 2)
            fx, fy = x - x0, y - y0
            pixels = ((1 - fy) * ((1 - fx) * maps[k, y0, x0] + fx * maps[k, y0, x0 + 1])
                      + fy * ((1 - fx) * maps[k, y0 + 1, x0] + fx * maps[k, y0 + 1, x0 + 1]))
            focal = 0.5 * (intrinsics[k, 0, 0] + intrinsics[k, 1, 1])
            lateral.append(pixels * camera[2] / focal)
        if len(lateral) < min_views:
            field[index] = band
            continue
        allowed = math.floor(max_rejections * len(lateral) + 1e-9)
        field[index] = np.sort(lateral)[::-1][allowed]
    return np.clip(field, -band, band)


def _with_closeups(cameras: Cameras, which: torch.Tensor, zoom: float = 2.0) -> Cameras:
    """The cameras ``which`` and, zoomed ``zoom`` times, the first two of them again (their frames
    cut through the object, so voxels near the surface are seen by 10, 11 or 12 photos)."""
    closeups = cameras.intrinsics[which[:2]].clone()
    closeups[:, :2, :2] *= zoom
    return Cameras(torch.cat([cameras.intrinsics[which], closeups]),
                   torch.cat([cameras.world_to_camera[which], cameras.world_to_camera[which[:2]]]),
                   cameras.width, cameras.height)


@pytest.mark.parametrize("max_rejections", [0.0, 0.1, 0.25])
def test_tolerant_field_matches_a_per_voxel_loop(leg_scene, max_rejections):
    cameras, _, erased, _ = leg_scene
    which = torch.arange(1, 30, 3)                   # 10 photos, 2 of them (22, 25) without the leg
    sub = _with_closeups(cameras, which)
    body, limb = _masks(sub.index(torch.arange(10, 12)))
    masks = torch.cat([erased[which], body | limb])
    bounds = torch.tensor([[-0.06, -0.06, -0.11], [0.06, 0.06, 0.06]])
    grid = vh.carve(masks, sub.intrinsics, sub.world_to_camera, bounds, 14, 3, narrow_band=False,
                    max_rejections=max_rejections)
    band = 3.0 * grid.voxel_size
    near = grid.field.abs() < band
    assert len(torch.unique(grid.views[near])) == 3, "the test needs voxels near the surface seen by 10, 11, 12"
    expected = _reference_field(masks, sub, grid, max_rejections, 3, band)
    assert np.abs(grid.field.numpy() - expected).max() < 1e-3 * grid.voxel_size
    if max_rejections > 0:   # the test would notice the maximum
        strict = _reference_field(masks, sub, grid, 0.0, 3, band)
        assert np.abs(strict - expected).max() > grid.voxel_size


def test_tolerant_field_picks_the_k_plus_first_largest_of_the_photos_that_see():
    inf = -math.inf
    lateral = torch.tensor([[3.0, 1.0, inf, 5.0],
                            [2.0, inf, inf, 4.0],
                            [1.0, 2.0, inf, 3.0],
                            [0.0, 0.5, inf, 2.0],
                            [-1.0, 0.0, 7.0, 1.0]])
    views = torch.tensor([5, 4, 1, 5], dtype=torch.int16)
    assert vh.allowed_rejections(views, 0.25).tolist() == [1, 1, 0, 1]
    assert vh.tolerant_field(lateral, views, 0.25).tolist() == [2.0, 1.0, 7.0, 4.0]
    assert vh.tolerant_field(lateral, views, 0.45).tolist() == [1.0, 1.0, 7.0, 3.0]     # k = 2, 1, 0, 2
    assert vh.tolerant_field(lateral, views, 0.0).tolist() == [3.0, 2.0, 7.0, 5.0]
    assert vh.allowed_rejections(torch.tensor([10, 100]), 0.29).tolist() == [2, 29]   # 0.29 * 100 = 28.999...
    with pytest.raises(ValueError, match="max_rejections=0.5"):
        vh.check_max_rejections(0.5)


# ------------------------------------------------------------------------------------------------
# the stage

def _capture(cameras, masks) -> Capture:
    count = len(masks)
    return Capture(names=[f"{name}.exr" for name in view_names(count)],
                   photos=torch.zeros(count, 3, cameras.height, cameras.width), masks=masks, cameras=cameras,
                   flash=Flash(torch.zeros(count, 3), torch.ones(count, 3)), train=torch.ones(count, dtype=torch.bool))


def test_the_stage_reports_what_the_tolerance_kept(leg_scene, caplog):
    cameras, _, erased, missing = leg_scene
    capture = _capture(cameras, erased)
    config = VisualHullInit.Config(resolution=RESOLUTION, min_views=MIN_VIEWS, poisson_depth=0, refine="none",
                                   bounds=BOUNDS.reshape(-1).tolist())
    with caplog.at_level(logging.INFO, logger="svflash_plugins.init_visual_hull"):
        grid, _, _, info = VisualHullInit(dataclasses.replace(config, max_rejections=TOLERANCE)).carve_surface(capture)
    assert info["max_rejections"] == TOLERANCE
    assert info["tolerated_voxels"] == int(vh.tolerated_voxels(grid, erased, cameras.intrinsics,
                                                               cameras.world_to_camera)[0].sum()) > 0
    assert info["tolerated_share"] == pytest.approx(info["tolerated_voxels"] / int(grid.occupancy.sum()))
    named = [part.split(" (")[0] for part in info["most_rejecting"].split(", ")]
    assert sorted(named) == sorted(capture.names[k] for k in missing)
    lines = [r.getMessage() for r in caplog.records if "init.max_rejections" in r.getMessage()]
    assert len(lines) == 1 and f"kept {info['tolerated_voxels']} voxels" in lines[0]
    assert capture.names[missing[0]] in lines[0]
    assert bool(grid.occupancy[_leg_core(grid)].all())

    _, _, _, strict = VisualHullInit(config).carve_surface(capture)
    assert (strict["max_rejections"], strict["tolerated_voxels"], strict["most_rejecting"]) == (0.0, 0, "")
    assert strict["hull_voxels"] < info["hull_voxels"]


def test_most_rejecting_lists_the_top_photos_with_counts():
    names = ["a.exr", "b.exr", "c.exr", "d.exr"]
    assert most_rejecting(names, torch.tensor([3, 9, 0, 9]), limit=3) == "b.exr (9), d.exr (9), a.exr (3)"
    assert most_rejecting(names, torch.tensor([0, 2, 0, 0])) == "b.exr (2)"
    assert most_rejecting(names, torch.zeros(4, dtype=torch.int64)) == ""


@pytest.mark.parametrize("value", [-0.1, 0.5, 0.7, "many", float("nan")])
def test_the_key_is_validated(value):
    with pytest.raises(ConfigError, match=r"init.max_rejections=.*(>= 0.0 and < 0.5|finite)") as error:
        VisualHullInit({"max_rejections": value})
    assert "\n" not in str(error.value)


def test_init_auto_and_colmap_pass_the_key_on():
    options = forwarded_options(AutoInit.Config(max_rejections=0.1), VisualHullInit)
    assert options["max_rejections"] == 0.1
    assert forwarded_options(AutoInit.Config(max_rejections=0.1), ColmapInit)["max_rejections"] == 0.1
    with pytest.raises(ConfigError, match="init.max_rejections=0.5"):
        ColmapInit({"max_rejections": 0.5})
