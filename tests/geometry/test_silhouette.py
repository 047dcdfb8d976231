"""svflash.geometry.silhouette: the uniform offset that makes silhouettes match the masks."""
from __future__ import annotations

import torch
import trimesh

from svflash.geometry.silhouette import fit_silhouettes, informative_masks
from svflash.render.rasterize import Rasterizer
from svflash.synth import orbit_cameras


def sphere(radius: float):
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    return torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces)


def masks_of(vertices, faces, cameras, size):
    with Rasterizer(vertices, faces, size, size, face_ids=False) as raster:
        return torch.stack([torch.as_tensor(raster.depth(cameras.intrinsics[k], cameras.world_to_camera[k]) > 0)
                            for k in range(len(cameras.intrinsics))])


def test_recovers_a_uniform_shrink():
    size = 256
    cameras = orbit_cameras(12, 0.35, size, 30.0, seed=0)
    masks = masks_of(*sphere(0.05), cameras, size)
    assert informative_masks(masks)
    for start in (0.0495, 0.0504):   # 0.5 mm too small, 0.4 mm too large
        vertices, faces = sphere(start)
        moved, info = fit_silhouettes(vertices, faces, masks, cameras.intrinsics, cameras.world_to_camera)
        radius = float(moved.norm(dim=1).mean())
        assert abs(radius - 0.05) < 0.1 * abs(start - 0.05), (start, radius, info)
        assert info["silhouette_views"] == 12


def test_all_object_masks_are_not_informative():
    assert not informative_masks(torch.ones(4, 8, 8, dtype=torch.bool))
    assert not informative_masks(torch.zeros(4, 8, 8, dtype=torch.bool))


def test_silhouette_step_switch():
    from types import SimpleNamespace

    from svflash.geometry.silhouette import silhouette_step

    size = 128
    cameras = orbit_cameras(8, 0.35, size, 30.0, seed=1)
    capture = SimpleNamespace(masks=masks_of(*sphere(0.05), cameras, size), cameras=cameras)
    vertices, faces = sphere(0.049)
    same, info = silhouette_step(vertices, faces, capture, enabled=False)
    assert torch.equal(same, vertices) and info["silhouette_views"] == 0
    moved, info = silhouette_step(vertices, faces, capture, enabled=True)
    assert info["silhouette_views"] == 8 and abs(float(moved.norm(dim=1).mean()) - 0.05) < 2e-4
