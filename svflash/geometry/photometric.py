"""Photo-consistency of the mesh: how far along its normal each vertex should move so that
the photos agree with the current reflectance model there.

For a vertex p at X with normal n, a candidate position ``X + t n`` carries a small patch of
points q on its tangent plane (``patch`` x ``patch`` points, ``spacing`` apart, about a pixel
footprint). In every photo k that saw p (the current observations), each patch point is
projected and the photo sampled (bilinear): L_kq. The model predicts p's radiance in photo k,
f_k (p's blended BRDF and shading normal under that photo's flash: its shading and its
highlight, which move with the camera). At the right position every photo shows the same
surface point at q, so L_kq / f_k is the same in all photos (the point's own albedo, up to
the model's error); elsewhere each photo shows another point. The cost is that spread:

    cost_p(t) = Σ_qc [Σ_k w L² − (Σ_k w L f)² / Σ_k w f²] / Σ_qck w L²

with the observations' row weights w: per patch point and channel, the residual of the best
single albedo. Texture inside the patch costs nothing; the fitted albedo at p does not enter
(it was fitted from the misplaced samples). The best t of a
uniform set of candidates in ``[-range, +range]`` (refined by a parabola through its
neighbours' costs) is returned with the relative cost gain against t = 0; a vertex whose
photos do not vary with t (no texture, too few photos) gains nothing and keeps t = 0.
"""
from __future__ import annotations

import math
from typing import Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from svflash.types import Capture, Observations

__all__ = ["patch_offsets", "rank_within_groups", "smooth_offsets", "aggregate_costs", "outside_masks",
           "photometric_costs", "best_offsets"]


def patch_offsets(normals: Tensor, size: int, spacing: float) -> Tensor:
    """``(P, size², 3)`` offsets of a square patch of points on each vertex's tangent plane."""
    from svflash.reflectance import tangent_frames

    first, second = tangent_frames(normals)
    steps = (torch.arange(size, dtype=normals.dtype, device=normals.device) - (size - 1) / 2) * spacing
    u, v = torch.meshgrid(steps, steps, indexing="ij")
    return u.reshape(1, -1, 1) * first.unsqueeze(1) + v.reshape(1, -1, 1) * second.unsqueeze(1)


def rank_within_groups(group: Tensor, key: Tensor, count: int) -> Tensor:
    """``(N,)`` the rank (0 = smallest ``key``) of each row among the rows of its ``group`` (``0..count-1``)."""
    order = torch.argsort(key, stable=True)
    order = order[torch.argsort(group[order], stable=True)]
    sizes = torch.bincount(group, minlength=count)
    starts = torch.cumsum(sizes, 0) - sizes
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(order), device=group.device) - starts[group[order]]
    return rank


def _sample_photo(photo: Tensor, pixel: Tensor) -> Tensor:
    """Bilinear samples ``(N, C)`` of ``photo`` ``(C, H, W)`` at ``pixel`` ``(N, 2)``; NaN outside."""
    height, width = photo.shape[-2:]
    grid = torch.stack([2 * pixel[:, 0] / width - 1, 2 * pixel[:, 1] / height - 1], dim=-1)
    values = F.grid_sample(photo[None], grid.view(1, 1, -1, 2).to(photo.dtype), mode="bilinear",
                           padding_mode="zeros", align_corners=False)[0, :, 0].T
    inside = (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    return torch.where(inside.unsqueeze(-1), values, torch.full_like(values, float("nan")))


def smooth_offsets(offset: Tensor, weight: Tensor, edges: Tensor, rounds: int) -> Tensor:
    """``(P,)`` offsets after ``rounds`` of a weighted mean over each vertex and its 1-ring.

    Each vertex's offset along its normal is chosen on its own, so neighbours can disagree
    by a search step and crumple the surface (folds that shade and shadow wrongly); the mean,
    weighted by ``weight`` ``(P,)`` (how much a vertex's photos agree, > 0), keeps the well-
    supported offsets and pulls the weak ones to their neighbours'. ``edges`` ``(E, 2)``.
    """
    from svflash.geometry.mesh import neighbour_mean

    for _ in range(int(rounds)):
        mean, mass = neighbour_mean(offset.unsqueeze(-1), edges, weight)
        offset = (weight * offset + mass * mean[:, 0]) / (weight + mass).clamp_min(1e-300)
    return offset


def aggregate_costs(costs: Tensor, edges: Tensor, rounds: int) -> Tensor:
    """``(P, T)`` cost curves after ``rounds`` of a mean over each vertex and its 1-ring.

    One vertex's patch is a few pixels wide, so its cost curve ``costs`` ``(P, T)`` (the same
    candidate offsets for every vertex) is noisy: at the true surface its own minimum lies
    a pixel or two off. Neighbours lie on nearly the same surface, so summing their curves
    (cost aggregation, as in stereo matching) keeps the common minimum and averages the
    noise. A candidate that is +inf for a vertex (outside the hull) stays +inf for it and
    adds nothing to its neighbours'. ``edges`` ``(E, 2)``.
    """
    from svflash.geometry.mesh import neighbour_mean

    allowed = torch.isfinite(costs)
    total = torch.where(allowed, costs, torch.zeros_like(costs))
    support = allowed.to(costs.dtype)
    ones = torch.ones(costs.shape[0], dtype=costs.dtype, device=costs.device)
    both = torch.cat([total, support], dim=-1)                       # (P, 2T): one ring sum per round
    for _ in range(int(rounds)):
        ring, mass = neighbour_mean(both, edges, ones)
        both = (both + mass.unsqueeze(-1) * ring) / (1 + mass.unsqueeze(-1))
    total, support = both.split(costs.shape[1], dim=-1)
    mean = total / support.clamp_min(1e-30)
    return torch.where(allowed, mean, torch.full_like(mean, math.inf))


def outside_masks(capture: Capture, points: Tensor, margin: int = 1) -> Tensor:
    """``(N,)`` bool: points that some photo frames more than ``margin`` pixels outside the
    object's mask (the mask grown by ``margin`` pixels, bilinear value below 1/2), that is,
    points outside the visual hull of the masks. The margin keeps the true surface at a
    silhouette, which projects onto the mask's edge, inside."""
    from svflash.render.observe import project_points

    outside = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    for k in range(len(capture.photos)):
        pixel, depth = project_points(points, capture.cameras.intrinsics[k].to(points),
                                      capture.cameras.world_to_camera[k].to(points))
        mask = capture.masks[k].to(points.dtype)[None, None]
        if margin > 0:
            mask = F.max_pool2d(mask, 2 * margin + 1, stride=1, padding=margin)
        value = _sample_photo(mask[0], pixel)[:, 0]                                    # NaN outside the frame
        outside |= (depth > 0) & (value < 0.5)
    return outside


def photometric_costs(capture: Capture, observations: Observations, vertices: Tensor, normals: Tensor,
                      shading_normals: Tensor, basis: Tensor, weights: Tensor, row_weight: Tensor,
                      offsets: Tensor, patch: int = 3, spacing: float = 0.0, brdf_kwargs=None,
                      max_photos: int = 0, within_hull: bool = False, max_specular: float = 1.0,
                      compare: str = "model", hull_margin: int = 1) -> Tensor:
    """``(P, T)`` cost of moving each vertex by each of ``offsets`` ``(T,)`` along ``normals``.

    Args:
        capture: the photos the observations index.
        observations: rows (vertex, photo) of the current mesh; ``row_weight`` ``(N,)`` their weights.
        vertices, normals: ``(P, 3)`` positions and the unit directions of motion.
        shading_normals: ``(P, 3)`` the model's normals; basis ``(B, C, M + 1)``; weights ``(P, B)``.
        spacing: patch point spacing (scene units); patch: points per side.
        max_photos: use at most this many photos per vertex, those of largest row weight (0: all).
        compare: ``model``: each photo's samples over the model's prediction for it, the cost
            their spread across photos over their energy (above); ``patch``: each photo's
            samples over their own patch mean (any error of the model's shading for a photo,
            smooth across the patch, cancels), the cost their spread across photos over the
            patches' own contrast: about 1 where the patch has no texture at any offset, well
            below 1 where the photos' textures line up.
        max_specular: photos whose predicted radiance is more than this share specular (the
            lobes' part) are left out: a highlight moves with the normal and the flash, not
            with the surface point, so it pulls the search off the surface (1: keep all).
        within_hull: candidates other than offset 0 that leave the masks' visual hull
            (:func:`outside_masks`, masks grown by ``hull_margin`` pixels) cost +inf: the object
            lies inside every silhouette cone.
    Vertices without rows get cost 0 for every offset.
    """
    from svflash.brdf import shade
    from svflash.render.observe import project_points

    brdf_kwargs = brdf_kwargs or {}
    count, steps = vertices.shape[0], offsets.shape[0]
    vertex, photo = observations.vertex, observations.photo
    used = row_weight > 0
    predicted = shade(basis, weights[vertex], observations.light, observations.view, shading_normals[vertex],
                      observations.irradiance, **brdf_kwargs)                                   # (N, C)
    if max_specular < 1.0:
        diffuse_basis = basis.clone()
        diffuse_basis[..., 1:] = 0.0
        diffuse = shade(diffuse_basis, weights[vertex], observations.light, observations.view,
                        shading_normals[vertex], observations.irradiance, **brdf_kwargs).sum(-1)
        total = predicted.sum(-1)
        used &= (total - diffuse) <= max_specular * total.clamp_min(1e-30)
    if max_photos > 0:
        used &= rank_within_groups(vertex, -row_weight, count) < max_photos
    vertex, photo, row_weight, predicted = vertex[used], photo[used], row_weight[used], predicted[used]
    points_per = patch * patch
    shape = patch_offsets(normals, patch, spacing)                                    # (P, Q, 3)
    channels = capture.photos.shape[1]
    totals = torch.zeros(3, count, steps, points_per, channels, dtype=vertices.dtype, device=vertices.device)
    rows_photo = photo.repeat_interleave(points_per)
    rows_vertex = vertex.repeat_interleave(points_per)
    rows_point = torch.arange(points_per, device=vertices.device).repeat(len(vertex))
    rows_predicted = predicted.repeat_interleave(points_per, 0)
    rows_weight = row_weight.repeat_interleave(points_per).unsqueeze(-1)
    slot_index = rows_vertex * points_per + rows_point
    by_photo = {k: (rows_photo == k).nonzero().squeeze(-1) for k in torch.unique(rows_photo).tolist()}
    excluded = torch.zeros(count, steps, dtype=torch.bool, device=vertices.device)
    candidates = vertices.unsqueeze(0) + offsets.view(-1, 1, 1) * normals.unsqueeze(0)           # (T, P, 3)
    if within_hull:                                   # every candidate at once: one projection per photo
        excluded = outside_masks(capture, candidates.reshape(-1, 3), hull_margin).view(steps, count).T
        excluded &= (offsets != 0).unsqueeze(0)
    for step in range(steps):
        moved = candidates[step]                                                      # (P, 3)
        points = (moved[vertex].unsqueeze(1) + shape[vertex]).reshape(-1, 3)          # (N Q, 3)
        measured = torch.empty(points.shape[0], channels, dtype=vertices.dtype, device=vertices.device)
        for k, mine in by_photo.items():
            pixel, _ = project_points(points[mine], capture.cameras.intrinsics[k].to(points),
                                      capture.cameras.world_to_camera[k].to(points))
            measured[mine] = _sample_photo(capture.photos[k].to(points), pixel)
        w = rows_weight * torch.isfinite(measured).all(-1, keepdim=True)
        measured = torch.nan_to_num(measured)
        reference = rows_predicted
        if compare == "patch":
            measured, w = _over_patch_mean(measured, w, points_per)
            reference = torch.ones_like(measured)
        for slot, value in enumerate((measured * measured, measured * reference, reference * reference)):
            flat = torch.zeros(count * points_per, channels, dtype=vertices.dtype, device=vertices.device)
            flat.index_add_(0, slot_index, w * value)
            totals[slot, :, step] = flat.view(count, points_per, channels)
    energy, cross, model = totals
    residual = (energy - cross.square() / model.clamp_min(1e-30)).sum((-2, -1))     # (P, T)
    scale = (energy - 2 * cross + model) if compare == "patch" else energy          # contrast or energy
    cost = residual / scale.sum((-2, -1)).clamp_min(1e-30)
    return cost.masked_fill(excluded, math.inf)


def _over_patch_mean(measured: Tensor, weight: Tensor, points_per: int) -> Tuple[Tensor, Tensor]:
    """Samples ``(N Q, C)`` (rows of Q patch points) over their row's weighted patch mean per
    channel, and the weights ``(N Q, 1)`` (0 for rows whose patch mean is not positive)."""
    channels = measured.shape[-1]
    values, weights = measured.view(-1, points_per, channels), weight.view(-1, points_per, 1)
    mean = (weights * values).sum(1, keepdim=True) / weights.sum(1, keepdim=True).clamp_min(1e-30)
    positive = (mean > 0).all(-1, keepdim=True)
    normalised = values / mean.clamp_min(1e-30)
    return normalised.reshape(-1, channels), (weights * positive).reshape(-1, 1)


def best_offsets(costs: Tensor, offsets: Tensor, min_gain: float = 0.0) -> Tuple[Tensor, Tensor]:
    """Per vertex the offset of least cost (a parabola through its neighbours refines it) and
    the relative gain ``(cost(0) - cost(best)) / cost(0)`` (the parabola's minimum as
    cost(best)); vertices whose gain is at most ``min_gain`` keep 0. ``costs`` ``(P, T)``, ``offsets`` ``(T,)`` uniform, containing 0."""
    zero = int(torch.argmin(offsets.abs()))
    best_cost, best = costs.min(-1)
    steps = offsets.shape[0]
    low = costs.gather(1, (best - 1).clamp_min(0).unsqueeze(-1))[:, 0]
    high = costs.gather(1, (best + 1).clamp_max(steps - 1).unsqueeze(-1))[:, 0]
    curvature = low + high - 2 * best_cost
    inner = (best > 0) & (best < steps - 1) & torch.isfinite(low) & torch.isfinite(high) & (curvature > 1e-12)
    shift = torch.where(inner, 0.5 * (low - high) / curvature.clamp_min(1e-12), torch.zeros_like(best_cost))
    step = (offsets[-1] - offsets[0]) / max(1, steps - 1)
    shift = shift.clamp(-0.5, 0.5)
    offset = offsets[best] + shift * step
    lowest = torch.where(inner, best_cost - 0.5 * curvature * shift.square(), best_cost).clamp_min(0.0)   # the parabola's minimum
    reference = costs[:, zero]
    gain = (reference - lowest) / reference.clamp_min(1e-30)
    keep = gain > min_gain
    return torch.where(keep, offset, torch.zeros_like(offset)), torch.where(keep, gain, torch.zeros_like(gain))
