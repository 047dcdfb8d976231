"""Tabulated normal distribution functions (NDFs) over the half-angle θh.

The NDF is stored at ``M`` nodes placed with Matusik's square-root mapping: node
``j = 0..M-1`` sits at ``θ_j = (j / (M-1))² · π/2``, so nodes are dense near the
mirror direction (θh = 0) where specular lobes vary fastest.  Between nodes the
NDF is interpolated linearly in the continuous index ``u = sqrt(θh / (π/2))·(M-1)``.
Beyond the cut-off angle (default 60°) the NDF is exactly zero.

Analytic GGX and Beckmann NDFs are provided for building ground-truth bases; both
are normalised so that ∫ D(θh) cos θh dω = 1 over the hemisphere.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import torch
from torch import Tensor

__all__ = [
    "DEFAULT_NUM_BINS",
    "DEFAULT_CUTOFF",
    "node_angles",
    "cutoff_index",
    "interpolation_indices",
    "evaluate_ndf",
    "tabulate_ndf",
    "ggx_ndf",
    "beckmann_ndf",
    "make_basis",
]

DEFAULT_NUM_BINS = 90
DEFAULT_CUTOFF = math.pi / 3.0
HALF_PI = math.pi / 2.0



def node_angles(
    num_bins: int,
    dtype: torch.dtype = torch.float64,
    device: Optional[torch.device] = None,
) -> Tensor:
    """Half-angles of the NDF nodes, ``θ_j = (j / (M-1))² · π/2``.

    Args:
        num_bins: number of nodes ``M`` (>= 2).
        dtype: floating dtype of the result.
        device: device of the result.

    Returns:
        ``(M,)`` node angles in radians, from 0 to π/2.
    """
    if num_bins < 2:
        raise ValueError(f"num_bins must be >= 2, got {num_bins}")
    index = torch.arange(num_bins, dtype=torch.float64, device=device)
    angles = (index / (num_bins - 1)) ** 2 * HALF_PI
    return angles.to(dtype)


def cutoff_index(num_bins: int, cutoff: float = DEFAULT_CUTOFF) -> int:
    """First node index whose angle exceeds the cut-off.

    Nodes ``j >= cutoff_index(M, cutoff)`` lie strictly beyond the cut-off; solvers force
    them to zero.

    Args:
        num_bins: number of nodes ``M``.
        cutoff: cut-off half-angle in radians.

    Returns:
        The smallest ``j`` with ``θ_j > cutoff``, or ``M`` if no node exceeds it.
    """
    angles = node_angles(num_bins, dtype=torch.float64)
    beyond = torch.nonzero(angles > cutoff)
    if beyond.numel() == 0:
        return num_bins
    return int(beyond[0, 0])


def interpolation_indices(theta_h: Tensor, num_bins: int) -> Tuple[Tensor, Tensor]:
    """Lower node index and interpolation fraction of each half-angle.

    With ``u = sqrt(θh / (π/2)) · (M-1)``: ``index_low = clamp(floor(u), 0, M-2)`` and
    ``frac = u - index_low``, so that ``D(θh) = (1-frac)·D[index_low] + frac·D[index_low+1]``.
    θh is clamped to ``[0, π/2]`` first, so ``frac`` lies in ``[0, 1]``.

    Args:
        theta_h: ``(...)`` half-angles in radians.
        num_bins: number of nodes ``M`` (>= 2).

    Returns:
        ``index_low``: ``(...)`` long tensor in ``[0, M-2]``;
        ``frac``: ``(...)`` tensor of theta_h's dtype in ``[0, 1]``.
    """
    if num_bins < 2:
        raise ValueError(f"num_bins must be >= 2, got {num_bins}")
    theta = theta_h.clamp(min=0.0, max=HALF_PI)
    positive = theta > 0
    # sqrt of a safe argument so that the derivative at θh = 0 is 0, not Inf/NaN
    root = torch.sqrt(torch.where(positive, theta, torch.ones_like(theta)) / HALF_PI)
    position = torch.where(positive, root, torch.zeros_like(root)) * (num_bins - 1)
    index_low = torch.floor(position.detach()).long().clamp(0, num_bins - 2)
    frac = position - index_low.to(position.dtype)
    return index_low, frac


def evaluate_ndf(table: Tensor, theta_h: Tensor, cutoff: float = DEFAULT_CUTOFF) -> Tensor:
    """Linearly interpolate a tabulated NDF at arbitrary half-angles.

    The table's leading dims (if any) are appended after theta_h's dims: a table ``(M,)``
    with theta ``(N,)`` gives ``(N,)``; a table ``(C, M)`` with theta ``(N,)`` gives
    ``(N, C)``; in general ``(*T, M)`` with ``(*S)`` gives ``(*S, *T)``.
    The result is exactly zero for ``θh > cutoff``.

    Args:
        table: ``(*T, M)`` NDF values at the nodes.
        theta_h: ``(*S)`` half-angles in radians.
        cutoff: cut-off half-angle in radians.

    Returns:
        ``(*S, *T)`` interpolated NDF values.
    """
    num_bins = table.shape[-1]
    table_dims = table.shape[:-1]
    flat_table = table.reshape(-1, num_bins)  # (K, M)
    index_low, frac = interpolation_indices(theta_h, num_bins)
    frac = frac.to(table.dtype)
    low = flat_table[:, index_low]  # (K, *S)
    high = flat_table[:, index_low + 1]
    values = (1.0 - frac) * low + frac * high  # (K, *S)
    values = torch.where(theta_h > cutoff, torch.zeros_like(values), values)
    values = values.movedim(0, -1)  # (*S, K)
    return values.reshape(*theta_h.shape, *table_dims)


def tabulate_ndf(
    ndf_fn: Callable[[Tensor], Tensor],
    num_bins: int = DEFAULT_NUM_BINS,
    cutoff: float = DEFAULT_CUTOFF,
    dtype: torch.dtype = torch.float64,
    device: Optional[torch.device] = None,
) -> Tensor:
    """Sample an analytic NDF at the nodes, zero it past the cut-off, make it non-increasing.

    Args:
        ndf_fn: maps node angles ``(M,)`` to values ``(..., M)`` (it may broadcast, e.g.
            over a batch of roughnesses shaped ``(B, 1)``).
        num_bins: number of nodes ``M``.
        cutoff: cut-off half-angle in radians; nodes with ``θ_j > cutoff`` are set to 0.
        dtype: dtype of the node angles passed to ``ndf_fn``.
        device: device of the node angles.

    Returns:
        ``(..., M)`` table, non-negative and non-increasing along the last dim
        (running minimum from θh = 0 outward).
    """
    angles = node_angles(num_bins, dtype=dtype, device=device)
    values = torch.as_tensor(ndf_fn(angles))
    values = values.clamp(min=0.0)
    values = torch.where(angles > cutoff, torch.zeros_like(values), values)
    return torch.cummin(values, dim=-1).values


def ggx_ndf(theta_h: Tensor, roughness) -> Tensor:
    """GGX / Trowbridge-Reitz NDF, ``D = α² / (π ((α²-1) cos²θh + 1)²)``.

    Normalised so that ∫ D(θh) cos θh dω = 1 over the hemisphere. Zero for θh > π/2.

    Args:
        theta_h: ``(...)`` half-angles in radians.
        roughness: α > 0, a float or a tensor broadcastable against theta_h.

    Returns:
        ``(...)`` NDF values (broadcast shape).
    """
    alpha = torch.as_tensor(roughness, dtype=theta_h.dtype, device=theta_h.device)
    alpha2 = alpha * alpha
    cos2 = torch.cos(theta_h) ** 2
    denominator = math.pi * ((alpha2 - 1.0) * cos2 + 1.0) ** 2
    values = alpha2 / denominator
    return torch.where(theta_h <= HALF_PI, values, torch.zeros_like(values))


def beckmann_ndf(theta_h: Tensor, roughness) -> Tensor:
    """Beckmann NDF, ``D = exp(-tan²θh / α²) / (π α² cos⁴θh)``.

    Normalised so that ∫ D(θh) cos θh dω = 1 over the hemisphere. Zero at and beyond
    θh = π/2 (where the formula's limit is 0). Arguments and shapes as :func:`ggx_ndf`'s.
    """
    alpha = torch.as_tensor(roughness, dtype=theta_h.dtype, device=theta_h.device)
    alpha2 = alpha * alpha
    cosine = torch.cos(theta_h)
    valid = cosine > 1e-6
    safe_cos = cosine.clamp(min=1e-6)
    cos2 = safe_cos * safe_cos
    tan2 = (1.0 - cos2).clamp(min=0.0) / cos2
    values = torch.exp(-tan2 / alpha2) / (math.pi * alpha2 * cos2 * cos2)
    return torch.where(valid & (theta_h <= HALF_PI), values, torch.zeros_like(values))


_ANALYTIC_NDFS = {"ggx": ggx_ndf, "beckmann": beckmann_ndf}


def make_basis(
    diffuse: Tensor,
    specular: Tensor,
    roughness: Tensor,
    num_bins: int = DEFAULT_NUM_BINS,
    ndf: str = "ggx",
    cutoff: float = DEFAULT_CUTOFF,
) -> Tensor:
    """Ground-truth basis BRDFs from analytic parameters.

    Column 0 holds ρd; columns ``1..M`` hold ``ρs · D_b(θ_j)`` with ``D_b`` the analytic
    NDF tabulated by :func:`tabulate_ndf` (zero past the cut-off, non-increasing).

    Args:
        diffuse: ``(B, C)`` diffuse albedos ρd.
        specular: ``(B, C)`` specular albedos ρs.
        roughness: ``(B,)`` NDF roughness α per basis.
        num_bins: number of NDF nodes ``M``.
        ndf: ``"ggx"`` or ``"beckmann"``.
        cutoff: cut-off half-angle in radians.

    Returns:
        ``(B, C, M+1)`` basis tensor, dtype/device of ``diffuse``.
    """
    if ndf not in _ANALYTIC_NDFS:
        raise ValueError(f"unknown ndf {ndf!r}; expected one of {sorted(_ANALYTIC_NDFS)}")
    ndf_fn = _ANALYTIC_NDFS[ndf]
    dtype, device = diffuse.dtype, diffuse.device
    alpha = torch.as_tensor(roughness, dtype=torch.float64, device=device).reshape(-1, 1)
    table = tabulate_ndf(lambda angles: ndf_fn(angles, alpha), num_bins, cutoff,
                         dtype=torch.float64, device=device)  # (B, M)
    table = table.to(dtype)
    specular_part = specular.to(dtype).unsqueeze(-1) * table.unsqueeze(1)  # (B, C, M)
    return torch.cat([diffuse.unsqueeze(-1), specular_part], dim=-1)
