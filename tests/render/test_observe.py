"""Observations from pyrender depth tests vs trimesh + embree ray casting."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from svflash.geometry.mesh import safe_normalize, vertex_normals
from svflash.render.observe import VisibilityOptions, flash_positions, observe, project_points
from svflash.synth import orbit_cameras, procedural_mesh
from svflash.types import Capture, Flash


def torus_capture(count=12, resolution=160, shape="torus"):
    vertices, faces = procedural_mesh(shape, subdivisions=3 if shape == "torus" else 4)
    vertices = vertices * 0.05
    cameras = orbit_cameras(count, 0.3, resolution, 35.0, seed=5)
    k = len(cameras)
    capture = Capture(names=[f"v{i}" for i in range(k)],
                      photos=torch.rand(k, 3, resolution, resolution, dtype=torch.float64),
                      masks=torch.ones(k, resolution, resolution, dtype=torch.bool), cameras=cameras,
                      flash=Flash(torch.tensor([[0.02, 0.0, 0.0]]).double().expand(k, 3).clone(),
                                  torch.ones(k, 3, dtype=torch.float64)),
                      train=torch.ones(k, dtype=torch.bool))
    return capture, torch.as_tensor(vertices), torch.as_tensor(faces)


def embree_visibility(capture, vertices, faces):
    """(K, P) bool: front-facing, in the image, and the first ray hit is the vertex itself."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(vertices.numpy(), faces.numpy(), process=False)
    caster = RayMeshIntersector(mesh)
    normals = vertex_normals(vertices, faces)
    scale = float(np.linalg.norm(mesh.extents))
    visible = np.zeros((len(capture), len(vertices)), bool)
    candidates = np.zeros_like(visible)
    for k in range(len(capture)):
        centre = capture.cameras.centres[k]
        pixel, depth = project_points(vertices, capture.cameras.intrinsics[k], capture.cameras.world_to_camera[k])
        width = capture.cameras.width
        inside = ((pixel >= 0) & (pixel < width)).all(-1) & (depth > 0)
        view = safe_normalize(centre - vertices)
        facing = (normals * view).sum(-1) > 0
        candidate = (inside & facing).numpy()
        to_vertex = (vertices - centre).numpy()
        distance = np.linalg.norm(to_vertex, axis=1)
        directions = to_vertex / distance[:, None]
        origins = np.repeat(centre.numpy()[None], len(vertices), 0)
        locations, rays, _ = caster.intersects_location(origins, directions, multiple_hits=False)
        first = np.full(len(vertices), np.inf)
        first[rays] = np.linalg.norm(locations - origins[rays], axis=1)
        unoccluded = first >= distance - 1e-4 * scale
        visible[k] = candidate & unoccluded
        candidates[k] = candidate
    return visible, candidates


@pytest.mark.parametrize("shape", ["torus", "twisted_box"])
def test_visibility_agrees_with_embree_on_a_self_occluding_mesh(shape):
    capture, vertices, faces = torus_capture(resolution=200, shape=shape)
    observations = observe(capture, vertices, faces, VisibilityOptions(flash_shadows=False))
    ours = np.zeros((len(capture), len(vertices)), bool)
    ours[observations.photo.numpy(), observations.vertex.numpy()] = True
    reference, candidates = embree_visibility(capture, vertices, faces)
    occluded = candidates & ~reference
    assert occluded.sum() > 0.03 * candidates.sum(), "the test mesh must self-occlude"
    agreement = (ours == reference)[candidates].mean()
    assert agreement >= 0.995, f"agreement {agreement:.4f} on {candidates.sum()} front-facing pairs"
    assert not (ours & ~candidates).any()  # never visible when back-facing or outside


def test_observations_are_packed_sorted_and_consistent():
    capture, vertices, faces = torus_capture(count=4, resolution=96)
    obs = observe(capture, vertices, faces)
    key = obs.vertex * len(capture) + obs.photo
    assert torch.all(key[1:] > key[:-1])
    # radiance is the bilinear sample of the photo at the projected pixel
    for k in range(len(capture)):
        rows = obs.photo == k
        pixel, _ = project_points(vertices[obs.vertex[rows]], capture.cameras.intrinsics[k],
                                  capture.cameras.world_to_camera[k])
        assert torch.allclose(pixel, obs.pixel[rows])
        x, y = pixel[:, 0] - 0.5, pixel[:, 1] - 0.5
        x0, y0 = x.floor().long(), y.floor().long()
        fx, fy = (x - x0).unsqueeze(-1), (y - y0).unsqueeze(-1)
        image = capture.photos[k].permute(1, 2, 0)
        manual = (image[y0, x0] * (1 - fx) * (1 - fy) + image[y0, x0 + 1] * fx * (1 - fy)
                  + image[y0 + 1, x0] * (1 - fx) * fy + image[y0 + 1, x0 + 1] * fx * fy)
        assert torch.allclose(manual, obs.radiance[rows], atol=1e-10)
    # flash geometry: irradiance = intensity / d^2, light direction points at the flash
    centres = capture.cameras.centres
    assert torch.allclose(obs.irradiance[:, 0], 1.0 / obs.light_distance ** 2)
    assert torch.allclose(obs.view, safe_normalize(centres[obs.photo] - vertices[obs.vertex]))
    normals = vertex_normals(vertices, faces)[obs.vertex]
    assert torch.allclose(obs.cos_light, (normals * obs.light).sum(-1))
    assert (obs.cos_view > 0).all()


def test_mask_removes_observations():
    capture, vertices, faces = torus_capture(count=3, resolution=96)
    masks = capture.masks.clone()
    masks[:, :, :48] = False
    masked = observe(dataclasses.replace(capture, masks=masks), vertices, faces)
    assert (masked.pixel[:, 0] >= 48).all()
    full = observe(capture, vertices, faces)
    assert len(masked) < len(full)


def test_falloff_scales_irradiance():
    capture, vertices, faces = torus_capture(count=2, resolution=64)
    flash = dataclasses.replace(capture.flash, falloff_angles=torch.tensor([0.0, math.pi / 2], dtype=torch.float64),
                                falloff_values=torch.tensor([1.0, 0.0], dtype=torch.float64))
    plain = observe(capture, vertices, faces)
    dimmed = observe(dataclasses.replace(capture, flash=flash), vertices, faces)
    ratio = dimmed.irradiance[:, 0] / plain.irradiance[:, 0]
    assert (ratio < 1).all() and (ratio > 0.7).all()


def test_samples_in_the_flash_shadow_are_dropped():
    """With flash_shadows, exactly the camera-visible samples whose way to the flash is blocked
    (an independent embree shadow ray from the vertex) are left out."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    capture, vertices, faces = torus_capture(resolution=160, shape="torus")
    far = dataclasses.replace(capture.flash, position=torch.tensor([[0.08, 0.0, 0.0]], dtype=torch.float64)
                              .expand(len(capture), 3).clone())                   # 8 cm off: clear shadows
    capture = dataclasses.replace(capture, flash=far)
    every = observe(capture, vertices, faces, VisibilityOptions(flash_shadows=False))
    lit = observe(capture, vertices, faces, VisibilityOptions(flash_shadows=True))
    mesh = trimesh.Trimesh(vertices.numpy(), faces.numpy(), process=False)
    normals = vertex_normals(vertices, faces)[every.vertex].numpy()
    points = vertices[every.vertex].numpy()
    flashes = flash_positions(capture)[every.photo].numpy()
    direction = flashes - points
    distance = np.linalg.norm(direction, axis=1)
    direction /= distance[:, None]
    offset = 1e-4 * float(np.linalg.norm(mesh.extents))
    origins = points + offset * np.sign((normals * direction).sum(-1, keepdims=True)) * normals
    hits, rays, _ = RayMeshIntersector(mesh).intersects_location(origins, direction, multiple_hits=False)
    blocked = np.zeros(len(points), bool)
    blocked[rays] = np.linalg.norm(hits - origins[rays], axis=1) < distance[rays] - offset
    assert blocked.mean() > 0.01, "the test scene must cast flash shadows"
    kept = set(zip(lit.vertex.tolist(), lit.photo.tolist()))
    expected = {pair for pair, shadow in zip(zip(every.vertex.tolist(), every.photo.tolist()), blocked) if not shadow}
    assert kept == expected


def test_edge_margin_drops_the_samples_next_to_silhouettes_and_occluding_edges():
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from svflash.geometry.mesh import mean_edge_length
    from svflash.render.observe import EDGE_STENCIL
    from svflash.render.shade import pixel_rays

    capture, vertices, faces = torus_capture(count=6, resolution=160, shape="twisted_box")
    options = VisibilityOptions(flash_shadows=False)
    plain = observe(capture, vertices, faces, options)
    margin = 1.0
    clean = observe(capture, vertices, faces, dataclasses.replace(options, edge_margin=margin))
    kept = set(zip(clean.photo.tolist(), clean.vertex.tolist()))
    before = list(zip(plain.photo.tolist(), plain.vertex.tolist()))
    assert kept <= set(before)
    mesh = trimesh.Trimesh(vertices.numpy(), faces.numpy(), process=False)
    caster = RayMeshIntersector(mesh)
    normals = vertex_normals(vertices, faces)
    edge = float(mean_edge_length(vertices, faces))
    offsets = torch.tensor(EDGE_STENCIL, dtype=torch.float64) * margin
    reference = []
    for k, p in before:
        intrinsics, world_to_camera = capture.cameras.intrinsics[k], capture.cameras.world_to_camera[k]
        pixel, depth = project_points(vertices[p:p + 1], intrinsics, world_to_camera)
        around = pixel + offsets
        origin, directions = pixel_rays(around, intrinsics, world_to_camera)
        normal = normals[p]
        # where each ray meets the tangent plane, and the first hit, as camera z
        along = ((vertices[p] - origin) @ normal) / (directions @ normal)
        plane_z = (origin + along[:, None] * directions) @ world_to_camera[2, :3] + world_to_camera[2, 3]
        locations, rays, _ = caster.intersects_location(np.repeat(origin.numpy()[None], 8, 0), directions.numpy(),
                                                        multiple_hits=False)
        hit_z = np.full(8, np.inf)
        hit_z[rays] = locations @ world_to_camera[2, :3].numpy() + float(world_to_camera[2, 3])
        tolerance = max(0.5 * edge, float(depth) / float(intrinsics[0, 0]))
        low = np.minimum(plane_z.numpy(), float(depth)) - tolerance
        high = np.maximum(plane_z.numpy(), float(depth)) + tolerance
        inside = ((around >= 0) & (around < capture.cameras.width)).all()
        reference.append(bool(inside) and bool(((hit_z >= low) & (hit_z <= high)).all()))
    ours = np.array([pair in kept for pair in before])
    reference = np.array(reference)
    assert (~reference).mean() > 0.02, "the test mesh must have edges next to some samples"
    agreement = (ours == reference).mean()
    assert agreement >= 0.97, f"agreement {agreement:.4f} on {len(before)} visible pairs"
