"""The reflectance sub-problems of METHOD.md "Solving" steps 1-4, as pure functions.

With observations of vertex p in photo k (radiance L, flash irradiance E/d², light i,
view o) and the shading normal n:

- reflectance target r = L / (E/d²) / (n·i), the BRDF value the photo implies;
- row weight ω = v · cos θi · sin θh (v: visibility × the sample's confidence);
- step 1: initial weights by K-means in CIELAB of each vertex's median-brightness colour;
- step 2: basis BRDFs given weights, one QP per colour channel over all observations;
- step 3: weights given the basis, a simplex QP per vertex (one weight per basis shared
  by the channels);
- step 4: shading normals given basis and weights, a per-vertex weighted least squares on
  the radiance (Levenberg-Marquardt on two tangent-plane parameters).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional, Tuple

import torch
from torch import Tensor

from svflash.brdf import (
    BrdfModel,
    DesignRows,
    apply_design,
    cutoff_index,
    design_rows,
    diffuse_factor,
    half_vector_angles,
    interpolation_indices,
    retro_terms,
)
from svflash.brdf.cook_torrance import HalfVectorAngles, schlick_fresnel, specular_geometry_factor
from svflash.geometry.mesh import safe_normalize
from svflash.types import Observations

__all__ = ["ReflectanceRows", "reflectance_rows", "row_weights", "median_brightness_colours",
           "brightness_quantile_colours", "kmeans_weights", "unit_diffuse_bases", "fit_basis", "fit_weights",
           "fit_normals", "tangent_frames", "RadianceResidual"]


@dataclass(frozen=True)
class ReflectanceRows:
    """Per-observation quantities for a given set of shading normals.

    Attributes:
        design: the sparse Cook-Torrance rows (``svflash.brdf.DesignRows``), fields ``(N,)``.
        target: ``(N, C)`` reflectance target r = L / (E/d²) / (n·i) (0 where n·i <= 0).
        weight: ``(N,)`` row weight ω.
        cos_light: ``(N,)`` n·i with the shading normal.
    """
    design: DesignRows
    target: Tensor
    weight: Tensor
    cos_light: Tensor


def row_weights(cos_light: Tensor, theta_h: Tensor, confidence: Tensor, scheme: str = "cos_sin",
                min_sin_half: float = 0.0) -> Tensor:
    """``(N,)`` row weights: ``cos_sin`` = v·cos θi·max(sin θh, min_sin_half) (the paper's),
    ``cos`` = v·cos θi, ``uniform`` = v; v is the confidence, 0 where n·i <= 0."""
    front = cos_light.clamp_min(0.0)
    visible = confidence * (front > 0).to(confidence.dtype)
    if scheme == "uniform":
        return visible
    if scheme == "cos":
        return visible * front
    if scheme == "cos_sin":
        return visible * front * torch.sin(theta_h).clamp_min(min_sin_half)
    raise ValueError(f"row weighting {scheme!r} is not one of cos_sin, cos, uniform")


def reflectance_rows(observations: Observations, normals: Tensor, options: BrdfModel,
                     scheme: str = "cos_sin", min_sin_half: float = 0.0) -> ReflectanceRows:
    """Design rows, targets and weights of every observation for shading ``normals`` ``(P, 3)``."""
    normal = normals[observations.vertex]
    angles = half_vector_angles(observations.light, observations.view, normal)
    rows = design_rows(observations.light, observations.view, normal, num_bins=options.num_bins,
                       **options.brdf_kwargs())
    cos_light = angles.cos_light
    scale = (observations.irradiance * cos_light.clamp_min(1e-6).unsqueeze(-1))
    target = torch.where((cos_light > 0).unsqueeze(-1), observations.radiance / scale, torch.zeros_like(scale))
    weight = row_weights(cos_light, angles.theta_h, observations.confidence, scheme, min_sin_half)
    return ReflectanceRows(rows, target, weight, cos_light)


def median_brightness_colours(vertex: Tensor, colour: Tensor, weight: Tensor,
                              num_vertices: int) -> tuple[Tensor, Tensor]:
    """Each vertex's colour at the median brightness of its usable observations.

    Args:
        vertex: ``(N,)`` long; colour: ``(N, C)``; weight: ``(N,)`` (rows with 0 are ignored).
    Returns:
        colours ``(P, C)`` and ``(P,)`` bool: the vertex had a usable observation.
    """
    return brightness_quantile_colours(vertex, colour, weight, num_vertices, 0.5)


def brightness_quantile_colours(vertex: Tensor, colour: Tensor, weight: Tensor, num_vertices: int,
                                quantile: float) -> tuple[Tensor, Tensor]:
    """Each vertex's colour at the ``quantile`` (in [0, 1]) of the brightness of its usable
    observations (the observation of rank ``floor(quantile * count)``, clamped); arguments and
    returns as :func:`median_brightness_colours`."""
    usable = weight > 0
    vertex, colour = vertex[usable], colour[usable]
    brightness = colour.mean(-1)
    # sort by vertex, then brightness: one stable sort on brightness, then a stable one on vertex
    order = torch.argsort(brightness, stable=True)
    order = order[torch.argsort(vertex[order], stable=True)]
    counts = torch.bincount(vertex, minlength=num_vertices)
    starts = torch.cumsum(counts, 0) - counts
    has = counts > 0
    rank = torch.minimum((counts.to(torch.float64) * quantile).floor().long(), (counts - 1).clamp_min(0))
    row = order[(starts + rank)[has]]
    colours = colour.new_zeros(num_vertices, colour.shape[-1])
    colours[has] = colour[row]
    return colours, has


def _one_hot_clusters(features: Tensor, has_feature: Tensor, num_basis: int, seed: int) -> Tensor:
    """``(P, B)`` one-hot weights of K-means (scipy, k-means++) clusters of ``features``
    ``(P, F)`` where ``has_feature`` ``(P,)``; uniform weights elsewhere."""
    import numpy as np
    from scipy.cluster.vq import kmeans2

    count = features.shape[0]
    weights = features.new_full((count, num_basis), 1.0 / num_basis)
    known = features[has_feature].double().cpu().numpy()
    if known.shape[0] == 0:
        return weights
    if num_basis == 1:
        return features.new_ones(count, 1)
    clusters = min(num_basis, len(np.unique(known.round(6), axis=0)))
    if clusters > 1:
        _, labels = kmeans2(known, clusters, seed=seed, minit="++", missing="raise")
    else:
        labels = np.zeros(len(known), dtype=np.int64)
    one_hot = torch.zeros(known.shape[0], num_basis, dtype=features.dtype, device=features.device)
    one_hot[torch.arange(known.shape[0]), torch.as_tensor(labels, device=features.device)] = 1.0
    weights[has_feature] = one_hot
    return weights


def kmeans_weights(colours: Tensor, has_colour: Tensor, num_basis: int, seed: int = 0) -> Tensor:
    """``(P, B)`` one-hot weights from K-means (scipy) of the colours in CIELAB (kornia).

    Colours are linear RGB ``(P, 3)``, scaled by their 99th percentile and clipped to [0, 1]
    before the sRGB encoding that CIELAB expects. Vertices without a colour get uniform weights.
    """
    import kornia

    known = colours[has_colour]
    lab = colours.new_zeros(colours.shape[0], 3)
    if known.shape[0]:
        scale = torch.quantile(known.max(-1).values.float(), 0.99).clamp_min(1e-12).to(known.dtype)
        srgb = kornia.color.linear_rgb_to_rgb((known / scale).clamp(0, 1).T.reshape(3, 1, -1).float())
        lab[has_colour] = kornia.color.rgb_to_lab(srgb).reshape(3, -1).T.to(colours.dtype)
    return _one_hot_clusters(lab, has_colour, num_basis, seed)


def unit_diffuse_bases(channels: int, num_bins: int, dtype=torch.float64, device=None) -> Tensor:
    """``(C, C, M + 1)``: basis c is a Lambertian reflector of albedo 1 in channel c alone (its
    weight at a vertex is that vertex's diffuse albedo in channel c)."""
    bases = torch.zeros(channels, channels, num_bins + 1, dtype=dtype, device=device)
    bases[torch.arange(channels), torch.arange(channels), 0] = 1.0
    return bases


def _basis_columns(design: DesignRows, weights_of_rows: Tensor, num_bins: int,
                   diffuse: bool = True) -> tuple[Tensor, Tensor]:
    """Sparse rows of the basis QP: ``(N, 3B)`` column indices and values (``diffuse=False``:
    the diffuse columns are zero, so the ridge holds every ρd at 0)."""
    count, num_basis = weights_of_rows.shape
    offsets = torch.arange(num_basis, device=weights_of_rows.device) * (num_bins + 1)
    low = design.index_low.unsqueeze(-1)
    columns = torch.stack([offsets.expand(count, -1), offsets + 1 + low, offsets + 2 + low], dim=-1)
    diffuse_values = design.diffuse.unsqueeze(-1) * weights_of_rows * (1.0 if diffuse else 0.0)
    values = torch.stack([diffuse_values, design.weight_low.unsqueeze(-1) * weights_of_rows,
                          design.weight_high.unsqueeze(-1) * weights_of_rows], dim=-1)
    return columns.reshape(count, -1), values.reshape(count, -1)


def fit_basis(rows: ReflectanceRows, vertex: Tensor, weights: Tensor, options: BrdfModel,
              initial: Optional[Tensor] = None, tol: float = 1e-9, max_iter: int = 20000, ridge: float = 1e-8,
              fixed: Optional[Tensor] = None, fitted_diffuse: bool = True, proximal: float = 0.0):
    """Step 2: the basis BRDFs ``(B, C, M + 1)`` given per-vertex ``weights`` ``(P, B)``.

    ``ridge`` (relative to the mean diagonal of each channel's Gram matrix) adds
    ``ridge · mean(diag) · ||f||²``: a minimum-norm tie-break for coefficients the data do not
    determine (NDF bins no observation reaches, e.g. θh below the smallest observed
    half-angle, which would otherwise take any value the monotonicity allows); at 1e-8 it
    changes observed coefficients by far less than the noise. Not a smoothness term.

    ``fixed``: optional ``(F, C, M + 1)`` bases kept as they are (the last F of the result;
    their weights are the last F columns of ``weights``): their part of each observation is
    subtracted from the target and only the first ``B - F`` bases are fitted (``initial``, if
    given, holds all B). ``fitted_diffuse=False``: the fitted bases have ρd = 0.
    ``proximal`` > 0 (with ``initial``): adds ``proximal · mean(diag) · ||f − f_initial||²``, a
    trust region that holds the coefficients few observations reach (a bin seen only near
    the mirror direction of one vertex, which would otherwise jump to whatever that sample
    asks) near their previous values while well-observed ones move freely.
    Returns the basis and the solver's ``QuadraticProgramResult`` (one problem per channel).
    """
    from svflash.solvers import accumulate_normal_equations, basis_least_squares

    target = rows.target
    if fixed is not None and fixed.shape[0]:
        count = fixed.shape[0]
        known = torch.einsum("nfc,nf->nc", apply_design(rows.design, fixed.to(target)), weights[vertex, -count:])
        target = target - known
        weights = weights[:, :-count]
        initial = None if initial is None else initial[:-count]
    num_basis, bins = weights.shape[1], options.num_bins
    columns, values = _basis_columns(rows.design, weights[vertex], bins, fitted_diffuse)
    size = num_basis * (bins + 1)
    equations = accumulate_normal_equations(columns, values, target, rows.weight, size)
    gram = equations.channel_gram()
    scale = gram.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)
    gram = gram + ridge * scale.view(-1, 1, 1) * torch.eye(size, dtype=gram.dtype, device=gram.device)
    start = None if initial is None else initial.permute(1, 0, 2).reshape(initial.shape[1], -1).to(torch.float64)
    rhs = equations.rhs
    if proximal > 0 and start is not None:
        gram = gram + proximal * scale.view(-1, 1, 1) * torch.eye(size, dtype=gram.dtype, device=gram.device)
        rhs = rhs + proximal * scale.view(-1, 1) * start
    result = basis_least_squares(gram, rhs, cutoff_index(bins, options.cutoff),
                                 num_bases=num_basis, constant=equations.constant, initial=start, tol=tol,
                                 max_iter=max_iter)
    channels = rows.target.shape[1]
    basis = result.solution.reshape(channels, num_basis, bins + 1).permute(1, 0, 2).contiguous()
    if not fitted_diffuse:
        basis[:, :, 0] = 0.0
    if fixed is not None and fixed.shape[0]:
        basis = torch.cat([basis, fixed.to(basis)])
    return basis.to(rows.target.dtype), result


def _weights_problem(rows: ReflectanceRows, vertex: Tensor, basis: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The packed rows of the per-vertex weights problems: design ``(N C, B)``, target and
    row weight ``(N C,)`` and the vertex of each row (float64; a row per observation and channel)."""
    values = apply_design(rows.design, basis)  # (N, B, C)
    count, num_basis, channels = values.shape
    design = values.permute(0, 2, 1).reshape(count * channels, num_basis).to(torch.float64)
    target = rows.target.reshape(count * channels).to(torch.float64)
    weight = rows.weight.repeat_interleave(channels).to(torch.float64)
    return design, target, weight, vertex.repeat_interleave(channels)


def fit_weights(rows: ReflectanceRows, vertex: Tensor, basis: Tensor, num_vertices: int,
                initial: Optional[Tensor] = None, method: str = "active_set", tol: float = 1e-10,
                max_iter: int = 3000, diffuse_bases: int = 0, groups: Optional[Tensor] = None,
                prior_strength: float = 0.0, rounds: int = 2):
    """Step 3: per-vertex weights ``(P, B)`` given the basis (channels share a weight).

    ``diffuse_bases`` = 0 (the paper's model): the weights lie on the simplex
    (``svflash.solvers.simplex_quadratic_program`` with ``method``, ``tol``, ``max_iter``).
    ``diffuse_bases`` = D > 0 (``brdf=free_diffuse``): the first B - D weights (the lobes')
    lie on the simplex and the last D (the albedo on the unit diffuse bases) are
    non-negative (``svflash.solvers.partial_simplex_quadratic_program``, exact).

    A vertex seen only far from its highlights' peak says little about which lobe it has:
    its tail samples are explained about as well by a sharper lobe and a brighter albedo.
    With ``groups`` ``(P,)`` (long, e.g. clusters of similar albedo) and ``prior_strength``
    > 0, each of ``rounds`` solves adds ``prior_strength · d̃ · ||w_p − w̄_g(p)||²`` over the
    lobe weights, w̄_g the mean lobe weights of group g in the previous round (the first
    round's: ``initial``'s, or an unregularised solve's), each vertex counted by ``d_p``, the
    mean diagonal of its Gram matrix over the lobe weights, and ``d̃`` the median of ``d_p``:
    a vertex that saw its highlight near the peak (large ``d_p``) keeps what its data say,
    one that saw only tails takes the lobes of the vertices like it that did.

    Returns the weights and the solver result (``no_data`` flags vertices without rows; they
    get the uniform point, and 0 albedo).
    """
    from svflash.solvers import partial_simplex_quadratic_program, ragged_normal_equations, ragged_simplex_least_squares

    design, target, weight, group = _weights_problem(rows, vertex, basis)
    num_basis = design.shape[1]
    start = None if initial is None else initial.to(torch.float64)
    if diffuse_bases == 0:
        result = ragged_simplex_least_squares(design, target, weight, group, num_vertices, initial=start,
                                              method=method, tol=tol, max_iter=max_iter)
        return result.solution.to(basis.dtype), result
    lobes = num_basis - diffuse_bases
    gram, linear, constant, _ = ragged_normal_equations(design, target, weight, group, num_vertices)
    use_prior = groups is not None and prior_strength > 0
    result = None if use_prior and start is not None else \
        partial_simplex_quadratic_program(gram, linear, lobes, constant, initial=start)
    if use_prior:
        evidence = gram.diagonal(dim1=-2, dim2=-1)[:, :lobes].mean(-1)                 # (P,) d_p
        scale = (prior_strength * evidence[evidence > 0].median() if bool((evidence > 0).any())
                 else evidence.new_zeros(()))
        penalty = torch.diag_embed(torch.cat([scale.expand(num_vertices, lobes),
                                              torch.zeros_like(linear[:, lobes:])], -1))
        solution = start if result is None else result.solution
        groups = groups.to(gram.device)
        size = int(groups.max()) + 1
        for _ in range(max(1, rounds)):
            mass = torch.zeros(size, dtype=gram.dtype, device=gram.device).index_add_(0, groups, evidence)
            sums = torch.zeros(size, lobes, dtype=gram.dtype, device=gram.device).index_add_(
                0, groups, solution[:, :lobes] * evidence.unsqueeze(-1))
            means = torch.where(mass.unsqueeze(-1) > 0, sums / mass.clamp_min(1e-300).unsqueeze(-1),
                                torch.full_like(sums, 1.0 / lobes))
            pulled = torch.cat([linear[:, :lobes] + scale * means[groups], linear[:, lobes:]], -1)
            result = partial_simplex_quadratic_program(gram + penalty, pulled, lobes, constant, initial=solution)
            solution = result.solution
    uniform = torch.cat([torch.full_like(result.solution[:, :lobes], 1.0 / lobes),
                         torch.zeros_like(result.solution[:, lobes:])], dim=-1)
    result.solution = torch.where(result.no_data.unsqueeze(-1), uniform, result.solution)
    return result.solution.to(basis.dtype), result


def fit_diffuse_shape(observations: Observations, normals: Tensor, basis: Tensor, weights: Tensor,
                      options: BrdfModel, scheme: str = "cos_sin", min_sin_half: float = 0.0) -> Tuple[float, float]:
    """``(a, b)`` of the diffuse term's angular shape (``svflash.brdf.diffuse_factor``) that best
    fits the observations with the basis and weights fixed: a weighted linear least squares in
    the two unknowns, since the diffuse part of an observation is ``d (1 + a s1 + b s2)`` with
    ``d`` its Lambertian value, ``s1 = F_L + F_V`` and ``s2 = F_L F_V``. The result keeps the
    factor positive at every angle (it is scaled back toward 0 if needed)."""
    lambertian = dataclasses.replace(options, retro=(0.0, 0.0))
    rows = reflectance_rows(observations, normals, lambertian, scheme, min_sin_half)
    values = apply_design(rows.design, basis) * weights[observations.vertex].unsqueeze(-1)   # (N, B, C)
    diffuse = (rows.design.diffuse.unsqueeze(-1) * weights[observations.vertex] @ basis[:, :, 0])   # (N, C)
    other = values.sum(1) - diffuse
    cos_view = (normals[observations.vertex] * observations.view).sum(-1)
    first, second = retro_terms(rows.cos_light, cos_view)
    features = torch.stack([diffuse * first.unsqueeze(-1), diffuse * second.unsqueeze(-1)], dim=-1)   # (N, C, 2)
    residual = rows.target - other - diffuse
    weight = rows.weight.unsqueeze(-1).unsqueeze(-1)
    gram = (features.unsqueeze(-1) * features.unsqueeze(-2) * weight.unsqueeze(-1)).sum((0, 1)).double()
    rhs = (features * (residual.unsqueeze(-1) * weight)).sum((0, 1)).double()
    if float(gram.diagonal().min()) <= 0:
        return 0.0, 0.0
    a, b = torch.linalg.solve(gram + 1e-12 * gram.diagonal().mean() * torch.eye(2, dtype=gram.dtype), rhs).tolist()
    grid = torch.linspace(0, 1, 101, dtype=torch.float64)
    for _ in range(40):   # keep 1 + a (x + y) + b x y > 0 for x, y in [0, 1]
        x, y = grid.view(-1, 1), grid.view(1, -1)
        if float((1 + a * (x + y) + b * x * y).min()) > 0.05:
            break
        a, b = 0.8 * a, 0.8 * b
    return float(a), float(b)


def tangent_frames(normals: Tensor) -> tuple[Tensor, Tensor]:
    """Two unit tangents ``(P, 3)`` orthogonal to each unit normal and to each other."""
    helper = torch.where((normals[:, 0].abs() < 0.9).unsqueeze(-1),
                         normals.new_tensor([1.0, 0.0, 0.0]).expand_as(normals),
                         normals.new_tensor([0.0, 1.0, 0.0]).expand_as(normals))
    first = safe_normalize(torch.linalg.cross(normals, helper, dim=-1))
    second = torch.linalg.cross(normals, first, dim=-1)
    return first, second


def _per_vertex_sum(values: Tensor, vertex: Tensor, num_vertices: int) -> Tensor:
    out = values.new_zeros((num_vertices,) + values.shape[1:])
    return out.index_add_(0, vertex, values)


def blended_tables(basis: Tensor, weights: Tensor) -> Tensor:
    """``(P, C, M + 1)`` each vertex's blended coefficient table Σ_b w_pb f_b."""
    return torch.einsum("pb,bcm->pcm", weights, basis)


def evaluate_blended(tables: Tensor, vertex: Tensor, light: Tensor, view: Tensor, normal: Tensor,
                     options: BrdfModel) -> Tensor:
    """``(N, C)`` BRDF values of rows whose vertex has the blended table ``tables[vertex]``
    (the same value as ``evaluate_brdf`` with the vertex's weights, without the B factor)."""
    rows = design_rows(light, view, normal, num_bins=tables.shape[-1] - 1, **options.brdf_kwargs())
    _, channels, width = tables.shape
    flat = tables.reshape(-1)
    base = (vertex.unsqueeze(-1) * channels + torch.arange(channels, device=vertex.device)) * width  # (N, C)
    low_column = (1 + rows.index_low).unsqueeze(-1)
    return rows.diffuse.unsqueeze(-1) * flat[base] + rows.weight_low.unsqueeze(-1) * flat[base + low_column] + \
        rows.weight_high.unsqueeze(-1) * flat[base + low_column + 1]


class RadianceResidual:
    """Weighted radiance residuals ``(N, C)`` of fixed rows as a function of per-vertex normals.

    ``r_k = √ω_k (f(i_k, o_k; n_p)·max(n_p·i_k, 0) − L_k/(E_k/d_k²))`` with the blended BRDF
    of vertex p = vertex[k]. Everything that does not depend on n (half vectors, o·h, the
    Fresnel factor, the diffuse part of the table) is computed once, directions are stored
    as ``(3, N)`` so dot products are three contiguous multiply-adds, and θh is evaluated as
    ``2·atan2(|n − h|, |n + h|)`` (exact for unit vectors, accurate near 0). It gives the same
    values as :func:`evaluate_blended` (tested), several times faster: the normals fit
    evaluates it three times per iteration.
    """

    def __init__(self, tables: Tensor, vertex: Tensor, light: Tensor, view: Tensor, measured: Tensor,
                 root_weight: Tensor, options: BrdfModel):
        """``tables`` ``(P, C, M + 1)``; ``vertex`` ``(N,)``; ``light``, ``view`` ``(N, 3)`` unit;
        ``measured`` ``(N, C)`` radiance over irradiance; ``root_weight`` ``(N, 1)``."""
        count, channels, width = tables.shape
        self.vertex, self.measured, self.root_weight = vertex, measured, root_weight
        self.num_bins, self.cutoff = width - 1, options.cutoff
        self.light, self.view = light.T.contiguous(), view.T.contiguous()
        self.half = safe_normalize(light + view).T.contiguous()
        self.cos_diff = (view.T * self.half).sum(0).clamp_min(1e-7)
        self.fresnel = schlick_fresnel(self.cos_diff, options.ior) if options.fresnel == "schlick" else None
        self.diffuse = tables[vertex, :, 0] / math.pi
        self.retro = tuple(options.retro)
        self.table_rows = tables[:, :, 1:].permute(0, 2, 1).reshape(count * self.num_bins, channels).contiguous()
        self.offset = vertex * self.num_bins

    @staticmethod
    def _dot(a: Tensor, b: Tensor) -> Tensor:
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    def __call__(self, normals: Tensor) -> Tensor:
        """``normals`` ``(P, 3)`` unit -> residuals ``(N, C)``."""
        normal = normals.T.contiguous().index_select(1, self.vertex)
        cos_light, cos_view = self._dot(normal, self.light), self._dot(normal, self.view)
        cos_half = self._dot(normal, self.half)
        theta_h = 2.0 * torch.atan2(((normal - self.half) ** 2).sum(0).sqrt(),
                                    ((normal + self.half) ** 2).sum(0).sqrt())
        valid = (cos_light > 0) & (cos_view > 0)
        low, frac = interpolation_indices(theta_h, self.num_bins)
        factor = specular_geometry_factor(HalfVectorAngles(cos_light, cos_view, cos_half, self.cos_diff, theta_h))
        if self.fresnel is not None:
            factor = factor * self.fresnel
        factor = torch.where(valid & (theta_h <= self.cutoff), factor, torch.zeros_like(factor))
        index = self.offset + low
        specular = (1.0 - frac).unsqueeze(-1) * self.table_rows.index_select(0, index) + \
            frac.unsqueeze(-1) * self.table_rows.index_select(0, index + 1)
        diffuse = self.diffuse * diffuse_factor(cos_light, cos_view, self.retro).unsqueeze(-1)
        value = torch.where(valid.unsqueeze(-1), diffuse, torch.zeros_like(diffuse)) + \
            factor.unsqueeze(-1) * specular
        return (value * cos_light.clamp_min(0.0).unsqueeze(-1) - self.measured) * self.root_weight


def fit_normals(observations: Observations, start: Tensor, basis: Tensor, weights: Tensor, options: BrdfModel,
                scheme: str = "cos_sin", min_sin_half: float = 0.0, min_observations: int = 5,
                max_angle_degrees: float = 75.0, iterations: int = 20,
                relative_tol: float = 1e-6, step: float = 1e-3) -> tuple[Tensor, dict]:
    """Step 4: shading normals ``(P, 3)`` by per-vertex weighted least squares on the radiance.

    Minimises Σ_k ω_k ‖f(i, o; n)·(n·i) − L/(E/d²)‖² per vertex over unit n, starting from
    ``start`` (the geometric normals), with ω from the start normal, by batched
    Levenberg-Marquardt in two tangent-plane parameters (n = normalize(n0 + a t1 + b t2));
    the Jacobian by forward differences of ``step`` (radians, about). Only rows with ω > 0
    are evaluated. Vertices with fewer than ``min_observations`` usable rows keep their start
    normal. Stops after ``iterations`` steps or when a step lowers the total cost by less than
    ``relative_tol`` (relative). Returns the normals and facts for the log.
    """
    count = start.shape[0]
    rows = reflectance_rows(observations, start, options, scheme, min_sin_half)
    used = rows.weight > 0
    vertex = observations.vertex[used]
    light, view = observations.light[used], observations.view[used]
    root_weight = rows.weight[used].sqrt().unsqueeze(-1)
    measured = observations.radiance[used] / observations.irradiance[used].clamp_min(1e-30)
    usable_rows = _per_vertex_sum(torch.ones_like(vertex, dtype=start.dtype), vertex, count)
    active = usable_rows >= min_observations
    first, second = tangent_frames(start)
    radiance_residual = RadianceResidual(blended_tables(basis, weights), vertex, light, view, measured,
                                         root_weight, options)
    limit = math.tan(math.radians(max_angle_degrees))

    def normals_of(params: Tensor) -> Tensor:
        return safe_normalize(start + params[:, :1] * first + params[:, 1:] * second)

    def residual(params: Tensor) -> Tensor:
        return radiance_residual(normals_of(params))

    def cost_of(r: Tensor) -> Tensor:
        return _per_vertex_sum(r.square().sum(-1), vertex, count)

    params = start.new_zeros(count, 2)
    damping = start.new_full((count,), 1e-3)
    r = residual(params)
    current = cost_of(r)
    initial_cost = current.clone()
    steps = 0
    eye = torch.eye(2, dtype=start.dtype, device=start.device)
    for _ in range(iterations):
        jacobian = torch.stack([(residual(params + step * eye[axis]) - r) / step for axis in range(2)], dim=-1)
        hessian = _per_vertex_sum(torch.einsum("nci,ncj->nij", jacobian, jacobian), vertex, count)
        gradient = _per_vertex_sum(torch.einsum("nci,nc->ni", jacobian, r), vertex, count)
        scale = hessian.diagonal(dim1=1, dim2=2).mean(-1).clamp_min(1e-30)
        system = hessian + (damping * scale).view(-1, 1, 1) * eye
        update = -torch.linalg.solve(system, gradient.unsqueeze(-1)).squeeze(-1)
        proposal = params + torch.where(active.unsqueeze(-1), update, torch.zeros_like(update))
        norm = proposal.norm(dim=-1, keepdim=True)
        proposal = torch.where(norm > limit, proposal * (limit / norm), proposal)
        trial_r = residual(proposal)
        trial = cost_of(trial_r)
        better = trial < current
        gain = float(((current - trial).clamp_min(0) * active).sum() / current[active].sum().clamp_min(1e-30)) \
            if active.any() else 0.0
        params = torch.where(better.unsqueeze(-1), proposal, params)
        r = torch.where(better[vertex].unsqueeze(-1), trial_r, r)
        current = torch.where(better, trial, current)
        damping = torch.where(better, damping * 0.3, damping * 10.0).clamp(1e-9, 1e9)
        steps += 1
        if gain < relative_tol:
            break
    normals = torch.where(active.unsqueeze(-1), normals_of(params), start)
    angle = torch.rad2deg(torch.arccos((normals * start).sum(-1).clamp(-1, 1)))
    info = {"normals_kept_geometric": int((~active).sum()), "normals_steps": steps,
            "normals_mean_change_deg": float(angle[active].mean()) if active.any() else 0.0,
            "normals_cost_ratio": float(current[active].sum() / initial_cost[active].sum().clamp_min(1e-30))
            if active.any() else 1.0}
    return normals, info
