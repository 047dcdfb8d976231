"""Mask coverage of a moved mesh (svflash.geometry.silhouette.uncovered_mask_pixels,
restore_lost_coverage; geometry.photometric_keep_silhouettes): a move into a concavity keeps
every silhouette and stays; one that pulls in a contour uncovers mask pixels and is undone."""
import numpy as np
import pytest
import torch

from svflash.geometry.silhouette import restore_lost_coverage, uncovered_mask_pixels


def pitted_box():
    """A 6 cm box (top face finely triangulated) as the visual hull would give it, the same
    box with a 1 cm deep pit pressed into its top face (the truth: the same silhouettes from
    every side), and the pit's vertices. Returns (hull vertices, true vertices, faces, pit)."""
    import trimesh

    box = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
    for _ in range(5):
        box = box.subdivide()
    vertices = torch.as_tensor(box.vertices, dtype=torch.float64)
    faces = torch.as_tensor(box.faces)
    x, y, z = vertices.unbind(-1)
    inner = torch.maximum(x.abs(), y.abs())
    pit = (z > 0.0299) & (inner < 0.015)
    depth = 0.01 * torch.clamp((0.015 - inner) / 0.005, max=1.0)          # sloped walls, flat floor
    truth = vertices.clone()
    truth[pit, 2] -= depth[pit]
    return vertices, truth, faces, pit


@pytest.fixture(scope="module")
def pitted_capture():
    from support import flash_capture

    from svflash.reflectance import unit_diffuse_bases
    from svflash.types import State

    hull, truth, faces, pit = pitted_box()
    state = State(vertices=truth, faces=faces, basis=unit_diffuse_bases(3, 90),
                  weights=torch.full((len(truth), 3), 0.5, dtype=torch.float64), brdf_model={"diffuse_bases": 3})
    return flash_capture(state, count=16, resolution=96, seed=2), hull, truth, faces, pit


def test_uncovered_pixels_agree_with_rays_through_the_pixel_centres(pitted_capture):
    """A box shrunk by 5 % leaves a band of each mask uncovered; embree rays through every
    pixel centre of the mask find the same pixels (to a few at the band's edges)."""
    import trimesh

    from svflash.render.shade import pixel_rays

    capture, hull, truth, faces, _ = pitted_capture
    shrunk = truth * 0.95
    found = uncovered_mask_pixels(shrunk, faces, capture.masks, capture.cameras.intrinsics,
                                  capture.cameras.world_to_camera)
    mesh = trimesh.Trimesh(shrunk.numpy(), faces.numpy(), process=False)
    height, width = capture.masks.shape[1:]
    ys, xs = np.mgrid[0:height, 0:width]
    centres = torch.as_tensor(np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], -1), dtype=torch.float64)
    total, differing = 0, 0
    for k in range(len(capture.masks)):
        origin, directions = pixel_rays(centres, capture.cameras.intrinsics[k], capture.cameras.world_to_camera[k])
        hit = mesh.ray.intersects_any(np.repeat(origin.numpy()[None], len(centres), 0), directions.numpy())
        expected = np.flatnonzero(capture.masks[k].numpy().ravel() & ~hit)
        total += len(expected)
        differing += len(np.setxor1d(expected, found[k]))
    assert total > 16 * 50
    assert differing <= 0.03 * total, (differing, total)


def test_a_move_into_a_concavity_stays_and_a_pulled_contour_goes_back(pitted_capture):
    capture, hull, truth, faces, pit = pitted_capture
    args = (faces, capture.masks, capture.cameras.intrinsics, capture.cameras.world_to_camera)
    kept, facts = restore_lost_coverage(hull, truth, *args)
    assert torch.equal(kept, truth)                                        # the pit uncovers nothing
    assert facts["coverage_restored"] == 0

    side = hull[:, 0] > 0.0299                                             # the +x face pulled in 4 mm
    pulled = truth.clone()
    pulled[side, 0] -= 0.004
    assert sum(len(p) for p in uncovered_mask_pixels(pulled, *args)) > 100
    mended, facts = restore_lost_coverage(hull, pulled, *args)
    back = (mended != pulled).any(-1)
    assert facts["coverage_restored"] == int(back.sum()) > 0
    assert bool((back <= side).all()) and torch.equal(mended[back], hull[back])   # only the pulled face, put back
    assert facts["coverage_lost_pixels"] > 100
    assert torch.equal(mended[pit], truth[pit])                            # the pit's move stays
    assert torch.equal(mended[~side & ~pit], hull[~side & ~pit])
    before = sum(len(p) for p in uncovered_mask_pixels(hull, *args))
    after = sum(len(p) for p in uncovered_mask_pixels(mended, *args))
    assert after <= before + 5, (after, before)


@pytest.mark.parametrize("margin", [0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.25])
def test_a_points_outside_masks_margin_is_that_many_pixels_across_a_straight_edge(margin):
    """A mask whose object is the left 20 columns: its edge lies at x = 20 (pixel centres at +0.5).
    A point projecting d pixels right of the edge is outside exactly when d > margin, for whole
    margins and fractions alike (a reference: the edge plus the margin, by hand)."""
    from svflash.geometry.silhouette import points_outside_masks

    masks = torch.zeros(1, 40, 40, dtype=torch.float64)
    masks[0, :, :20] = 1.0
    intrinsics = torch.tensor([[[100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    world_to_camera = torch.eye(4, dtype=torch.float64)[None]
    offsets = torch.linspace(-1.0, 3.0, 81, dtype=torch.float64)[:-1] + 0.013     # never exactly on a level
    x = 20.0 + offsets
    points = torch.stack([x / 100.0, torch.full_like(x, 0.2), torch.ones_like(x)], dim=-1)   # depth 1, row y = 20
    outside = points_outside_masks(points, masks, intrinsics, world_to_camera, margin)
    assert torch.equal(outside, offsets > margin), (margin, offsets[outside != (offsets > margin)])


def test_contour_faces_beside_are_the_faces_of_the_eight_neighbours():
    """Against a per-pixel loop over the 8 neighbours of each pixel, on a random face-id image."""
    from svflash.geometry.silhouette import contour_faces_beside

    generator = np.random.default_rng(4)
    ids = generator.integers(-1, 30, size=(7, 9))
    pixels = generator.choice(ids.size, 12, replace=False)
    expected = set()
    for pixel in pixels:
        row, column = divmod(int(pixel), 9)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if 0 <= row + dy < 7 and 0 <= column + dx < 9 and ids[row + dy, column + dx] >= 0:
                    expected.add(int(ids[row + dy, column + dx]))
    assert sorted(contour_faces_beside(ids, pixels).tolist()) == sorted(expected)


def test_the_cover_moves_an_inset_outline_out_to_the_masks_and_no_further(pitted_capture):
    """The box (with its pit) moved 0.6 pixel in along its normals leaves a band of every mask
    uncovered; the cover moves contour vertices out only (along their normals), covers most of
    the band, keeps every moved vertex within half a pixel of the masks, brings the moved ones
    closer to the truth, and leaves the pit (no contour in any view) where it was."""
    from svflash.geometry.mesh import vertex_normals
    from svflash.geometry.silhouette import cover_mask_edges, pixel_footprint, points_outside_masks

    capture, hull, truth, faces, pit = pitted_capture
    args = (faces, capture.masks, capture.cameras.intrinsics, capture.cameras.world_to_camera)
    pixel = pixel_footprint(truth, capture.cameras)
    normals = vertex_normals(truth, faces)
    inset = truth - 0.6 * pixel * normals
    covered, facts = cover_mask_edges(inset, *args, step=0.1 * pixel, rounds=12)
    assert facts["cover_uncovered_before"] > 16 * 30
    assert facts["cover_uncovered_after"] < 0.5 * facts["cover_uncovered_before"], facts
    assert facts["cover_uncovered_after"] == sum(len(p) for p in uncovered_mask_pixels(covered, *args))
    moved = (covered != inset).any(-1)
    assert int(moved.sum()) == facts["cover_moved"] > 0
    along = ((covered - inset) * normals).sum(-1)
    assert bool((along[moved] > 0).all())                                  # out along the normals only
    assert not bool(points_outside_masks(covered[moved], *args[1:], margin=0.5).any())
    assert not bool(moved[pit].any())                                      # no contour there
    error_before = (inset - truth).norm(dim=-1)[moved].mean()
    error_after = (covered - truth).norm(dim=-1)[moved].mean()
    assert error_after < 0.6 * error_before, (error_after / pixel, error_before / pixel)
