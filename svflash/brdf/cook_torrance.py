"""Cook-Torrance basis BRDFs with a tabulated NDF, in the linear form used by the solvers.

Each basis BRDF is ``f_b = ρd/π + ρs·F·D(θh) G / (4 (n·i)(n·o))`` with a V-groove shadowing
term G and a tabulated NDF D (see :mod:`svflash.brdf.ndf`).  A basis is stored as the
coefficient vector ``[ρd, ρs·F·D(θ_1..M)]`` per colour channel, shape ``(B, C, M+1)``, and
each observation is linear in it: ``f' = Φ^T f_b``.  :class:`DesignRows` is the sparse form
of Φ (one diffuse weight plus two specular weights at adjacent NDF nodes).

Observations with ``n·i <= 0`` or ``n·o <= 0`` have BRDF value 0 (diffuse included).
All divisions are guarded so no NaN/Inf appears, in values or gradients.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Union

import torch
from torch import Tensor

from .ndf import DEFAULT_CUTOFF, DEFAULT_NUM_BINS, interpolation_indices

__all__ = [
    "HalfVectorAngles",
    "DesignRows",
    "half_vector_angles",
    "vgroove_shadowing",
    "schlick_fresnel",
    "design_rows",
    "diffuse_factor",
    "apply_design",
    "dense_design",
    "evaluate_brdf",
    "shade",
]

_DIVISION_EPS = 1e-7  # lower bound of denominators
_NORM_EPS = 1e-30  # added under square roots of squared norms

FresnelMode = str  # "constant" or "schlick"


class HalfVectorAngles(NamedTuple):
    """Cosines and half-angle of a set of (light, view, normal) triples, each ``(...)``.

    Attributes:
        cos_light: n·i.
        cos_view: n·o.
        cos_half: n·h with h = normalize(i + o).
        cos_diff: o·h (= i·h for unit i, o).
        theta_h: angle between n and h in radians, in ``[0, π]``.
    """

    cos_light: Tensor
    cos_view: Tensor
    cos_half: Tensor
    cos_diff: Tensor
    theta_h: Tensor


class DesignRows(NamedTuple):
    """Sparse linear rows Φ of N observations (every field ``(N,)``, or ``(...)``).

    The value of a basis ``f_b`` (one colour channel, ``(M+1,)``) at the observation is
    ``diffuse·f_b[0] + weight_low·f_b[1+index_low] + weight_high·f_b[2+index_low]``.

    Attributes:
        diffuse: 1/π (times ``diffuse_factor`` of the model's ``retro``) where n·i > 0 and
            n·o > 0, else 0.
        index_low: long, lower NDF node index in ``[0, M-2]``.
        weight_low: specular weight at node ``index_low``: ``(1-frac)·G·F/(4(n·i)(n·o))``.
        weight_high: specular weight at node ``index_low+1``: ``frac·G·F/(4(n·i)(n·o))``.
            Both are exactly 0 for θh > cutoff or an invalid observation.
    """

    diffuse: Tensor
    index_low: Tensor
    weight_low: Tensor
    weight_high: Tensor


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(dim=-1)


def _safe_normalize(vector: Tensor) -> Tensor:
    norm = torch.sqrt((vector * vector).sum(dim=-1, keepdim=True) + _NORM_EPS)
    return vector / norm


def half_vector_angles(light: Tensor, view: Tensor, normal: Tensor) -> HalfVectorAngles:
    """Cosines and half-angle for unit light i, view o and normal n.

    θh is computed as ``atan2(|n × h|, n·h)`` (accurate near 0, finite gradients at 0).

    Args:
        light: ``(..., 3)`` unit directions toward the light.
        view: ``(..., 3)`` unit directions toward the camera.
        normal: ``(..., 3)`` unit normals.

    Returns:
        :class:`HalfVectorAngles` with fields of shape ``(...)`` (broadcast of the inputs).
    """
    light, view, normal = torch.broadcast_tensors(light, view, normal)
    half = _safe_normalize(light + view)
    cross = torch.linalg.cross(normal, half, dim=-1)
    sin_half = torch.sqrt((cross * cross).sum(dim=-1) + _NORM_EPS)
    cos_half = _dot(normal, half)
    return HalfVectorAngles(
        cos_light=_dot(normal, light),
        cos_view=_dot(normal, view),
        cos_half=cos_half,
        cos_diff=_dot(view, half),
        theta_h=torch.atan2(sin_half, cos_half),
    )


def vgroove_shadowing(
    cos_half: Tensor, cos_view: Tensor, cos_light: Tensor, cos_diff: Tensor
) -> Tensor:
    """V-groove (Cook-Torrance) shadowing/masking term.

    ``G = clamp(min(1, 2(n·h)(n·o)/(o·h), 2(n·h)(n·i)/(o·h)), 0, 1)``.

    Args:
        cos_half: ``(...)`` n·h.
        cos_view: ``(...)`` n·o.
        cos_light: ``(...)`` n·i.
        cos_diff: ``(...)`` o·h.

    Returns:
        ``(...)`` G in ``[0, 1]``.
    """
    denominator = cos_diff.clamp(min=_DIVISION_EPS)
    masking = 2.0 * cos_half * cos_view / denominator
    shadowing = 2.0 * cos_half * cos_light / denominator
    term = torch.minimum(masking, shadowing).clamp(min=0.0, max=1.0)
    return term


def schlick_fresnel(cos_diff: Tensor, ior: float = 1.5) -> Tensor:
    """Schlick's Fresnel approximation, ``F0 + (1-F0)(1 - i·h)^5``, ``F0 = ((η-1)/(η+1))²``.

    Args:
        cos_diff: ``(...)`` i·h (clamped to ``[0, 1]``).
        ior: index of refraction η.

    Returns:
        ``(...)`` Fresnel reflectance in ``[F0, 1]``.
    """
    f0 = ((ior - 1.0) / (ior + 1.0)) ** 2
    one_minus = 1.0 - cos_diff.clamp(min=0.0, max=1.0)
    return f0 + (1.0 - f0) * one_minus**5


def _fresnel_factor(angles: HalfVectorAngles, fresnel: FresnelMode, ior: float) -> Union[Tensor, float]:
    if fresnel == "constant":
        return 1.0
    if fresnel == "schlick":
        return schlick_fresnel(angles.cos_diff, ior)
    raise ValueError(f"unknown fresnel mode {fresnel!r}; expected 'constant' or 'schlick'")


def specular_geometry_factor(angles: HalfVectorAngles) -> Tensor:
    """``G / (4 (n·i)(n·o))`` for valid observations, evaluated without large quotients.

    For n·i, n·o > 0 this equals ``min(1/(4 ni no), nh/(2 oh no), nh/(2 oh ni))``, which stays
    bounded at grazing angles where G itself goes to 0.
    """
    cos_light = angles.cos_light.clamp(min=_DIVISION_EPS)
    cos_view = angles.cos_view.clamp(min=_DIVISION_EPS)
    cos_diff = angles.cos_diff.clamp(min=_DIVISION_EPS)
    cos_half = angles.cos_half.clamp(min=0.0)
    unshadowed = 1.0 / (4.0 * cos_light * cos_view).clamp(min=_DIVISION_EPS)
    masked = cos_half / (2.0 * cos_diff * cos_view)
    shadowed = cos_half / (2.0 * cos_diff * cos_light)
    return torch.minimum(unshadowed, torch.minimum(masked, shadowed))


def diffuse_factor(cos_light: Tensor, cos_view: Tensor, retro=(0.0, 0.0)) -> Tensor:
    """``1 + a (F_L + F_V) + b F_L F_V`` with ``F = (1 - cos)^5`` (clamped to [0, 1]) and
    ``retro = (a, b)``: the diffuse term's angular shape. ``(0, 0)`` is Lambertian; the Disney
    diffuse's retro-reflection ``(1 + k F_L)(1 + k F_V)``, ``k = F_D90 - 1``, is ``(k, k²)``;
    ``a < 0`` darkens grazing angles as a rough dielectric's Fresnel transmission does.
    ``(...)`` cosines -> ``(...)``; 1 exactly when ``retro`` is ``(0, 0)``."""
    a, b = float(retro[0]), float(retro[1])
    if a == 0.0 and b == 0.0:
        return torch.ones_like(cos_light)
    first, second = retro_terms(cos_light, cos_view)
    return 1.0 + a * first + b * second


def retro_terms(cos_light: Tensor, cos_view: Tensor) -> tuple[Tensor, Tensor]:
    """``(F_L + F_V, F_L F_V)`` with ``F = (1 - cos)^5`` (cosines clamped to [0, 1]): the
    factors of ``a`` and ``b`` in :func:`diffuse_factor`. ``(...)`` -> two ``(...)``."""
    grazing_light = (1.0 - cos_light.clamp(0.0, 1.0)) ** 5
    grazing_view = (1.0 - cos_view.clamp(0.0, 1.0)) ** 5
    return grazing_light + grazing_view, grazing_light * grazing_view


def design_rows(
    light: Tensor,
    view: Tensor,
    normal: Tensor,
    num_bins: int = DEFAULT_NUM_BINS,
    cutoff: float = DEFAULT_CUTOFF,
    fresnel: FresnelMode = "constant",
    ior: float = 1.5,
    retro=(0.0, 0.0),
) -> DesignRows:
    """Sparse linear rows Φ of the basis coefficients for N observations.

    Args:
        light: ``(N, 3)`` (or ``(..., 3)``) unit directions toward the light.
        view: ``(N, 3)`` unit directions toward the camera.
        normal: ``(N, 3)`` unit normals.
        num_bins: number of NDF nodes ``M``.
        cutoff: NDF cut-off half-angle in radians; rows beyond it have zero specular weights.
        fresnel: ``"constant"`` (F = 1, absorbed in ρs) or ``"schlick"``.
        ior: index of refraction for ``fresnel="schlick"``.
        retro: ``(a, b)`` of the diffuse term's angular shape (:func:`diffuse_factor`).

    Returns:
        :class:`DesignRows` with fields ``(N,)`` (or ``(...)``).
    """
    angles = half_vector_angles(light, view, normal)
    valid = (angles.cos_light > 0) & (angles.cos_view > 0)
    specular_valid = valid & (angles.theta_h <= cutoff)
    zeros = torch.zeros_like(angles.cos_light)

    diffuse = torch.where(valid, diffuse_factor(angles.cos_light, angles.cos_view, retro) / math.pi, zeros)
    factor = specular_geometry_factor(angles) * _fresnel_factor(angles, fresnel, ior)
    factor = torch.where(specular_valid, factor, zeros)

    index_low, frac = interpolation_indices(angles.theta_h, num_bins)
    return DesignRows(
        diffuse=diffuse,
        index_low=index_low,
        weight_low=(1.0 - frac) * factor,
        weight_high=frac * factor,
    )


def apply_design(rows: DesignRows, basis: Tensor) -> Tensor:
    """Value of every basis BRDF at every observation, by gathering (no dense matrix).

    Args:
        rows: :class:`DesignRows` with fields ``(N,)`` (or ``(...)``).
        basis: ``(B, C, M+1)`` basis coefficients.

    Returns:
        ``(N, B, C)`` (or ``(..., B, C)``) BRDF values ``f_b(i, o)``.
    """
    index_low = rows.index_low
    diffuse_part = basis[..., 0]  # (B, C)
    low = basis[..., 1 + index_low]  # (B, C, ...)
    high = basis[..., 2 + index_low]
    low = low.movedim((0, 1), (-2, -1))  # (..., B, C)
    high = high.movedim((0, 1), (-2, -1))
    diffuse = rows.diffuse[..., None, None]
    weight_low = rows.weight_low[..., None, None]
    weight_high = rows.weight_high[..., None, None]
    return diffuse * diffuse_part + weight_low * low + weight_high * high


def dense_design(rows: DesignRows, num_bins: int) -> Tensor:
    """Dense rows Φ (for tests and small problems).

    Args:
        rows: :class:`DesignRows` with fields ``(N,)`` (or ``(...)``).
        num_bins: number of NDF nodes ``M``.

    Returns:
        ``(N, M+1)`` (or ``(..., M+1)``) matrix with ``f' = Φ @ f_b``.
    """
    shape = rows.diffuse.shape
    dense = torch.zeros(*shape, num_bins + 1, dtype=rows.diffuse.dtype, device=rows.diffuse.device)
    dense[..., 0] = rows.diffuse
    index = rows.index_low.unsqueeze(-1)
    dense = dense.scatter_add(-1, index + 1, rows.weight_low.unsqueeze(-1))
    dense = dense.scatter_add(-1, index + 2, rows.weight_high.unsqueeze(-1))
    return dense


def evaluate_brdf(
    basis: Tensor,
    weights: Tensor,
    light: Tensor,
    view: Tensor,
    normal: Tensor,
    cutoff: float = DEFAULT_CUTOFF,
    fresnel: FresnelMode = "constant",
    ior: float = 1.5,
    retro=(0.0, 0.0),
) -> Tensor:
    """Blended BRDF value ``Σ_b w_b f_b(i, o)`` for arbitrary light/view/normal.

    The number of NDF nodes is taken from ``basis.shape[-1] - 1``.

    Args:
        basis: ``(B, C, M+1)`` basis coefficients.
        weights: ``(N, B)`` blending weights (or ``(B,)``, broadcast).
        light: ``(N, 3)`` unit directions toward the light.
        view: ``(N, 3)`` unit directions toward the camera.
        normal: ``(N, 3)`` unit normals.
        cutoff: NDF cut-off half-angle in radians.
        fresnel: ``"constant"`` or ``"schlick"``.
        ior: index of refraction for ``fresnel="schlick"``.
        retro: the diffuse term's angular shape (:func:`diffuse_factor`).

    Returns:
        ``(N, C)`` BRDF values.
    """
    num_bins = basis.shape[-1] - 1
    rows = design_rows(light, view, normal, num_bins=num_bins, cutoff=cutoff,
                       fresnel=fresnel, ior=ior, retro=retro)
    values = apply_design(rows, basis)  # (N, B, C)
    return (weights.unsqueeze(-1) * values).sum(dim=-2)


def shade(
    basis: Tensor,
    weights: Tensor,
    light: Tensor,
    view: Tensor,
    normal: Tensor,
    irradiance: Tensor,
    cutoff: float = DEFAULT_CUTOFF,
    fresnel: FresnelMode = "constant",
    ior: float = 1.5,
    retro=(0.0, 0.0),
) -> Tensor:
    """Reflected radiance ``f(i, o) · E · max(n·i, 0)``, with ``f`` the blended BRDF value of
    :func:`evaluate_brdf`.

    Args:
        basis, weights, light, view, normal: the basis, blending weights and unit directions,
            as in :func:`evaluate_brdf`.
        irradiance: ``(N, C)`` or ``(N, 1)`` irradiance at the surface (e.g. E/d²).
        cutoff, fresnel, ior, retro: model options as in :func:`evaluate_brdf`.

    Returns:
        ``(N, C)`` radiance.
    """
    brdf = evaluate_brdf(basis, weights, light, view, normal, cutoff=cutoff,
                         fresnel=fresnel, ior=ior, retro=retro)
    cos_light = _dot(normal, light).clamp(min=0.0).unsqueeze(-1)
    return brdf * irradiance * cos_light
