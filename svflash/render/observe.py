"""Per-vertex observations of a mesh in every photo (visibility, radiance, geometry).

A vertex p is observed in photo k when it projects inside the image and the mask, faces
the camera (geometric normal · view > ``min_cos_view``), and passes the depth test against
the rasterised depth map (rendered ``supersample`` times finer than the photo). Each depth
sample is compared with the range between the vertex's own depth and the depth at which
that sample's ray meets the vertex's tangent plane (so grazing views need no looser
tolerance): some sample of the 2x2 around the projection must lie in that range widened by
``tolerance``, and the sample containing the projection must show nothing in front of it;
tolerance = max(edge_factor · mean edge length, pixel_factor · pixel footprint at that depth).
With ``flash_shadows``, a sample is also dropped where the mesh blocks the way from the vertex
to that photo's flash (a shadow ray, embree): the flash sits a few cm beside the lens, so it
casts thin shadows along occluding contours and into concavities, dark samples that no
reflectance explains.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from svflash.geometry.mesh import mean_edge_length, safe_normalize, vertex_normals
from svflash.types import Capture, Observations

__all__ = ["VisibilityOptions", "project_points", "flash_positions", "flash_irradiance",
           "sample_bilinear", "sample_in_frame", "visible_in_photo", "observe"]


@dataclass(frozen=True)
class VisibilityOptions:
    edge_factor: float = 0.5
    pixel_factor: float = 1.0
    min_cos_view: float = 0.0
    platform: str = "auto"
    supersample: int = 2
    flash_shadows: bool = True
    edge_margin: float = 0.0


def project_points(points: Tensor, intrinsics: Tensor, world_to_camera: Tensor):
    """Project world points into one camera.

    Args:
        points: ``(..., 3)``; intrinsics: ``(3, 3)``; world_to_camera: ``(4, 4)``.
    Returns:
        pixel ``(..., 2)`` (x, y; pixel centres at +0.5) and depth ``(...,)`` (camera z).
    """
    camera_points = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    depth = camera_points[..., 2]
    safe = torch.where(depth.abs() > 1e-12, depth, torch.full_like(depth, 1e-12))
    homogeneous = camera_points @ intrinsics.T
    return homogeneous[..., :2] / safe.unsqueeze(-1), depth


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


def sample_bilinear(image: Tensor, pixel: Tensor, padding: str = "border") -> Tensor:
    """Bilinear samples of ``image`` ``(C, H, W)`` at ``pixel`` ``(N, 2)`` -> ``(N, C)``; beyond
    the outermost pixel centres the edge value (``padding="border"``) or zero (``"zeros"``)."""
    height, width = image.shape[-2:]
    grid = torch.stack([2.0 * pixel[:, 0] / width - 1.0, 2.0 * pixel[:, 1] / height - 1.0], dim=-1)
    sampled = F.grid_sample(image.unsqueeze(0), grid.view(1, 1, -1, 2).to(image.dtype), mode="bilinear",
                            padding_mode=padding, align_corners=False)
    return sampled[0, :, 0, :].T


def sample_in_frame(image: Tensor, pixel: Tensor) -> Tensor:
    """Bilinear samples ``(N, C)`` of ``image`` ``(C, H, W)`` at ``pixel`` ``(N, 2)``: zero
    beyond the outermost pixel centres, NaN outside the frame."""
    height, width = image.shape[-2:]
    values = sample_bilinear(image, pixel, padding="zeros")
    inside = (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    return torch.where(inside.unsqueeze(-1), values, torch.full_like(values, float("nan")))


def _sample_positions(pixel: Tensor, height: int, width: int) -> Tensor:
    """``(N, 5, 2)`` integer (x, y) of the depth samples used for a projected point: the 2x2
    samples whose centres surround it, then the sample that contains it."""
    base = torch.floor(pixel - 0.5).long()
    offsets = torch.tensor([[0, 0], [1, 0], [0, 1], [1, 1]], device=pixel.device)
    positions = torch.cat([base.unsqueeze(1) + offsets, pixel.floor().long().unsqueeze(1)], dim=1)
    positions[..., 0] = positions[..., 0].clamp(0, width - 1)
    positions[..., 1] = positions[..., 1].clamp(0, height - 1)
    return positions


def tangent_plane_depth(camera_point: Tensor, camera_normal: Tensor, positions: Tensor,
                        intrinsics: Tensor) -> Tensor:
    """Depth (camera z) at which the rays through sample centres meet each vertex's tangent plane.

    Args:
        camera_point, camera_normal: ``(N, 3)`` vertex and normal in camera coordinates.
        positions: ``(N, S, 2)`` integer sample (x, y); intrinsics: ``(3, 3)`` of the sampled grid.
    Returns:
        ``(N, S)`` depths (the vertex's own depth where a ray runs along the plane).
    """
    centres = positions.to(camera_point.dtype) + 0.5
    rays = torch.stack([(centres[..., 0] - intrinsics[0, 2]) / intrinsics[0, 0],
                        (centres[..., 1] - intrinsics[1, 2]) / intrinsics[1, 1],
                        torch.ones_like(centres[..., 0])], dim=-1)
    numerator = (camera_normal * camera_point).sum(-1, keepdim=True)
    denominator = (rays * camera_normal.unsqueeze(1)).sum(-1)
    parallel = denominator.abs() < 1e-3 * rays.norm(dim=-1)
    depth = numerator / torch.where(parallel, torch.ones_like(denominator), denominator)
    own = camera_point[:, 2:3].expand_as(depth)
    return torch.where(parallel | (depth <= 0), own, depth)


def visible_in_photo(vertices: Tensor, normals: Tensor, depth_map: Tensor, mask: Tensor, intrinsics: Tensor,
                     world_to_camera: Tensor, camera_centre: Tensor, edge_length: float,
                     options: VisibilityOptions) -> tuple[Tensor, Tensor]:
    """Which vertices one photo sees.

    Args:
        vertices, normals: ``(P, 3)``; depth_map: ``(sH, sW)`` rendered z (0 = empty), s the
        supersampling factor; mask: ``(H, W)`` bool, the photo's size; intrinsics ``(3, 3)``
        of the photo; world_to_camera ``(4, 4)``; camera_centre ``(3,)``.
    Returns:
        visible ``(P,)`` bool and pixel ``(P, 2)`` (photo pixels).
    """
    height, width = mask.shape
    pixel, depth = project_points(vertices, intrinsics, world_to_camera)
    inside = (depth > 0) & (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    view = safe_normalize(camera_centre - vertices)
    facing = (normals * view).sum(-1) > max(options.min_cos_view, 0.0)
    in_mask = mask[pixel[:, 1].floor().long().clamp(0, height - 1), pixel[:, 0].floor().long().clamp(0, width - 1)]
    scale = depth_map.shape[1] / width
    sample_intrinsics = intrinsics.clone()
    sample_intrinsics[:2] *= scale
    positions = _sample_positions(pixel * scale, *depth_map.shape)
    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
    camera_point, camera_normal = vertices @ rotation.T + translation, normals @ rotation.T
    expected = tangent_plane_depth(camera_point, camera_normal, positions, sample_intrinsics)
    rendered = depth_map[positions[..., 1], positions[..., 0]]
    footprint = depth / intrinsics[0, 0]
    tolerance = torch.maximum(torch.full_like(depth, options.edge_factor * edge_length),
                              options.pixel_factor * footprint)
    on_surface, low = depth_agrees(rendered, expected, depth, tolerance)
    near_surface = on_surface[:, :4].any(-1)
    occluder_in_front = (rendered[:, 4] > 0) & (rendered[:, 4] < low[:, 4])
    visible = inside & facing & in_mask & near_surface & ~occluder_in_front
    if options.edge_margin > 0:
        visible &= clear_of_edges(pixel, depth, tolerance, camera_point, camera_normal, depth_map, mask,
                                  sample_intrinsics, scale, options.edge_margin)
    return visible, pixel


def depth_agrees(rendered: Tensor, expected: Tensor, depth: Tensor, tolerance: Tensor) -> tuple[Tensor, Tensor]:
    """Whether rendered depths ``(N, S)`` lie on a vertex's surface: within ``tolerance`` ``(N,)`` of
    the span between its tangent-plane depths ``expected`` ``(N, S)`` and its own ``depth`` ``(N,)``
    (0 = no surface never agrees). Returns the bool ``(N, S)`` and the span's lower bound ``(N, S)``."""
    low = torch.minimum(expected, depth.unsqueeze(-1)) - tolerance.unsqueeze(-1)
    high = torch.maximum(expected, depth.unsqueeze(-1)) + tolerance.unsqueeze(-1)
    return (rendered > 0) & (rendered >= low) & (rendered <= high), low


EDGE_STENCIL = ((-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1))


def clear_of_edges(pixel: Tensor, depth: Tensor, tolerance: Tensor, camera_point: Tensor, camera_normal: Tensor,
                   depth_map: Tensor, mask: Tensor, sample_intrinsics: Tensor, scale: float,
                   margin: float) -> Tensor:
    """``(N,)`` bool: the points ``margin`` photo pixels around each projection (8 around it) all
    lie in the mask and on the vertex's own surface, so the photo's pixels that the bilinear sample
    reads are not mixed with a silhouette's background or an occluding edge (each such pixel
    integrates both sides of the edge).

    Args:
        pixel: ``(N, 2)`` photo pixels; depth, tolerance: ``(N,)``; camera_point, camera_normal:
        ``(N, 3)`` in camera coordinates; depth_map: ``(sH, sW)``; mask: ``(H, W)`` bool;
        sample_intrinsics: ``(3, 3)`` of the depth map; scale: its size / the photo's.
    """
    height, width = mask.shape
    offsets = torch.tensor(EDGE_STENCIL, dtype=pixel.dtype, device=pixel.device) * margin
    around = pixel.unsqueeze(1) + offsets  # (N, 8, 2) photo pixels
    x = around[..., 0].floor().long().clamp(0, width - 1)
    y = around[..., 1].floor().long().clamp(0, height - 1)
    in_mask = mask[y, x].all(-1)
    fine = (around * scale).floor().long()
    fine[..., 0] = fine[..., 0].clamp(0, depth_map.shape[1] - 1)
    fine[..., 1] = fine[..., 1].clamp(0, depth_map.shape[0] - 1)
    expected = tangent_plane_depth(camera_point, camera_normal, fine, sample_intrinsics)
    on_surface, _ = depth_agrees(depth_map[fine[..., 1], fine[..., 0]], expected, depth, tolerance)
    return in_mask & on_surface.all(-1)


def observe(capture: Capture, vertices: Tensor, faces: Tensor, options: VisibilityOptions = VisibilityOptions(),
            progress: bool = False) -> Observations:
    """Observations of every vertex in every photo of ``capture``, packed by vertex then photo.

    Two passes: the first rasterises each photo and keeps only a ``(K, P)`` visibility mask;
    the second writes every visible (vertex, photo) row straight into its place in the
    packed arrays (a counting sort), so memory is the output plus one photo's rows.
    """
    from svflash.progress import progress_bar
    from svflash.render.rasterize import Rasterizer

    normals = vertex_normals(vertices, faces)
    edge_length = mean_edge_length(vertices, faces)
    centres = capture.cameras.centres
    factor = int(options.supersample)
    upscale = torch.diag(torch.tensor([factor, factor, 1.0], dtype=vertices.dtype, device=vertices.device))
    visibility = torch.zeros(len(capture), vertices.shape[0], dtype=torch.bool, device=vertices.device)
    with Rasterizer(vertices, faces, capture.cameras.width * factor, capture.cameras.height * factor,
                    options.platform, face_ids=False) as raster:
        for k in progress_bar(range(len(capture)), "observing", progress):
            intrinsics = capture.cameras.intrinsics[k]
            world_to_camera = capture.cameras.world_to_camera[k]
            depth_map = torch.from_numpy(raster.depth(upscale @ intrinsics, world_to_camera)).to(vertices.device,
                                                                                                vertices.dtype)
            visibility[k], _ = visible_in_photo(vertices, normals, depth_map, capture.masks[k], intrinsics,
                                                world_to_camera, centres[k], edge_length, options)
    observations = _pack_observations(capture, vertices, normals, visibility)
    if options.flash_shadows and len(observations):
        from svflash.render.shadows import ShadowCaster

        lit = ShadowCaster(vertices, faces).visible(vertices[observations.vertex], normals[observations.vertex],
                                                    observations.light, observations.light_distance)
        observations = observations.select(lit.to(observations.vertex.device))
    return observations


def _pack_observations(capture: Capture, vertices: Tensor, normals: Tensor, visibility: Tensor) -> Observations:
    """Rows for every True of ``visibility`` ``(K, P)``, sorted by vertex then photo."""
    counts = visibility.sum(0)
    total = int(counts.sum())
    centres = capture.cameras.centres
    offsets = torch.cumsum(counts, 0) - counts
    filled = torch.zeros_like(counts)
    channels = capture.photos.shape[1]
    like = vertices.new_empty
    out = {"vertex": torch.empty(total, dtype=torch.long, device=vertices.device),
           "photo": torch.empty(total, dtype=torch.long, device=vertices.device),
           "pixel": like(total, 2), "radiance": like(total, channels), "confidence": like(total),
           "light": like(total, 3), "view": like(total, 3), "light_distance": like(total),
           "irradiance": like(total, channels), "cos_light": like(total), "cos_view": like(total)}
    for k in range(len(capture)):
        index = visibility[k].nonzero().squeeze(-1)
        rows = offsets[index] + filled[index]
        filled[index] += 1
        points = vertices[index]
        pixel, _ = project_points(points, capture.cameras.intrinsics[k], capture.cameras.world_to_camera[k])
        photo = torch.full_like(index, k)
        irradiance, light, distance = flash_irradiance(capture, photo, points)
        view = safe_normalize(centres[k] - points)
        normal = normals[index]
        confidence = (sample_bilinear(capture.confidence[k][None], pixel)[:, 0] if capture.confidence is not None
                      else torch.ones_like(distance))
        values = {"vertex": index, "photo": photo, "pixel": pixel,
                  "radiance": sample_bilinear(capture.photos[k], pixel),
                  "confidence": confidence, "light": light, "view": view, "light_distance": distance,
                  "irradiance": irradiance, "cos_light": (normal * light).sum(-1), "cos_view": (normal * view).sum(-1)}
        for name, value in values.items():
            out[name].index_copy_(0, rows, value.to(out[name].dtype))
    return Observations(num_vertices=vertices.shape[0], num_photos=len(capture), **out)

