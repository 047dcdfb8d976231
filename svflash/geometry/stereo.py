"""Multi-view stereo on the CPU (or CUDA): depth maps by a hull-guided sweep scored with
normalised cross-correlation, checked across views, fused into oriented points.

The true surface lies inside the visual hull of the masks, so each reference pixel's depth
is searched along its ray from the hull's front surface inward: candidate depths
``z = z_hull(u) + δ_j`` with ``δ`` from ``-front_margin`` to ``+max_depth`` (scene units).
Every pixel of a window is tested at its own ``z_hull + δ``, so the window follows the hull's
shape rather than a fronto-parallel plane. A candidate is kept only where it lies inside the
hull (the carved grid's distance field, with a tolerance) and inside the neighbour's mask.

Matching (``MatchOptions.signal``): by default the photos' chromaticity, projected on its main
axis over the object (``chromatic_axis``): a flash moves with the camera, so the shading of
a point (its cosine to the flash, the relief's light and shade) differs between views, and
luminance windows matched across views are pulled toward deeper depths (measured: 0.38 mm
median on the bunny benchmark at 256 px, against 0.03 mm with chromaticity, which shading
does not change). ``signal="luminance"`` matches gamma-1/2.2 luminance instead (for grey
textures). Normalised cross-correlation removes each window's gain and offset. Windows whose
reference values do not vary (no texture) are not matched. The flash's highlight moves with the camera,
so each candidate is scored by the mean of the best ``best_of`` neighbours' NCCs (views
where the window shows a highlight, or is occluded, score low and are left out); pixels
brighter than ``highlight_quantile`` of the reference's object pixels are not matched.

Per view: the best δ (winner takes all, refined by a parabola through its neighbours'
costs), its score, then a geometric check: a pixel's point must reproject within
``consistency`` (relative depth) of the depth maps of at least ``min_consistent`` other
views. Normals come from the depth map's gradients (central differences of the
back-projected points), oriented toward the camera.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from svflash.geometry.mesh import safe_normalize
from svflash.render.observe import project_points
from svflash.types import camera_centres

__all__ = ["MatchOptions", "choose_neighbours", "matching_image", "chromatic_axis", "log_chromaticity",
           "window_statistics", "pixel_rays_camera",
           "sweep_depth", "depth_normals", "consistent_depths", "fuse_depth_maps", "DepthMap"]


@dataclass(frozen=True)
class MatchOptions:
    """Settings of the depth sweep (lengths in scene units)."""
    window: int = 7
    signal: str = "chroma"
    neighbours: int = 4
    best_of: int = 2
    steps: int = 48
    front_margin: float = 0.0
    max_depth: float = 0.0
    min_ncc: float = 0.5
    min_texture: float = 0.01
    highlight_quantile: float = 0.995
    hull_tolerance: float = 0.0
    min_angle_degrees: float = 5.0
    max_angle_degrees: float = 45.0


@dataclass(frozen=True)
class DepthMap:
    """One view's fused-ready result: ``depth`` ``(H, W)`` (0 = none), ``score`` ``(H, W)`` (mean
    NCC of the best neighbours), ``normals`` ``(H, W, 3)`` world-frame unit normals."""
    depth: Tensor
    score: Tensor
    normals: Tensor


def choose_neighbours(centres: Tensor, target: Tensor, count: int, min_angle_degrees: float = 5.0,
                      max_angle_degrees: float = 45.0) -> List[List[int]]:
    """For each camera, up to ``count`` others whose direction from ``target`` ``(3,)`` differs by
    ``min``..``max`` degrees, nearest in angle first. ``centres`` ``(K, 3)``."""
    directions = safe_normalize(centres - target)
    angles = torch.rad2deg(torch.arccos((directions @ directions.T).clamp(-1, 1)))
    chosen = []
    for k in range(len(centres)):
        order = torch.argsort(angles[k])
        ok = [int(j) for j in order if j != k and min_angle_degrees <= float(angles[k, j]) <= max_angle_degrees]
        chosen.append(ok[:count])
    return chosen


def log_chromaticity(photo: Tensor, floor: float = 1e-3) -> Tensor:
    """``(C - 1, H, W)``: ``log(channel / mean of the channels)`` of a linear photo ``(C, H, W)``
    for all channels but the last (shading scales every channel alike, so it cancels)."""
    values = photo.clamp_min(0) + floor
    return torch.log(values[:-1] / values.mean(0, keepdim=True))


def chromatic_axis(photos: Tensor, masks: Tensor, samples: int = 200_000) -> Tensor:
    """``(C - 1,)`` unit principal axis of the log-chromaticity of the masked pixels of
    ``photos`` ``(K, C, H, W)`` (``masks`` ``(K, H, W)``): the colour direction along which the
    object's texture varies most."""
    chroma = torch.stack([log_chromaticity(photo) for photo in photos])          # (K, C-1, H, W)
    values = chroma.permute(0, 2, 3, 1)[masks]                                     # (N, C-1)
    if len(values) > samples:
        values = values[torch.linspace(0, len(values) - 1, samples, device=values.device).long()]
    if len(values) < 2:
        return torch.ones(chroma.shape[1], dtype=photos.dtype, device=photos.device) / chroma.shape[1] ** 0.5
    centred = values - values.mean(0)
    _, _, vectors = torch.linalg.svd(centred.double(), full_matrices=False)
    return vectors[0].to(photos.dtype)


def matching_image(photo: Tensor, mask: Tensor, highlight_quantile: float, signal: str = "luminance",
                   axis: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """``(H, W)`` values to match of a linear photo ``(C, H, W)`` and ``(H, W)`` bool of the pixels
    to match: inside ``mask`` and not brighter than the ``highlight_quantile`` of the masked
    luminance (clipped highlights and flash glare).

    ``signal``: ``luminance`` (gamma 1/2.2) or ``chroma`` (the log-chromaticity projected on
    ``axis``, from :func:`chromatic_axis`).
    """
    weights = torch.tensor([0.2126, 0.7152, 0.0722], dtype=photo.dtype, device=photo.device)[:photo.shape[0]]
    luminance = (photo * (weights / weights.sum()).view(-1, 1, 1)).sum(0).clamp_min(0)
    usable = mask.clone()
    if mask.any() and highlight_quantile < 1:
        limit = torch.quantile(luminance[mask].float()[:1_000_000], highlight_quantile).to(luminance)
        usable &= luminance <= limit
    if signal == "luminance":
        return luminance ** (1 / 2.2), usable
    if signal != "chroma":
        raise ValueError(f"signal={signal!r}; choose chroma or luminance")
    if axis is None or photo.shape[0] < 2:
        raise ValueError("signal=chroma needs a colour photo and its chromatic axis")
    return (log_chromaticity(photo) * axis.view(-1, 1, 1)).sum(0), usable


def _box(image: Tensor, window: int) -> Tensor:
    """Mean over ``window x window`` neighbourhoods of ``(..., H, W)`` (zero padding)."""
    shape = image.shape
    flat = image.reshape(-1, 1, *shape[-2:])
    out = F.avg_pool2d(flat, window, stride=1, padding=window // 2, count_include_pad=True)
    return out.reshape(shape)


def window_statistics(values: Tensor, valid: Tensor, window: int) -> Tuple[Tensor, Tensor, Tensor]:
    """Windowed count fraction, mean and variance of ``values`` ``(..., H, W)`` over ``valid`` pixels."""
    weight = valid.to(values.dtype)
    share = _box(weight, window)
    safe = share.clamp_min(1e-12)
    mean = _box(values * weight, window) / safe
    variance = (_box(values * values * weight, window) / safe - mean * mean).clamp_min(0)
    return share, mean, variance


def pixel_rays_camera(intrinsics: Tensor, height: int, width: int) -> Tensor:
    """``(H, W, 3)`` camera-frame rays ``K^-1 (u + 0.5, v + 0.5, 1)`` (z = 1)."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=intrinsics.dtype, device=intrinsics.device) + 0.5,
                            torch.arange(width, dtype=intrinsics.dtype, device=intrinsics.device) + 0.5,
                            indexing="ij")
    pixels = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1)
    return pixels @ torch.linalg.inv(intrinsics).T


def _sample(image: Tensor, pixel: Tensor, mode: str = "bilinear") -> Tensor:
    """Samples of ``image`` ``(H, W)`` at ``pixel`` ``(..., 2)`` (x, y; centres at +0.5); 0 outside."""
    height, width = image.shape
    grid = torch.stack([2 * pixel[..., 0] / width - 1, 2 * pixel[..., 1] / height - 1], dim=-1)
    flat = grid.reshape(1, 1, -1, 2).to(image.dtype)
    out = F.grid_sample(image[None, None], flat, mode=mode, padding_mode="zeros", align_corners=False)
    return out.reshape(pixel.shape[:-1])


def sweep_depth(reference: int, images: Tensor, usable: Tensor, masks: Tensor, intrinsics: Tensor,
                world_to_camera: Tensor, front_depth: Tensor, neighbours: List[int], inside_hull,
                options: MatchOptions) -> Tuple[Tensor, Tensor]:
    """Depth ``(H, W)`` (0 = no match) and score ``(H, W)`` of one reference view.

    Args:
        images: ``(K, H, W)`` matching images (:func:`matching_image`); usable: ``(K, H, W)``
            bool pixels fit to match; masks: ``(K, H, W)`` bool object masks.
        intrinsics, world_to_camera: ``(K, 3, 3)``, ``(K, 4, 4)``.
        front_depth: ``(H, W)`` the hull's depth in the reference view (0 = no hull).
        neighbours: the views compared with the reference.
        inside_hull: callable ``(N, 3) -> (N,)`` bool, whether world points lie in the hull.
    """
    height, width = front_depth.shape
    dtype, device = images.dtype, images.device
    window = options.window
    share_r, mean_r, var_r = window_statistics(images[reference], usable[reference], window)
    textured = (share_r > 0.6) & (var_r.sqrt() > options.min_texture) & usable[reference] & (front_depth > 0)
    rows = textured.nonzero()
    if len(rows) == 0 or not neighbours:
        zeros = torch.zeros(height, width, dtype=dtype, device=device)
        return zeros, zeros.clone()
    # work on the bounding box of the textured pixels, padded by the window
    pad = window
    top, left = int(rows[:, 0].min()) - pad, int(rows[:, 1].min()) - pad
    bottom, right = int(rows[:, 0].max()) + pad + 1, int(rows[:, 1].max()) + pad + 1
    top, left, bottom, right = max(0, top), max(0, left), min(height, bottom), min(width, right)
    crop = (slice(top, bottom), slice(left, right))
    rays = pixel_rays_camera(intrinsics[reference], height, width)[crop]                       # (h, w, 3)
    base = front_depth[crop]
    reference_values = images[reference][crop]
    reference_valid = usable[reference][crop]
    rotation, translation = world_to_camera[reference, :3, :3], world_to_camera[reference, :3, 3]
    offsets = torch.linspace(-options.front_margin, options.max_depth, options.steps, dtype=dtype, device=device)
    on_hull = base > 0
    costs = []
    # all candidate depths of a chunk of steps at once: (S, h, w) tensors, few large operations
    chunk = max(1, (1 << 22) // max(1, base.numel()))
    for start in range(0, options.steps, chunk):
        step_offsets = offsets[start:start + chunk].view(-1, 1, 1)
        depth = torch.where(on_hull, base + step_offsets, torch.zeros_like(base))                # (S, h, w)
        world = (rays * depth.unsqueeze(-1) - translation) @ rotation                            # R^T (x - t)
        inside = on_hull & inside_hull(world.reshape(-1, 3)).reshape(depth.shape) & reference_valid
        scores = []
        for other in neighbours:
            pixel, _ = project_points(world, intrinsics[other], world_to_camera[other])
            warped = _sample(images[other], pixel)
            seen = inside & (_sample(masks[other].to(dtype), pixel, "nearest") > 0.5) & \
                (_sample(usable[other].to(dtype), pixel, "nearest") > 0.5)
            share, mean_w, var_w = window_statistics(warped, seen, window)
            _, mean_rr, var_rr = window_statistics(reference_values.expand_as(warped), seen, window)
            cross = _box(reference_values * warped * seen.to(dtype), window) / share.clamp_min(1e-12) - mean_rr * mean_w
            ncc = cross / (var_rr * var_w).clamp_min(1e-12).sqrt()
            textured_pair = (share > 0.6) & (var_w.sqrt() > options.min_texture)
            scores.append(torch.where(textured_pair, ncc, torch.full_like(ncc, -1.0)))
        stacked = torch.stack(scores)                                                             # (N, S, h, w)
        best = torch.topk(stacked, min(options.best_of, len(scores)), dim=0).values.mean(0)
        costs.append(torch.where(inside, 1.0 - best, torch.full_like(best, 2.0)))
    costs = torch.cat(costs)
    best_cost, best_step = costs.min(0)
    refined = best_step.to(dtype)
    inner = (best_step > 0) & (best_step < options.steps - 1)
    low = costs.gather(0, (best_step - 1).clamp_min(0).unsqueeze(0))[0]
    high = costs.gather(0, (best_step + 1).clamp_max(options.steps - 1).unsqueeze(0))[0]
    curvature = low + high - 2 * best_cost
    shift = torch.where(inner & (curvature > 1e-9), 0.5 * (low - high) / curvature.clamp_min(1e-9),
                        torch.zeros_like(best_cost)).clamp(-0.5, 0.5)
    refined = refined + shift
    step_size = (options.max_depth + options.front_margin) / max(1, options.steps - 1)
    depth = base - options.front_margin + refined * step_size
    score = 1.0 - best_cost
    keep = textured[crop] & (score >= options.min_ncc)
    out_depth = torch.zeros(height, width, dtype=dtype, device=device)
    out_score = torch.zeros(height, width, dtype=dtype, device=device)
    out_depth[crop] = torch.where(keep, depth, torch.zeros_like(depth))
    out_score[crop] = torch.where(keep, score, torch.zeros_like(score))
    return out_depth, out_score


def back_project(depth: Tensor, intrinsics: Tensor, world_to_camera: Tensor) -> Tensor:
    """``(H, W, 3)`` world points of a depth map (z along the camera axis)."""
    rays = pixel_rays_camera(intrinsics, *depth.shape)
    camera_points = rays * depth.unsqueeze(-1)
    return (camera_points - world_to_camera[:3, 3]) @ world_to_camera[:3, :3]


def depth_normals(depth: Tensor, intrinsics: Tensor, world_to_camera: Tensor) -> Tensor:
    """``(H, W, 3)`` world-frame unit normals of a depth map from central differences of its
    back-projected points, facing the camera; 0 where a neighbour has no depth."""
    points = back_project(depth, intrinsics, world_to_camera)
    valid = depth > 0
    dx = torch.zeros_like(points)
    dy = torch.zeros_like(points)
    dx[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dy[1:-1] = points[2:] - points[:-2]
    ok = valid.clone()
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[1:-1] &= valid[2:] & valid[:-2]
    ok[:, [0, -1]] = False
    ok[[0, -1]] = False
    normals = safe_normalize(torch.linalg.cross(dx, dy, dim=-1))
    centre = camera_centres(world_to_camera)
    towards = ((centre - points) * normals).sum(-1, keepdim=True)
    normals = torch.where(towards < 0, -normals, normals)
    return torch.where(ok.unsqueeze(-1), normals, torch.zeros_like(normals))


def consistent_depths(depths: Tensor, intrinsics: Tensor, world_to_camera: Tensor, neighbours: List[List[int]],
                      tolerance: float, min_consistent: int) -> Tensor:
    """``(K, H, W)`` bool: depths that at least ``min_consistent`` neighbour views confirm, each
    by a depth within ``tolerance`` (relative) where the point reprojects into it."""
    agree = torch.zeros_like(depths, dtype=torch.long)
    for reference in range(len(depths)):
        valid = depths[reference] > 0
        if not bool(valid.any()):
            continue
        points = back_project(depths[reference], intrinsics[reference], world_to_camera[reference])
        for other in neighbours[reference]:
            pixel, projected = project_points(points, intrinsics[other], world_to_camera[other])
            seen = _sample(depths[other], pixel, "nearest")
            close = (seen > 0) & ((seen - projected).abs() <= tolerance * projected.abs())
            agree[reference] += (close & valid).long()
    return (agree >= min_consistent) & (depths > 0)


def fuse_depth_maps(maps: Dict[int, DepthMap], keep: Tensor, intrinsics: Tensor,
                    world_to_camera: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Oriented points ``(N, 3)``, normals ``(N, 3)`` and scores ``(N,)`` of the kept pixels
    (``keep`` ``(K, H, W)`` bool) that have a normal."""
    points, normals, scores = [], [], []
    for view, result in maps.items():
        chosen = keep[view] & (result.normals.norm(dim=-1) > 0.5)
        if not bool(chosen.any()):
            continue
        world = back_project(result.depth, intrinsics[view], world_to_camera[view])
        points.append(world[chosen])
        normals.append(result.normals[chosen])
        scores.append(result.score[chosen])
    if not points:
        empty = intrinsics.new_zeros(0, 3)
        return empty, empty.clone(), intrinsics.new_zeros(0)
    return torch.cat(points), torch.cat(normals), torch.cat(scores)
