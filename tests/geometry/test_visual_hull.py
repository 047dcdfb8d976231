"""init=visual_hull and svflash.geometry.visual_hull: carving, surfaces, refinement, errors."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import trimesh

import svflash_plugins.init_visual_hull as plugin  # registers init=visual_hull
from svflash.errors import UserError
from svflash.geometry import visual_hull as vh
from svflash.geometry.mesh import orient_outward, signed_volume
from svflash.geometry.start_mesh import poisson_refine
from svflash.render.rasterize import Rasterizer
from svflash.synth import load_synth_mesh, look_at, orbit_cameras
from svflash.types import Cameras
from svflash_plugins.init_visual_hull import VisualHullInit

RADIUS = 0.05


def render_masks(vertices, faces, cameras: Cameras) -> torch.Tensor:
    """``(K, H, W)`` coverage of the mesh in each camera, by svflash's own rasterizer."""
    with Rasterizer(vertices, faces, cameras.width, cameras.height) as raster:
        ids = [raster.face_ids(cameras.intrinsics[k], cameras.world_to_camera[k])[0] for k in range(len(cameras))]
    return torch.from_numpy(np.stack(ids) >= 0)


def ring_cameras(count: int, resolution: int, height: float = 0.0, distance: float = 0.35) -> Cameras:
    """Cameras on a horizontal circle looking at the origin (no views from above)."""
    poses = [look_at(np.array([distance * math.cos(2 * math.pi * k / count),
                               distance * math.sin(2 * math.pi * k / count),
                               height]), np.zeros(3), np.array([0.0, 0.0, 1.0])) for k in range(count)]
    focal = 0.5 * resolution / math.tan(math.radians(15.0))
    intrinsics = np.array([[focal, 0, resolution / 2], [0, focal, resolution / 2], [0, 0, 1.0]])
    return Cameras(torch.as_tensor(np.repeat(intrinsics[None], count, 0)), torch.as_tensor(np.stack(poses)),
                   resolution, resolution)


def carve_views(masks, cameras, **kwargs):
    return vh.carve(masks, cameras.intrinsics, cameras.world_to_camera, **kwargs)


@pytest.fixture(scope="module")
def sphere_views():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)
    cameras = orbit_cameras(24, 0.35, 256, 30.0, seed=0)
    return mesh, cameras, render_masks(mesh.vertices, mesh.faces, cameras)


@pytest.fixture(scope="module")
def sphere_hull(sphere_views):
    mesh, cameras, masks = sphere_views
    grid = carve_views(masks, cameras, bounds=None, resolution=64)
    vertices, faces = vh.hull_surface(grid, sigma=1.0)
    return grid, vertices, faces


# ------------------------------------------------------------------------------------------------
# carving


def test_sphere_grid_holds_the_sphere_and_little_else(sphere_hull):
    grid, _, _ = sphere_hull
    centres = grid.origin.numpy() + grid.voxel_size * np.stack(
        np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1)
    radius = np.linalg.norm(centres, axis=-1)
    occupied = grid.occupancy.numpy()
    assert occupied[radius < RADIUS - grid.voxel_size].all(), "voxels inside the sphere were carved"
    # 24 views: the hull bulges less than 3% beyond the sphere
    assert not occupied[radius > 1.03 * RADIUS + grid.voxel_size].any(), "voxels far outside the sphere survived"
    assert occupied.sum() > 0.9 * (4 / 3 * math.pi * RADIUS ** 3) / grid.voxel_size ** 3
    # the field is a distance in world units: about |x| - r near the surface
    band = (radius > RADIUS - 2 * grid.voxel_size) & (radius < RADIUS + 2 * grid.voxel_size)
    error = np.abs(grid.field.numpy()[band] - (radius[band] - RADIUS))
    assert np.median(error) < 0.25 * grid.voxel_size


def test_bounds_from_masks_are_tight(sphere_hull):
    grid, _, _ = sphere_hull
    low, high = grid.bounds.numpy()
    assert (low < -RADIUS).all() and (high > RADIUS).all(), f"bounds {grid.bounds.tolist()} cut the sphere"
    assert ((high - low) < 2 * RADIUS * 1.15).all(), f"bounds {grid.bounds.tolist()} are loose"
    assert max(grid.shape) == 64 and not any(grid.touches_boundary())


def test_narrow_band_carving_equals_dense_carving(sphere_views):
    _, cameras, masks = sphere_views
    bounds = torch.tensor([[-0.06, -0.06, -0.06], [0.06, 0.06, 0.06]])
    band = carve_views(masks, cameras, bounds=bounds, resolution=64, narrow_band=True)
    dense = carve_views(masks, cameras, bounds=bounds, resolution=64, narrow_band=False)
    assert torch.equal(band.occupancy, dense.occupancy)
    assert torch.allclose(band.field, dense.field, atol=1e-7)
    assert torch.equal(band.occupancy, band.field < 0)


def _extra_camera(cameras: Cameras, centre, target, zoom: float) -> Cameras:
    intrinsics = cameras.intrinsics[:1].clone()
    intrinsics[0, 0, 0] *= zoom
    intrinsics[0, 1, 1] *= zoom
    pose = torch.as_tensor(look_at(np.asarray(centre, float), np.asarray(target, float), np.array([0.0, 0.0, 1.0])))
    return Cameras(torch.cat([cameras.intrinsics, intrinsics]), torch.cat([cameras.world_to_camera, pose[None]]),
                   cameras.width, cameras.height)


def test_photos_do_not_carve_outside_their_frame(sphere_views):
    mesh, cameras, masks = sphere_views
    bounds = torch.tensor([[-0.06, -0.06, -0.06], [0.06, 0.06, 0.06]])
    reference = carve_views(masks, cameras, bounds=bounds, resolution=32)
    # a close-up (3x zoom) of the sphere's rim: its frame holds a small part of the sphere
    closeup = _extra_camera(cameras, [0.0, -0.35, 0.0], [RADIUS, 0.0, 0.0], 3.0)
    closeup_mask = render_masks(mesh.vertices, mesh.faces, closeup.index(slice(24, 25)))
    assert 0.2 < float(closeup_mask.float().mean()) < 0.8
    grid = carve_views(torch.cat([masks, closeup_mask]), closeup, bounds=bounds, resolution=32)
    changed = int((grid.occupancy != reference.occupancy).sum())
    assert changed < 0.01 * int(reference.occupancy.sum()), f"{changed} voxels changed"
    views = grid.views.numpy()
    assert set(np.unique(views[reference.occupancy.numpy()])) == {24, 25}   # most voxels: outside its frame
    # a photo looking away from the object, with an empty mask, carves nothing
    away = _extra_camera(cameras, [0.35, 0.0, 0.0], [1.0, 0.0, 0.0], 1.0)
    grid = carve_views(torch.cat([masks, torch.zeros_like(masks[:1])]), away, bounds=bounds, resolution=32)
    assert torch.equal(grid.occupancy, reference.occupancy)
    # while the same empty mask from a photo that sees the object carves everything it sees
    facing = _extra_camera(cameras, [0.35, 0.0, 0.0], [0.0, 0.0, 0.0], 1.0)
    grid = carve_views(torch.cat([masks, torch.zeros_like(masks[:1])]), facing, bounds=bounds, resolution=32)
    assert not grid.occupancy.any()


@pytest.mark.parametrize("narrow_band, subpixel_sigma, corner_pixels", [(True, 1.0, 2.5), (False, 1.0, 2.5),
                                                                        (True, 0.0, 1.0)])
def test_carving_rule_and_pixel_convention(narrow_band, subpixel_sigma, corner_pixels):
    """Photo B (non-square, fx != fy, off-centre principal point) holds a block of object
    pixels; photo A sees the whole box and says "all object". Inside B's frame a voxel is
    inside iff it projects into the block (pixel j covers [j, j + 1)); outside B's frame
    only A decides, so everything is inside. The sub-pixel outline (a blurred level line)
    keeps straight edges exactly and rounds the corners within about 2 sigma."""
    width, height = 80, 60
    intrinsics_b = np.array([[100.0, 0, 37.3], [0, 120.0, 28.1], [0, 0, 1]])
    intrinsics_a = np.array([[20.0, 0, 40.0], [0, 20.0, 30.0], [0, 0, 1]])
    pose_a = look_at(np.array([0.0, -5.0, 1.5]), np.array([0.0, 0.0, 1.5]), np.array([0.0, 0.0, 1.0]))
    cameras = Cameras(torch.as_tensor(np.stack([intrinsics_a, intrinsics_b])),
                      torch.as_tensor(np.stack([pose_a, np.eye(4)])),
                      width, height)
    masks = torch.zeros(2, height, width, dtype=torch.bool)
    masks[0] = True
    masks[1, 20:32, 30:45] = True
    bounds = torch.tensor([[-1.0, -0.6, 1.0], [1.0, 0.6, 2.0]])
    grid = carve_views(masks, cameras, bounds=bounds, resolution=96, narrow_band=narrow_band,
                       subpixel_sigma=subpixel_sigma)
    centres = grid.origin.numpy() + grid.voxel_size * np.stack(
        np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    occupied = grid.occupancy.numpy().reshape(-1)

    def project(intrinsics, pose):
        local = centres @ pose[:3, :3].T + pose[:3, 3]
        pixel = local @ intrinsics.T
        return pixel[:, 0] / pixel[:, 2], pixel[:, 1] / pixel[:, 2], local[:, 2]

    ua, va, za = project(intrinsics_a, pose_a)
    assert ((za > 0) & (ua >= 0) & (ua < width) & (va >= 0) & (va < height)).all()   # A sees every voxel
    u, v, z = project(intrinsics_b, np.eye(4))
    in_frame = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    assert 0.2 < in_frame.mean() < 0.8
    assert occupied[~in_frame].all(), "a photo carved voxels outside its frame"
    assert np.array_equal(grid.views.numpy().reshape(-1)[~in_frame], np.ones((~in_frame).sum()))
    tolerance = 0.05   # pixels; the corners of the block are rounded by the distance transform
    inside = (u > 30 + tolerance) & (u < 45 - tolerance) & (v > 20 + tolerance) & (v < 32 - tolerance)
    outside = (u < 30 - tolerance) | (u > 45 + tolerance) | (v < 20 - tolerance) | (v > 32 + tolerance)
    corner = (np.minimum(np.abs(u - 30), np.abs(u - 45)) < corner_pixels) & \
        (np.minimum(np.abs(v - 20), np.abs(v - 32)) < corner_pixels)
    assert occupied[in_frame & inside & ~corner].all()
    assert not occupied[in_frame & outside & ~corner].any()
    assert (in_frame & inside).sum() > 1000


def _disc_mask(size: int = 200, centre=(100.27, 90.61), radius: float = 40.3):
    """A point-sampled disc (pixel (i, j) is object iff its centre is inside) and the exact
    signed distance of every pixel centre to the circle."""
    rows, cols = np.mgrid[:size, :size]
    exact = np.hypot(rows - centre[0], cols - centre[1]) - radius
    return exact < 0, exact


def test_subpixel_outline_is_closer_to_a_circle_than_the_staircase():
    mask, exact = _disc_mask()
    band = np.abs(exact) < 2
    staircase = vh.subpixel_signed_distance(mask, sigma=0.0)[band] - exact[band]
    refined = vh.subpixel_signed_distance(mask, sigma=1.0)[band] - exact[band]
    rms = lambda error: float(np.sqrt(np.mean(error ** 2)))   # noqa: E731
    assert rms(refined) < 0.7 * rms(staircase), (rms(refined), rms(staircase))
    assert abs(refined.mean()) < 0.05 and np.abs(refined).max() < 0.5
    # far from the outline both are the Euclidean distance transform of the staircase
    far = np.abs(exact) > 5
    assert np.allclose(vh.subpixel_signed_distance(mask, 1.0)[far], vh.subpixel_signed_distance(mask, 0.0)[far])
    # sides: object pixels stay inside, background pixels outside
    refined_map = vh.subpixel_signed_distance(mask, sigma=1.0)
    assert (refined_map[mask] <= 0).all() and (refined_map[~mask] >= 0).all()


def test_subpixel_outline_keeps_a_line_thinner_than_the_blur():
    mask = np.zeros((60, 120), bool)
    mask[30, 10:110] = True                          # one pixel wide: the blurred 0.5 level drops it
    refined = vh.subpixel_signed_distance(mask, sigma=1.0)
    assert np.allclose(refined[30, 15:105], -0.5)
    assert (refined[~mask] > 0).all()


def test_subpixel_outlines_reduce_the_hulls_shrink():
    """The hull is the intersection of the silhouette cones, so it keeps the most eroded of the
    staircase outlines and lies inside the object on average; the sub-pixel outlines leave it
    nearer the true surface (signed distances to the rendered mesh itself, not the sphere)."""
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    cameras = orbit_cameras(24, 0.35, 256, 30.0, seed=0)
    masks = render_masks(mesh.vertices, mesh.faces, cameras)
    bounds = torch.tensor([[-0.06, -0.06, -0.06], [0.06, 0.06, 0.06]])
    signed = {}
    for sigma in (0.0, 1.0):
        grid = carve_views(masks, cameras, bounds=bounds, resolution=128, subpixel_sigma=sigma)
        vertices, _ = vh.hull_surface(grid, sigma=1.0)
        signed[sigma] = float(np.mean(-trimesh.proximity.signed_distance(mesh, vertices)))   # + outside
    pixel = 0.35 * math.tan(math.radians(15.0)) / 128          # metres per pixel at the sphere's centre
    assert signed[0.0] < 0, f"the staircase hull should lie inside on average: {signed}"
    assert signed[1.0] - signed[0.0] > 0.02 * pixel, signed
    assert abs(signed[1.0]) < abs(signed[0.0]), signed


def test_min_views(sphere_views):
    _, cameras, masks = sphere_views
    bounds = torch.tensor([[-0.06, -0.06, -0.06], [0.06, 0.06, 0.06]])
    assert carve_views(masks, cameras, bounds=bounds, resolution=32, min_views=24).occupancy.any()
    assert not carve_views(masks, cameras, bounds=bounds, resolution=32, min_views=25).occupancy.any()


# ------------------------------------------------------------------------------------------------
# surfaces


def test_sphere_surface_contains_the_sphere_is_close_and_points_outward(sphere_views, sphere_hull):
    mesh, _, _ = sphere_views
    grid, vertices, faces = sphere_hull
    hull = trimesh.Trimesh(vertices, faces, process=False)
    assert hull.is_watertight and hull.euler_number == 2
    assert signed_volume(vertices, faces) > 0
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])   # tiny faces too
    outward = np.einsum("ij,ij->i", normals, corners.mean(1) - vertices.mean(0))
    assert (outward > 0).all(), f"{int((outward <= 0).sum())} faces point inward"
    # every true vertex is inside the hull or within one voxel of it
    inside = hull.contains(mesh.vertices)
    outside = mesh.vertices[~inside]
    if len(outside):
        _, distance, _ = trimesh.proximity.closest_point(hull, outside)
        assert distance.max() <= grid.voxel_size, f"{len(outside)} true vertices lie outside by up to {distance.max()}"
    signed = np.linalg.norm(vertices, axis=1) - RADIUS
    assert np.abs(signed).mean() < 0.03 * RADIUS, f"mean distance {np.abs(signed).mean() / RADIUS:.4f} r"
    assert signed.mean() > -0.005 * RADIUS, "the hull is shrunk: masks and projection disagree by a half pixel?"
    assert signed.max() < 0.06 * RADIUS


def test_occupancy_surface_and_orientation_fix(sphere_hull):
    grid, _, _ = sphere_hull
    vertices, faces = vh.hull_surface(grid, sigma=0.0, source="occupancy")
    assert signed_volume(vertices, faces) > 0
    assert np.abs(np.linalg.norm(vertices, axis=1) - RADIUS).mean() < 0.05 * RADIUS
    flipped = faces[:, ::-1]
    assert signed_volume(vertices, flipped) < 0
    assert np.array_equal(orient_outward(vertices, flipped), faces)


def test_torus_hole_is_open_with_views_from_above_and_closed_without():
    vertices, faces = load_synth_mesh("torus", 0.1, 2)   # major radius 0.035, tube 0.015, axis z
    above = orbit_cameras(24, 0.35, 128, 30.0, seed=0)   # elevations up to ~64 degrees
    side = ring_cameras(12, 128)
    results = {}
    for name, cameras in (("above", above), ("side", side)):
        grid = carve_views(render_masks(vertices, faces, cameras), cameras, bounds=None, resolution=48,
                           min_views=12)
        hull_v, hull_f = vh.hull_surface(grid, sigma=0.5)
        refined_v, refined_f = poisson_refine(hull_v, hull_f, depth=6, target_vertices=2000)
        results[name] = [trimesh.Trimesh(v, f, process=False) for v, f in ((hull_v, hull_f), (refined_v, refined_f))]
    probes = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.01], [0.035, 0.0, 0.0], [0.0, -0.035, 0.0]])
    for mesh in results["above"]:
        assert mesh.euler_number == 0, "the torus hull should have genus 1"
        assert mesh.contains(probes).tolist() == [False, False, True, True]
    for mesh in results["side"]:
        assert mesh.euler_number == 2, "from the side only, the hole cannot be seen"
        assert mesh.contains(probes).tolist() == [True, True, True, True]


@pytest.mark.parametrize("method", ["isotropic", "loop", "midpoint"])
def test_poisson_refine_reaches_the_target_and_stays_outward(method):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=RADIUS)
    target = 5000
    vertices, faces = poisson_refine(sphere.vertices, sphere.faces, depth=4, target_vertices=target, method=method)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and signed_volume(vertices, faces) > 0
    slack = 1.3 if method == "isotropic" else 2.5       # subdivision multiplies the count by 4
    assert target / slack < len(vertices) < target * slack
    assert np.abs(np.linalg.norm(vertices, axis=1) - RADIUS).max() < 0.1 * RADIUS
    coarse, _ = poisson_refine(sphere.vertices, sphere.faces, depth=4, target_vertices=0)
    assert len(coarse) < len(vertices)


def test_remove_small_components(sphere_views):
    mesh, cameras, masks = sphere_views
    bounds = torch.tensor([[-0.06, -0.06, -0.06], [0.06, 0.06, 0.06]])
    grid = carve_views(masks, cameras, bounds=bounds, resolution=32)
    speck = grid.occupancy.clone()
    speck[0, 0, 0] = True
    noisy = grid._replace(occupancy=speck, field=torch.where(speck, grid.field.clamp_max(-1e-4), grid.field))
    cleaned = vh.remove_small_components(noisy, 0.05)
    assert not bool(cleaned.occupancy[0, 0, 0]) and bool(cleaned.field[0, 0, 0] > 0)
    assert torch.equal(cleaned.occupancy, grid.occupancy)


# ------------------------------------------------------------------------------------------------
# the stage

SMALL = VisualHullInit.Config(resolution=48, poisson_depth=6, target_vertices=3000)


def test_stage_conforms(small_scene):
    from svflash.testing import check_stage

    config = dataclasses.replace(SMALL, resolution=32, poisson_depth=5, refine="none")   # 5 runs: keep them short
    report = check_stage(VisualHullInit, config=config, scene=small_scene)
    assert set(report.values()) == {"passed"}


def test_stage_is_registered():
    from svflash import registry

    assert (VisualHullInit.kind, VisualHullInit.name) == ("init", "visual_hull")
    if ("init", "visual_hull") not in {(i.kind, i.name) for i in registry.list_stages("init")}:
        # no entry point installed yet and another test reset the registry: register again
        registry.register("init", "visual_hull")(VisualHullInit)
    assert registry.get_stage("init", "visual_hull") is VisualHullInit


def test_stage_on_small_scene(small_scene):
    capture, truth = small_scene
    state = VisualHullInit(SMALL)(capture)
    assert state.vertices.dtype == capture.dtype and state.faces.dtype == torch.long
    assert state.info["vertices"] == state.num_vertices and state.info["faces"] == len(state.faces)
    assert 1500 < state.num_vertices < 6000
    assert state.info["min_views"] == 3 and state.info["photos"] == 6
    vertices, faces = state.vertices.numpy(), state.faces.numpy()
    assert signed_volume(vertices, faces) > 0
    # 6 photos: a loose hull, but around the true (bumpy) sphere of radius ~0.05
    true_mesh = trimesh.Trimesh(truth.vertices.numpy(), truth.faces.numpy(), process=False)
    hull = trimesh.Trimesh(vertices, faces, process=False)
    # the true vertices lie inside the hull or within a voxel of it (48 px photos: the hull is
    # tight to half a pixel, ~0.002, where the silhouettes pass)
    true_vertices = truth.vertices.numpy()
    outside = true_vertices[~hull.contains(true_vertices)]
    _, distance, _ = trimesh.proximity.closest_point(hull, outside)
    assert distance.max() <= state.info["voxel_size"]
    _, distance, _ = trimesh.proximity.closest_point(true_mesh, vertices)
    assert distance.mean() < 0.04 * RADIUS and distance.max() < 0.3 * RADIUS


def test_stage_mask_subpixel_reaches_the_carving(small_scene):
    """init.mask_subpixel is the sigma the stage carves with (its hull equals carve()'s with the
    same sigma, and differs between 0 and 1), and it is recorded in the stage's info."""
    capture, _ = small_scene
    fields = {}
    for sigma in (0.0, 1.0):
        state = VisualHullInit(dataclasses.replace(SMALL, mask_subpixel=sigma))(capture)
        assert state.info["mask_subpixel"] == sigma
        grid = vh.carve(capture.masks, capture.cameras.intrinsics, capture.cameras.world_to_camera, None,
                        SMALL.resolution, state.info["min_views"], subpixel_sigma=sigma)
        assert state.info["hull_voxels"] == int(grid.occupancy.sum())
        fields[sigma] = grid.field
    assert not torch.equal(fields[0.0], fields[1.0])


def _with_masks(capture, masks):
    return dataclasses.replace(capture, masks=masks)


def test_stage_needs_masks(small_scene):
    capture, _ = small_scene
    with pytest.raises(UserError, match="init=visual_hull needs object masks: add masks/ "
                                        r"\(same stems as images, nonzero = object\)") as error:
        VisualHullInit(SMALL)(_with_masks(capture, torch.ones_like(capture.masks)))
    assert "6 masks" in str(error.value)


def test_stage_needs_three_photos(small_scene):
    capture, _ = small_scene
    with pytest.raises(UserError, match="at least 3 photos.*has 2"):
        VisualHullInit(SMALL)(capture.subset(torch.arange(2)))


def test_stage_refuses_masks_that_cover_the_images(small_scene):
    capture, _ = small_scene
    masks = torch.ones_like(capture.masks)
    masks[:, :2, :2] = False        # masks exist, but hold (nearly) the whole image
    with pytest.raises(UserError, match=r"masks cover the whole image: 6 of 6 masks run into all four image edges "
                                        r"\(mean coverage 100%\).*inverted"):
        VisualHullInit(SMALL)(_with_masks(capture, masks))
    with pytest.raises(UserError, match=r"6 of 6 masks run into all four.*inverted"):   # inverted masks
        VisualHullInit(SMALL)(_with_masks(capture, ~capture.masks))


def test_stage_refuses_a_hull_that_fills_its_box(small_scene):
    capture, _ = small_scene
    config = dataclasses.replace(SMALL, bounds=[-0.02, -0.02, -0.02, 0.02, 0.02, 0.02])   # inside the object
    with pytest.raises(UserError, match=r"the visual hull fills its box \(\d+ of \d+ voxels inside, touching all 6 "
                                        r"sides\).*init.min_views=3"):
        VisualHullInit(config)(capture)


def test_stage_reports_an_empty_hull(small_scene):
    capture, _ = small_scene
    masks = capture.masks.clone()
    masks[2] = False
    config = dataclasses.replace(SMALL, bounds=[-0.06, -0.06, -0.06, 0.06, 0.06, 0.06])
    with pytest.raises(UserError, match=r"hull of the 6 masks is empty.*1 of 6 masks have no object pixels: "
                                        r"view_002\.exr"):
        VisualHullInit(config)(_with_masks(capture, masks))


def test_stage_refuses_bad_bounds(small_scene):
    capture, _ = small_scene
    with pytest.raises(UserError, match="init.bounds"):
        VisualHullInit(dataclasses.replace(SMALL, bounds=[0.0, 0.0, 0.0, 1.0]))(capture)
    with pytest.raises(UserError, match="resolution"):
        VisualHullInit({"resolution": 8})
    assert plugin.MASKS_HINT.startswith("init=visual_hull needs object masks")
