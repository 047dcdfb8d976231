"""Exact batched active-set solver for many small simplex QPs (the basis-weight problem).

``min_w 1/2 w^T A w - b^T w  s.t.  w >= 0, sum_b w_b = 1`` for ``P`` independent problems
of ``n`` unknowns (``n`` = the number of basis BRDFs, about 2-16).

Why not only projected gradient: these problems are ill-conditioned (the basis BRDFs look
alike at a flash's near-retro-reflective angles), so FISTA needs hundreds of iterations to
reach 1e-6 in the objective and the exact answer comes from face solves anyway (the
``polish`` of ``accelerated_projected_gradient``). Started from the best vertex of the
simplex, the primal active-set method below needs about ``|support| + 2`` face solves and
no gradient iterations at all, and its answer is exact to rounding.

Why a structure-of-arrays layout: batched LAPACK (``torch.linalg.cholesky_ex``) factors
each ``n x n`` matrix in its own call, which costs more than the arithmetic for ``n = 9``.
Here the ``P`` problems lie along the last axis (``(n, n, P)``), and each step of the
Cholesky factorisation and of the substitutions is one elementwise operation over all
problems at once (``O(n^2)`` torch operations per face solve, each over ``P`` numbers), so
the work is vectorised across problems on the CPU and on a GPU alike.

Written here because no library solves batches of small QPs in torch: proxsuite, OSQP and
qpth either loop over problems in Python or factor each problem separately.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from .projections import project_simplex

__all__ = ["ActiveSetResult", "simplex_active_set", "simplex_kkt_residual"]


@dataclass
class ActiveSetResult:
    """What ``simplex_active_set`` returns for ``P`` problems of ``n`` unknowns.

    Attributes:
        solution: ``(P, n)`` feasible points (exactly on the simplex up to rounding).
        rounds: ``(P,)`` long, face solves (active-set rounds) spent on each problem.
        converged: ``(P,)`` bool, the KKT conditions hold (no multiplier below the rounding
            threshold at a face minimiser); False after ``max_rounds`` or a failed factor.
    """

    solution: Tensor
    rounds: Tensor
    converged: Tensor


def _cholesky_in_place(matrix: Tensor) -> Tensor:
    """Lower Cholesky factor of ``(n, n, Q)`` symmetric positive-definite matrices, in place.

    Only the lower triangle is read and written; the upper triangle is left as it was.
    A pivot that rounding makes non-positive is replaced by the smallest normal number, so
    the solve gives huge (later rejected as non-finite or infeasible) values, never NaN from
    a square root.
    """
    size = matrix.shape[0]
    tiny = torch.finfo(matrix.dtype).tiny
    for j in range(size):
        if j:
            matrix[j:, j] -= (matrix[j:, :j] * matrix[j, :j].unsqueeze(0)).sum(1)
        matrix[j, j].clamp_(min=tiny).sqrt_()
        if j + 1 < size:
            matrix[j + 1:, j] /= matrix[j, j]
    return matrix


def _cholesky_solve_in_place(factor: Tensor, rhs: Tensor) -> Tensor:
    """Solve ``L L^T y = rhs`` for ``(n, n, Q)`` factors and ``(n, k, Q)`` right-hand sides."""
    size = factor.shape[0]
    for i in range(size):
        if i:
            rhs[i] -= (factor[i, :i].unsqueeze(1) * rhs[:i]).sum(0)
        rhs[i] /= factor[i, i]
    for i in reversed(range(size)):
        if i + 1 < size:
            rhs[i] -= (factor[i + 1:, i].unsqueeze(1) * rhs[i + 1:]).sum(0)
        rhs[i] /= factor[i, i]
    return rhs


def _face_minimiser(gram: Tensor, linear: Tensor, mask: Tensor, scale: Tensor, ridge: Tensor) -> Tensor:
    """Minimiser on the face ``{w : w = 0 off the support, sum w = 1}``, structure of arrays.

    ``gram (n, n, Q), linear (n, Q), mask (n, Q)`` (1 on the support, 0 off it, in the
    dtype), ``scale, ridge (Q,)`` -> ``(n, Q)``. The support block is factored with the
    identity (times ``scale``) off the support and a ridge of ``64 eps scale`` on the
    diagonal, so rank-deficient faces still factor; the sum-to-one constraint is eliminated
    by the Schur complement, ``w = u + (1 - 1^T u) / (1^T v) v`` with ``A_SS u = b_S`` and
    ``A_SS v = 1_S``.
    """
    system = gram * mask.unsqueeze(0) * mask.unsqueeze(1)
    system.diagonal(dim1=0, dim2=1).add_(((1 - mask) * scale + ridge).T)
    factor = _cholesky_in_place(system)
    both = _cholesky_solve_in_place(factor, torch.stack([linear * mask, mask.clone()], dim=1))
    particular, homogeneous = both[:, 0] * mask, both[:, 1] * mask
    return particular + ((1 - particular.sum(0)) / homogeneous.sum(0)) * homogeneous


def _packed_face_minimiser(gram: Tensor, linear: Tensor, support: Tensor, scale: Tensor, ridge: Tensor) -> Tensor:
    """``_face_minimiser`` on the leading ``k x k`` block, ``k`` the block's largest support.

    Each problem's support is gathered to the front (in index order, padded with indices off
    the support, masked out), so a face solve costs ``O(k^3)`` rather than ``O(n^3)``
    elementwise work: supports grow by one index per round from a vertex, so early rounds
    solve 2x2, 3x3, ... systems. ``support (n, Q)`` bool; shapes otherwise as
    ``_face_minimiser``.
    """
    size, count = linear.shape
    largest = int(support.sum(0).max())
    mask = support.to(linear.dtype)
    if largest >= size - 1:
        return _face_minimiser(gram, linear, mask, scale, ridge)
    coordinates = torch.arange(size, device=linear.device).unsqueeze(-1)
    order = torch.argsort(torch.where(support, coordinates, coordinates + size), dim=0)[:largest]  # (k, Q)
    rows = torch.gather(gram, 0, order.unsqueeze(1).expand(largest, size, count))
    block = torch.gather(rows, 1, order.unsqueeze(0).expand(largest, largest, count))
    packed = _face_minimiser(block, torch.gather(linear, 0, order), torch.gather(mask, 0, order), scale, ridge)
    return torch.zeros_like(linear).scatter_(0, order, packed)


def _multipliers(gram: Tensor, linear: Tensor, x: Tensor, mask: Tensor) -> Tensor:
    """Simplex Lagrange multipliers ``grad_b - mean_S grad`` at ``x``: ``(n, Q)`` (SoA)."""
    gradient = (gram * x.unsqueeze(0)).sum(1) - linear
    level = (gradient * mask).sum(0) / mask.sum(0).clamp_min(1)
    return gradient - level


def simplex_kkt_residual(gram: Tensor, linear: Tensor, x: Tensor) -> Tensor:
    """Relative KKT residual of simplex points: ``(P, n, n), (P, n), (P, n) -> (P,)``.

    ``max_b |min(x_b, g_b - mu)| / (max|A| + max|b|)`` with ``g = A x - b`` and
    ``mu = x^T g / 1^T x`` (at the minimiser every ``g_b`` on the support equals ``mu``; the
    ``x``-weighted mean ignores coordinates that are zero but for rounding). It is zero
    exactly at the minimiser: stationary on the support, no negative multiplier off it.
    """
    gradient = torch.einsum("pij,pj->pi", gram, x) - linear
    level = (gradient * x).sum(-1, keepdim=True) / x.sum(-1, keepdim=True)
    natural = torch.minimum(x, gradient - level).abs().amax(-1)
    # max |A| without a (P, n, n) temporary
    largest = torch.maximum(gram.amax(dim=(-2, -1)), -gram.amin(dim=(-2, -1)))
    magnitude = largest + linear.abs().amax(-1)
    return natural / magnitude.clamp_min(torch.finfo(x.dtype).tiny)


def _solve_block(gram: Tensor, linear: Tensor, x: Tensor, start_at_vertex: bool, max_rounds: int):
    """The active-set loop on one block in SoA layout: ``(n, n, Q), (n, Q), (n, Q)``.

    Returns ``solution (n, Q), rounds (Q,), converged (Q,)``. Finished problems stay in the
    block, frozen, until half of it has finished; then the block is compacted (a gather
    costs about a quarter of a face solve, and most problems finish in the same few rounds).
    """
    size, count = linear.shape
    dtype, device = linear.dtype, linear.device
    eps = torch.finfo(dtype).eps
    diagonal = gram.diagonal(dim1=0, dim2=1)                                 # (Q, n)
    scale = diagonal.abs().mean(-1)
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    ridge = 64 * eps * scale
    # Multipliers above -threshold count as zero: rounding of A x - b (|x|_1 = 1).
    threshold = 64 * eps * (gram.abs().amax(dim=(0, 1)) + linear.abs().amax(0))
    inf = torch.full((), float("inf"), dtype=dtype, device=device)
    coordinates = torch.arange(size, device=device).unsqueeze(-1)

    solution = torch.empty_like(x)
    out_rounds = torch.zeros(count, dtype=torch.long, device=device)
    out_converged = torch.zeros(count, dtype=torch.bool, device=device)
    index = torch.arange(count, device=device)
    rounds = torch.zeros(count, dtype=torch.long, device=device)
    converged = torch.zeros(count, dtype=torch.bool, device=device)
    live = torch.ones(count, dtype=torch.bool, device=device)
    support = x > 0

    def write_out(done: Tensor) -> None:
        solution[:, index[done]] = x[:, done]
        out_rounds[index[done]] = rounds[done]
        out_converged[index[done]] = converged[done]

    for round_number in range(max_rounds + (1 if start_at_vertex else 0)):
        if round_number == 0 and start_at_vertex:
            # A vertex is its own face's minimiser: go straight to the multipliers.
            face, solvable = x, torch.ones_like(live)
        else:
            face = _packed_face_minimiser(gram, linear, support, scale, ridge)
            solvable = torch.isfinite(face).all(0)
            face = torch.where(solvable, face, x)
            rounds += live
        direction = face - x
        blocking = support & (direction < 0)
        ratios = torch.where(blocking, x / (-direction).clamp_min(torch.finfo(dtype).tiny), inf)
        alpha = ratios.amin(0).clamp(max=1.0)
        new_support = support & ~(blocking & (ratios <= alpha))
        mask = new_support.to(dtype)
        new_x = ((x + alpha * direction) * mask).clamp_min(0)
        # On an ill-conditioned face u and v are large and cancel: restore sum = 1 exactly.
        new_x = new_x / new_x.sum(0)
        reached = solvable & (alpha >= 1)
        multipliers = torch.where(new_support, inf, _multipliers(gram, linear, new_x, mask))
        lowest, entering = multipliers.min(0)
        add = reached & (lowest < -threshold)
        new_support = new_support | ((coordinates == entering) & add)
        x = torch.where(live, new_x, x)
        support = torch.where(live, new_support, support)
        finished = live & ((reached & ~add) | ~solvable)
        converged = converged | (finished & reached)
        live = live & ~finished
        remaining = int(live.sum())
        if remaining == 0:
            break
        if 2 * remaining <= live.numel():
            write_out(~live)
            keep = live
            index, x, support, live = index[keep], x[:, keep], support[:, keep], live[keep]
            rounds, converged = rounds[keep], converged[keep]
            gram, linear = gram[:, :, keep], linear[:, keep]
            scale, ridge, threshold = scale[keep], ridge[keep], threshold[keep]
    write_out(torch.ones_like(live))
    return solution, out_rounds, out_converged


def simplex_active_set(gram: Tensor, linear: Tensor, *, initial: Optional[Tensor] = None,
                       max_rounds: Optional[int] = None, chunk_size: Optional[int] = None) -> ActiveSetResult:
    """Primal active-set method for batched simplex QPs: ``(P, n, n), (P, n) -> (P, n)``.

    ``min 1/2 w^T A w - b^T w`` over ``{w >= 0, sum w = 1}`` for each of the ``P`` problems.
    Each round solves the equality-constrained problem on the face of the current support;
    the iterate moves toward that minimiser as far as feasibility allows (the objective
    never rises), dropping the coordinates that reach zero; at a face minimiser the
    coordinate with the most negative Lagrange multiplier joins the support, or, if there is
    none, the point is optimal. Problems leave the batch as they finish.

    Args:
        gram: ``(P, n, n)`` symmetric positive semi-definite ``A`` (rank-deficient faces are
            handled by a ``64 eps`` ridge).
        linear: ``(P, n)`` ``b``.
        initial: optional ``(P, n)`` warm start, projected onto the simplex, with values
            below ``64 eps`` set to 0 (its support is the first face). Default: the best
            vertex of the simplex, ``argmin_b 1/2 A_bb - b_b``.
        max_rounds: face solves per problem at most (default ``4 n + 8``); problems still
            moving then are returned with ``converged = False``.
        chunk_size: problems per block (default 16384; the working set of a block is about
            ``chunk_size x n^2`` numbers, kept small enough for the caches).
    Returns:
        ``ActiveSetResult`` with ``solution`` (in the input's dtype; the solve itself is
        float64 whatever the input's), ``rounds`` and ``converged`` per problem.
    """
    if gram.dim() != 3 or gram.shape[-1] != gram.shape[-2] or linear.shape != gram.shape[:-1]:
        raise ValueError(f"gram must be (P, n, n) and linear (P, n), got {tuple(gram.shape)} and "
                         f"{tuple(linear.shape)}")
    output_dtype = linear.dtype
    if output_dtype != torch.float64:
        # Face solves of ill-conditioned problems need float64 (a float32 ridge of 64 eps or
        # multiplier threshold is already 1e-5 relative); the (P, n, n) matrices are small.
        gram, linear = gram.to(torch.float64), linear.to(torch.float64)
    problems, size = linear.shape
    max_rounds = 4 * size + 8 if max_rounds is None else int(max_rounds)
    chunk_size = 16384 if chunk_size is None else max(1, int(chunk_size))
    if initial is None:
        best = (0.5 * torch.diagonal(gram, dim1=-2, dim2=-1) - linear).argmin(-1)
        start = torch.nn.functional.one_hot(best, size).to(linear.dtype)
    else:
        start = project_simplex(initial.to(dtype=linear.dtype, device=linear.device).expand_as(linear))
        # The projection leaves rounding-level values (~1e-17) where the start was 0; they
        # would join the first face and cost a round each to drop again.
        start = torch.where(start > 64 * torch.finfo(start.dtype).eps, start, torch.zeros_like(start))
        start = start / start.sum(-1, keepdim=True)
    solution = torch.empty_like(linear)
    rounds = torch.empty(problems, dtype=torch.long, device=linear.device)
    converged = torch.empty(problems, dtype=torch.bool, device=linear.device)
    for begin in range(0, problems, chunk_size):
        end = min(problems, begin + chunk_size)
        block = _solve_block(gram[begin:end].permute(1, 2, 0).contiguous(), linear[begin:end].T.contiguous(),
                             start[begin:end].T.contiguous(), initial is None, max_rounds)
        solution[begin:end] = block[0].T
        rounds[begin:end] = block[1]
        converged[begin:end] = block[2]
    return ActiveSetResult(solution=solution.to(output_dtype), rounds=rounds, converged=converged)
