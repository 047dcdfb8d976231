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
from dataclasses import dataclass
from typing import Dict, Tuple

import torch
from torch import Tensor

from svflash.types import Capture, Observations

__all__ = ["patch_offsets", "rank_within_groups", "smooth_offsets", "ring_average", "aggregate_costs", "outside_masks",
           "ComparedRows", "compared_rows", "photometric_costs", "candidate_costs", "best_offsets"]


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


def smooth_offsets(offset: Tensor, weight: Tensor, edges: Tensor, rounds: int) -> Tensor:
    """``(P,)`` offsets after ``rounds`` of a weighted mean over each vertex and its 1-ring.

    Each vertex's offset along its normal is chosen on its own, so neighbours can disagree
    by a search step and crumple the surface (folds that shade and shadow wrongly); the mean,
    weighted by ``weight`` ``(P,)`` (how much a vertex's photos agree, > 0), keeps the well-
    supported offsets and pulls the weak ones to their neighbours'. ``edges`` ``(E, 2)``.
    """
    return ring_average(offset.unsqueeze(-1), weight, edges, rounds)[:, 0]


def ring_average(values: Tensor, weight: Tensor, edges: Tensor, rounds: int) -> Tensor:
    """``(P, D)`` ``values`` after ``rounds`` of a ``weight``-ed ``(P,)`` mean over each vertex
    and its 1-ring (``edges`` ``(E, 2)``)."""
    from svflash.geometry.mesh import neighbour_mean

    for _ in range(int(rounds)):
        mean, mass = neighbour_mean(values, edges, weight)
        values = (weight.unsqueeze(-1) * values + mass.unsqueeze(-1) * mean) / (weight + mass).clamp_min(1e-300) \
            .unsqueeze(-1)
    return values


def aggregate_costs(costs: Tensor, edges: Tensor, rounds: int) -> Tensor:
    """``(P, T)`` cost curves after ``rounds`` of a mean over each vertex and its 1-ring.

    One vertex's patch is a few pixels wide, so its cost curve ``costs`` ``(P, T)`` (the same
    candidate offsets for every vertex) is noisy: at the true surface its own minimum lies
    a pixel or two off. Neighbours lie on nearly the same surface, so summing their curves
    (cost aggregation, as in stereo matching) keeps the common minimum and averages the
    noise. A candidate that is +inf for a vertex (outside the hull) stays +inf for it and
    adds nothing to its neighbours'. ``edges`` ``(E, 2)``.
    """
    allowed = torch.isfinite(costs)
    total = torch.where(allowed, costs, torch.zeros_like(costs))
    support = allowed.to(costs.dtype)
    ones = torch.ones(costs.shape[0], dtype=costs.dtype, device=costs.device)
    both = ring_average(torch.cat([total, support], dim=-1), ones, edges, rounds)    # (P, 2T): one ring sum a round
    total, support = both.split(costs.shape[1], dim=-1)
    mean = total / support.clamp_min(1e-30)
    return torch.where(allowed, mean, torch.full_like(mean, math.inf))


def outside_masks(capture: Capture, points: Tensor, margin: float = 1) -> Tensor:
    """``(N,)`` bool: points outside the visual hull of ``capture``'s masks
    (:func:`svflash.geometry.silhouette.points_outside_masks`)."""
    from svflash.geometry.silhouette import points_outside_masks

    return points_outside_masks(points, capture.masks, capture.cameras.intrinsics, capture.cameras.world_to_camera,
                                margin)


@dataclass(frozen=True)
class ComparedRows:
    """The (vertex, photo) rows a photo-consistency search compares, prepared once per mesh.

    ``vertex`` ``(N,)`` long; ``weight`` ``(N,)`` the rows' weights; ``predicted`` ``(N, C)`` the
    model's radiance for each row; ``by_photo`` maps each photo index to the positions of its
    rows in ``vertex`` (``(N_k,)`` long).
    """
    vertex: Tensor
    weight: Tensor
    predicted: Tensor
    by_photo: Dict[int, Tensor]


def compared_rows(observations: Observations, count: int, shading_normals: Tensor, basis: Tensor, weights: Tensor,
                  row_weight: Tensor, brdf_kwargs=None, max_photos: int = 0,
                  max_specular: float = 1.0) -> ComparedRows:
    """The rows of ``observations`` a search over ``count`` vertices compares (see
    :func:`photometric_costs` for ``max_photos`` and ``max_specular``), with the model's
    prediction for each. They depend on the mesh's observations and the model only, not on
    the candidate positions, so a coarse-to-fine search prepares them once."""
    from svflash.brdf import shade

    brdf_kwargs = brdf_kwargs or {}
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
    vertex, photo = vertex[used], photo[used]
    order = torch.argsort(photo, stable=True)
    sizes = torch.bincount(photo, minlength=1).tolist()
    by_photo, start = {}, 0
    for k, size in enumerate(sizes):
        if size:
            by_photo[k] = order[start:start + size]
        start += size
    return ComparedRows(vertex=vertex, weight=row_weight[used], predicted=predicted[used], by_photo=by_photo)


def photometric_costs(capture: Capture, observations: Observations, vertices: Tensor, normals: Tensor,
                      shading_normals: Tensor, basis: Tensor, weights: Tensor, row_weight: Tensor,
                      offsets: Tensor, patch: int = 3, spacing: float = 0.0, brdf_kwargs=None,
                      max_photos: int = 0, within_hull: bool = False, max_specular: float = 1.0,
                      compare: str = "model", hull_margin: float = 1) -> Tensor:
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
    Vertices without rows get cost 0 for every offset. The same as :func:`compared_rows`
    followed by :func:`candidate_costs`.
    """
    rows = compared_rows(observations, vertices.shape[0], shading_normals, basis, weights, row_weight, brdf_kwargs,
                         max_photos, max_specular)
    return candidate_costs(capture, rows, vertices, normals, offsets, patch, spacing, within_hull, compare,
                           hull_margin)


def candidate_costs(capture: Capture, rows: ComparedRows, vertices: Tensor, normals: Tensor, offsets: Tensor,
                    patch: int = 3, spacing: float = 0.0, within_hull: bool = False, compare: str = "model",
                    hull_margin: float = 1) -> Tensor:
    """``(P, T)`` cost of each of ``offsets`` ``(T,)`` along ``normals`` ``(P, 3)`` from
    ``vertices`` ``(P, 3)``, over the prepared ``rows`` (:func:`photometric_costs` has the
    arguments). Each photo is converted and its rows' patch points projected once for all
    candidates."""
    from svflash.render.observe import project_points, sample_in_frame

    count, steps = vertices.shape[0], offsets.shape[0]
    points_per = patch * patch
    shape = patch_offsets(normals, patch, spacing)                                    # (P, Q, 3)
    channels = capture.photos.shape[1]
    dtype, device = vertices.dtype, vertices.device
    candidates = vertices.unsqueeze(0) + offsets.view(-1, 1, 1) * normals.unsqueeze(0)           # (T, P, 3)
    excluded = torch.zeros(count, steps, dtype=torch.bool, device=device)
    if within_hull:                                   # every candidate at once: one projection per photo
        excluded = outside_masks(capture, candidates.reshape(-1, 3), hull_margin).view(steps, count).T
        excluded &= (offsets != 0).unsqueeze(0)
    totals = torch.zeros(steps, count * points_per, 3 * channels, dtype=dtype, device=device)
    for k, mine in rows.by_photo.items():
        vertex = rows.vertex[mine]                                                       # (m,)
        points = (candidates[:, vertex].unsqueeze(2) + shape[vertex].unsqueeze(0)).reshape(-1, 3)   # (T m Q, 3)
        pixel, _ = project_points(points, capture.cameras.intrinsics[k].to(points),
                                  capture.cameras.world_to_camera[k].to(points))
        measured = sample_in_frame(capture.photos[k].to(dtype), pixel).view(steps, -1, channels)    # (T, m Q, C)
        weight = rows.weight[mine].repeat_interleave(points_per).view(1, -1, 1).to(dtype)
        weight = weight * torch.isfinite(measured).all(-1, keepdim=True)
        measured = torch.nan_to_num(measured)
        reference = rows.predicted[mine].repeat_interleave(points_per, 0).unsqueeze(0).expand_as(measured)
        if compare == "patch":
            flat, flat_weight = _over_patch_mean(measured.reshape(-1, channels), weight.expand(steps, -1, 1)
                                                 .reshape(-1, 1), points_per)
            measured, weight = flat.view(steps, -1, channels), flat_weight.view(steps, -1, 1)
            reference = torch.ones_like(measured)
        products = torch.cat([measured * measured, measured * reference, reference * reference], dim=-1)
        slot = vertex.repeat_interleave(points_per) * points_per + torch.arange(points_per, device=device).repeat(
            len(vertex))
        totals.index_add_(1, slot, weight * products)
    totals = totals.view(steps, count, points_per, 3, channels).permute(3, 1, 0, 2, 4)   # (3, P, T, Q, C)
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
    cost(best)); vertices whose gain is at most ``min_gain`` keep 0. ``costs`` ``(P, T)``,
    ``offsets`` ``(T,)`` uniform, containing 0."""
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
    # the parabola's minimum
    lowest = torch.where(inner, best_cost - 0.5 * curvature * shift.square(), best_cost).clamp_min(0.0)
    reference = costs[:, zero]
    gain = (reference - lowest) / reference.clamp_min(1e-30)
    keep = gain > min_gain
    return torch.where(keep, offset, torch.zeros_like(offset)), torch.where(keep, gain, torch.zeros_like(gain))
