"""Per-vertex observations of a mesh in every photo (visibility, radiance, geometry).

A vertex p is observed in photo k when it projects inside the image and the mask, faces
the camera (geometric normal · view > ``min_cos_view``), and passes the depth test against
the rasterised depth map: some depth sample in the 2x2 pixels around its projection lies
within ``tolerance`` of the vertex's own depth, where tolerance = max(edge_factor · mean
edge length, pixel_factor · pixel footprint at that depth).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from svflash.geometry.mesh import mean_edge_length, safe_normalize, vertex_normals
from svflash.types import Capture, Observations

__all__ = ["VisibilityOptions", "project_points", "flash_positions", "flash_irradiance",
           "sample_bilinear", "visible_in_photo", "observe"]


@dataclass(frozen=True)
class VisibilityOptions:
    edge_factor: float = 0.5
    pixel_factor: float = 2.0
    min_cos_view: float = 0.0
    platform: str = "auto"


def project_points(points: Tensor, intrinsics: Tensor, world_to_camera: Tensor):
    """Project world points into one camera.

    Args:
        points: ``(P, 3)``; intrinsics: ``(3, 3)``; world_to_camera: ``(4, 4)``.
    Returns:
        pixel ``(P, 2)`` (x, y; pixel centres at +0.5) and depth ``(P,)`` (camera z).
    """
    camera_points = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    depth = camera_points[:, 2]
    safe = torch.where(depth.abs() > 1e-12, depth, torch.full_like(depth, 1e-12))
    homogeneous = camera_points @ intrinsics.T
    return homogeneous[:, :2] / safe.unsqueeze(-1), depth


def flash_positions(capture: Capture) -> Tensor:
    """``(K, 3)`` flash positions in the world frame."""
    world_to_camera = capture.cameras.world_to_camera
    rotation, translation = world_to_camera[:, :3, :3], world_to_camera[:, :3, 3]
    local = capture.flash.position - translation
    return (rotation.transpose(1, 2) @ local.unsqueeze(-1)).squeeze(-1)


def flash_irradiance(capture: Capture, photo: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Flash irradiance at world points seen in photos.

    Args:
        photo: ``(N,)`` long photo index; points: ``(N, 3)``.
    Returns:
        irradiance ``(N, C)`` = intensity · falloff / d², light direction ``(N, 3)`` (unit,
        point to flash) and distance ``(N,)``.
    """
    to_light = flash_positions(capture)[photo] - points
    distance = to_light.norm(dim=-1).clamp_min(1e-12)
    light = to_light / distance.unsqueeze(-1)
    irradiance = capture.flash.intensity[photo] / distance.square().unsqueeze(-1)
    if capture.flash.falloff_angles is not None:
        rotation = capture.cameras.world_to_camera[photo, :3, :3]
        from_flash = -(rotation @ light.unsqueeze(-1)).squeeze(-1)  # camera frame, flash -> point
        angle = torch.arccos(from_flash[:, 2].clamp(-1.0, 1.0))
        irradiance = irradiance * interpolate_table(capture.flash.falloff_angles, capture.flash.falloff_values,
                                                    angle).unsqueeze(-1)
    return irradiance, light, distance


def interpolate_table(xs: Tensor, ys: Tensor, x: Tensor) -> Tensor:
    """Piecewise-linear ``ys(xs)`` at ``x``, clamped to the end values. xs ``(A,)`` increasing."""
    index = torch.searchsorted(xs, x.clamp(xs[0], xs[-1])).clamp(1, len(xs) - 1)
    x0, x1 = xs[index - 1], xs[index]
    t = ((x - x0) / (x1 - x0)).clamp(0.0, 1.0)
    return ys[index - 1] * (1 - t) + ys[index] * t


def sample_bilinear(image: Tensor, pixel: Tensor) -> Tensor:
    """Bilinear samples of ``image`` ``(C, H, W)`` at ``pixel`` ``(N, 2)`` -> ``(N, C)``."""
    height, width = image.shape[-2:]
    grid = torch.stack([2.0 * pixel[:, 0] / width - 1.0, 2.0 * pixel[:, 1] / height - 1.0], dim=-1)
    sampled = F.grid_sample(image.unsqueeze(0), grid.view(1, 1, -1, 2).to(image.dtype), mode="bilinear",
                            padding_mode="border", align_corners=False)
    return sampled[0, :, 0, :].T


def _neighbour_depths(depth: Tensor, pixel: Tensor) -> Tensor:
    """``(N, 4)`` depth samples of the 2x2 pixels whose centres surround ``pixel``."""
    height, width = depth.shape
    base = torch.floor(pixel - 0.5).long()
    samples = []
    for dy in (0, 1):
        for dx in (0, 1):
            x = (base[:, 0] + dx).clamp(0, width - 1)
            y = (base[:, 1] + dy).clamp(0, height - 1)
            samples.append(depth[y, x])
    return torch.stack(samples, dim=-1)


def visible_in_photo(vertices: Tensor, normals: Tensor, depth_map: Tensor, mask: Tensor, intrinsics: Tensor,
                     world_to_camera: Tensor, camera_centre: Tensor, edge_length: float,
                     options: VisibilityOptions) -> tuple[Tensor, Tensor]:
    """Which vertices one photo sees.

    Args:
        vertices, normals: ``(P, 3)``; depth_map: ``(H, W)`` rendered z (0 = empty);
        mask: ``(H, W)`` bool; intrinsics ``(3, 3)``; world_to_camera ``(4, 4)``;
        camera_centre ``(3,)``.
    Returns:
        visible ``(P,)`` bool and pixel ``(P, 2)``.
    """
    height, width = depth_map.shape
    pixel, depth = project_points(vertices, intrinsics, world_to_camera)
    inside = (depth > 0) & (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    view = safe_normalize(camera_centre - vertices)
    facing = (normals * view).sum(-1) > options.min_cos_view
    rounded = pixel.floor().long()
    x = rounded[:, 0].clamp(0, width - 1)
    y = rounded[:, 1].clamp(0, height - 1)
    in_mask = mask[y, x]
    footprint = depth / intrinsics[0, 0]
    tolerance = torch.maximum(torch.full_like(depth, options.edge_factor * edge_length),
                              options.pixel_factor * footprint)
    samples = _neighbour_depths(depth_map, pixel)
    near_surface = ((samples > 0) & ((samples - depth.unsqueeze(-1)).abs() <= tolerance.unsqueeze(-1))).any(-1)
    return inside & facing & in_mask & near_surface, pixel


def observe(capture: Capture, vertices: Tensor, faces: Tensor, options: VisibilityOptions = VisibilityOptions(),
            progress: bool = False) -> Observations:
    """Observations of every vertex in every photo of ``capture``, packed by vertex."""
    from tqdm.auto import tqdm

    from svflash.render.rasterize import Rasterizer

    normals = vertex_normals(vertices, faces)
    edge_length = mean_edge_length(vertices, faces)
    centres = capture.cameras.centres
    rows_vertex, rows_photo, rows_pixel, rows_radiance, rows_conf = [], [], [], [], []
    with Rasterizer(vertices, faces, capture.cameras.width, capture.cameras.height, options.platform) as raster:
        for k in tqdm(range(len(capture)), desc="observing", disable=not progress, leave=False):
            intrinsics = capture.cameras.intrinsics[k]
            world_to_camera = capture.cameras.world_to_camera[k]
            depth_map = torch.from_numpy(raster.depth(intrinsics, world_to_camera)).to(vertices.device, vertices.dtype)
            visible, pixel = visible_in_photo(vertices, normals, depth_map, capture.masks[k], intrinsics,
                                              world_to_camera, centres[k], edge_length, options)
            index = visible.nonzero().squeeze(-1)
            seen_pixel = pixel[index]
            rows_vertex.append(index)
            rows_photo.append(torch.full_like(index, k))
            rows_pixel.append(seen_pixel)
            rows_radiance.append(sample_bilinear(capture.photos[k], seen_pixel))
            if capture.confidence is not None:
                rows_conf.append(sample_bilinear(capture.confidence[k][None], seen_pixel)[:, 0])
            else:
                rows_conf.append(torch.ones_like(seen_pixel[:, 0]))
    vertex = torch.cat(rows_vertex)
    photo = torch.cat(rows_photo)
    order = torch.argsort(vertex * len(capture) + photo)
    vertex, photo = vertex[order], photo[order]
    points = vertices[vertex]
    irradiance, light, distance = flash_irradiance(capture, photo, points)
    view = safe_normalize(centres[photo] - points)
    normal = normals[vertex]
    return Observations(
        vertex=vertex, photo=photo, pixel=torch.cat(rows_pixel)[order], radiance=torch.cat(rows_radiance)[order],
        light=light, view=view, light_distance=distance, irradiance=irradiance,
        cos_light=(normal * light).sum(-1), cos_view=(normal * view).sum(-1),
        confidence=torch.cat(rows_conf)[order], num_vertices=vertices.shape[0], num_photos=len(capture))
