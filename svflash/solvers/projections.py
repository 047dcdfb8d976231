"""Exact Euclidean projections onto the convex sets of the reflectance QPs, batched in torch.

Every projection works on the last dimension and treats all leading dimensions as a batch,
with no Python loop over batch elements. Each accepts an optional positive ``metric`` of the
same shape as ``x``: the projection is then taken in the weighted norm
``||v||_metric^2 = sum_i metric_i v_i^2`` (what a diagonally preconditioned projected-gradient
step needs); ``metric=None`` is the plain Euclidean projection.

Sets:
- ``project_nonnegative``: the orthant ``{x >= 0}``.
- ``project_simplex``: the probability simplex ``{w >= 0, sum w = 1}`` (basis weights).
- ``project_monotone_nonnegative``: ``{x_0 >= x_1 >= ... >= x_{M-1} >= 0, x_j = 0 for
  j >= cutoff_index}`` (the tabulated NDF).
- ``project_basis_coefficients``: one basis BRDF's coefficient vector ``[rho_d, D_1..D_M]``,
  ``rho_d >= 0`` and ``D`` in the monotone set above.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

__all__ = [
    "project_nonnegative",
    "project_simplex",
    "isotonic_nonincreasing",
    "project_monotone_nonnegative",
    "project_basis_coefficients",
]

# Upper bound on the elements of the (batch, M, M) intermediates of the isotonic regression
# processed at once; larger batches are split into chunks of this size.
_ISOTONIC_CHUNK_ELEMENTS = 1 << 22


def _check_metric(x: Tensor, metric: Optional[Tensor]) -> Optional[Tensor]:
    if metric is None:
        return None
    if metric.shape != x.shape:
        metric = metric.expand_as(x)
    return metric.to(dtype=x.dtype)


def project_nonnegative(x: Tensor, *, metric: Optional[Tensor] = None) -> Tensor:
    """Projection onto the non-negative orthant (the same in every diagonal metric).

    Args:
        x: ``(..., n)`` points.
        metric: ignored (accepted so that all projections share one signature).
    Returns:
        ``(..., n)`` ``max(x, 0)``.
    """
    return x.clamp_min(0)


def project_simplex(x: Tensor, *, metric: Optional[Tensor] = None, radius: float = 1.0) -> Tensor:
    """Exact projection onto the simplex ``{w >= 0, sum_i w_i = radius}``, batched.

    The solution is ``w_i = max(x_i - tau / metric_i, 0)`` with the threshold
    ``tau = max over prefixes S of (sum_S x - radius) / sum_S (1 / metric)``, the prefixes taken
    in decreasing order of the breakpoints ``x_i * metric_i`` (Duchi et al. 2008 / Condat 2016;
    the maximum over prefixes is the root of the piecewise-linear sum condition, so no search
    for the "last valid index" is needed). Cost: one sort of the last dimension.

    Args:
        x: ``(..., B)`` points.
        metric: optional ``(..., B)`` positive weights of the projection norm.
        radius: the simplex sum (positive).
    Returns:
        ``(..., B)`` the projections; non-negative, summing to ``radius`` up to rounding.
    """
    metric = _check_metric(x, metric)
    if metric is None:
        sorted_values = torch.sort(x, dim=-1, descending=True).values
        counts = torch.arange(1, x.shape[-1] + 1, dtype=x.dtype, device=x.device)
        thresholds = (torch.cumsum(sorted_values, dim=-1) - radius) / counts
        tau = thresholds.amax(dim=-1, keepdim=True)
        return (x - tau).clamp_min(0)
    inverse_metric = metric.reciprocal()
    order = torch.argsort(x * metric, dim=-1, descending=True)
    sorted_values = torch.gather(x, -1, order)
    sorted_inverse = torch.gather(inverse_metric, -1, order)
    thresholds = (torch.cumsum(sorted_values, dim=-1) - radius) / torch.cumsum(sorted_inverse, dim=-1)
    tau = thresholds.amax(dim=-1, keepdim=True)
    return (x - tau * inverse_metric).clamp_min(0)


def _isotonic_nonincreasing_chunk(values: Tensor, weights: Tensor) -> Tensor:
    """Weighted non-increasing isotonic regression of ``(R, M)`` rows by the min-max formula."""
    size = values.shape[-1]
    positions = torch.arange(size, device=values.device)
    upper = positions.unsqueeze(-1) <= positions.unsqueeze(0)  # [s, l]: l >= s
    zero = torch.zeros((), dtype=values.dtype, device=values.device)
    # sums[r, s, t] = sum_{l=s..t} w_l y_l and total[r, s, t] = sum_{l=s..t} w_l for t >= s.
    sums = torch.cumsum(torch.where(upper, (weights * values).unsqueeze(-2), zero), dim=-1)
    total = torch.cumsum(torch.where(upper, weights.unsqueeze(-2), zero), dim=-1)
    averages = torch.where(upper, sums / torch.where(upper, total, torch.ones_like(total)),
                           torch.full((), float("-inf"), dtype=values.dtype, device=values.device))
    # best[r, s, i] = max_{t >= i} average(s..t): a reversed running maximum over t.
    best = torch.flip(torch.cummax(torch.flip(averages, dims=(-1,)), dim=-1).values, dims=(-1,))
    # fit_i = min_{s <= i} best[s, i]; entries with s > i are excluded.
    best = torch.where(upper, best, torch.full((), float("inf"), dtype=values.dtype, device=values.device))
    return best.amin(dim=-2)


def isotonic_nonincreasing(x: Tensor, *, metric: Optional[Tensor] = None) -> Tensor:
    """Exact (weighted) least-squares non-increasing fit of each row: isotonic regression.

    Uses the min-max formula ``fit_i = min_{s <= i} max_{t >= i} mean_w(x_s..x_t)``
    (Robertson, Wright & Dykstra 1988), evaluated for all ``(s, t)`` at once with masked
    cumulative sums: ``O(M^2)`` work and memory per row, no loop over rows or pools. The
    result is exactly non-increasing in floating point (it is a min of maxes over nested sets),
    and tied values of a pool are bit-identical.

    Args:
        x: ``(..., M)`` values.
        metric: optional ``(..., M)`` positive weights (the weighted least-squares fit).
    Returns:
        ``(..., M)`` the non-increasing fit.
    """
    metric = _check_metric(x, metric)
    size = x.shape[-1]
    if size <= 1:
        return x.clone()
    batch_shape = x.shape[:-1]
    rows = x.reshape(-1, size)
    weights = torch.ones_like(rows) if metric is None else metric.reshape(-1, size)
    chunk = max(1, _ISOTONIC_CHUNK_ELEMENTS // (size * size))
    if rows.shape[0] <= chunk:
        fit = _isotonic_nonincreasing_chunk(rows, weights)
    else:
        fit = torch.cat([_isotonic_nonincreasing_chunk(rows[i:i + chunk], weights[i:i + chunk])
                         for i in range(0, rows.shape[0], chunk)])
    return fit.reshape(*batch_shape, size)


def _resolve_cutoff(cutoff_index: Optional[int], size: int) -> int:
    if cutoff_index is None:
        return size
    cutoff = int(cutoff_index)
    if cutoff < 0:
        raise ValueError(f"cutoff_index must be >= 0 or None, got {cutoff_index}")
    return min(cutoff, size)


def project_monotone_nonnegative(x: Tensor, cutoff_index: Optional[int] = None, *,
                                 metric: Optional[Tensor] = None) -> Tensor:
    """Exact projection onto ``{x_0 >= ... >= x_{M-1} >= 0, x_j = 0 for j >= cutoff_index}``.

    The entries past the cut-off are fixed at zero, which leaves a non-increasing,
    non-negative vector on ``x[..., :cutoff_index]``; its projection is the isotonic regression
    clipped at zero (clipping an isotonic fit at a bound gives the bounded fit, in any diagonal
    metric).

    Args:
        x: ``(..., M)`` values (e.g. NDF bins ordered by increasing half-angle).
        cutoff_index: first index forced to zero; ``None`` for no cut-off.
        metric: optional ``(..., M)`` positive weights of the projection norm.
    Returns:
        ``(..., M)`` the projection: monotone exactly, zeros past the cut-off exactly.
    """
    metric = _check_metric(x, metric)
    size = x.shape[-1]
    cutoff = _resolve_cutoff(cutoff_index, size)
    if cutoff == size:
        return isotonic_nonincreasing(x, metric=metric).clamp_min(0)
    head = isotonic_nonincreasing(x[..., :cutoff], metric=None if metric is None else metric[..., :cutoff])
    return torch.cat([head.clamp_min(0), torch.zeros_like(x[..., cutoff:])], dim=-1)


def project_basis_coefficients(x: Tensor, cutoff_index: Optional[int] = None, *,
                               metric: Optional[Tensor] = None) -> Tensor:
    """Projection of basis-BRDF coefficient vectors ``[rho_d, D_1..D_M]`` onto their set.

    Column 0 (the diffuse albedo) is made non-negative; columns ``1..M`` (the tabulated NDF
    times the specular colour) are projected with ``project_monotone_nonnegative``.

    Args:
        x: ``(..., M + 1)`` coefficient vectors (e.g. ``(C, B, M + 1)``: channels, bases).
        cutoff_index: index into the NDF part (``0..M``) of the first bin forced to zero,
            i.e. column ``1 + cutoff_index`` of ``x``; ``None`` for no cut-off.
        metric: optional ``(..., M + 1)`` positive weights of the projection norm.
    Returns:
        ``(..., M + 1)`` the projections.
    """
    metric = _check_metric(x, metric)
    diffuse = x[..., :1].clamp_min(0)
    lobe = project_monotone_nonnegative(x[..., 1:], cutoff_index,
                                        metric=None if metric is None else metric[..., 1:])
    return torch.cat([diffuse, lobe], dim=-1)
