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
