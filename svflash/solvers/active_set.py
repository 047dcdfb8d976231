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

Written here because no library does this well: proxsuite and OSQP solve one problem per
call (134 us and 1.2 ms per problem on the benchmark's weights problems, Python overhead
included); qpth, the batched torch QP solver (a primal-dual interior-point method), took
115 us per problem on 5000 of them and 387 us on 20000, where some problems ended 1e-4
above the optimum after its 50 iterations (measured with qpth 0.0.18, 1 thread), against
about 10 us here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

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
    """Lower Cholesky factor of ``(n, n, Q)`` symmetric positive semi-definite matrices, in
    place (returned).

    Only the lower triangle is read and written. A pivot that elimination has reduced to
    ``64 eps`` of its diagonal or less (the column is a combination of the previous ones, up
    to rounding) is weak: it is raised to that level, a ridge on that unknown alone. The
    well-determined unknowns are not perturbed. Along a direction whose curvature is only
    rounding, the solve then moves far when the slope there is real (a near-degenerate face:
    the ratio test stops the step at the first bound) and little when the slope is rounding
    too (an exactly rank-deficient face: duplicate bases).
    """
    size = matrix.shape[0]
    limit = 64 * torch.finfo(matrix.dtype).eps * matrix.diagonal(dim1=0, dim2=1).T.abs()   # (n, Q)
    limit = torch.where(limit > 0, limit, torch.finfo(matrix.dtype).tiny)
    for j in range(size):
        if j:
            matrix[j:, j] -= (matrix[j:, :j] * matrix[j, :j].unsqueeze(0)).sum(1)
        matrix[j, j] = torch.maximum(matrix[j, j], limit[j]).sqrt_()      # a weak pivot is raised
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


def _face_minimiser(gram: Tensor, linear: Tensor, mask: Tensor, pivot: Tensor) -> Tensor:
    """Minimiser on the face ``{w : w = 0 off the support, sum w = 1}``, structure of arrays.

    ``gram (k, k, Q), linear (k, Q), mask (k, Q)`` (1 on the support, 0 off it, in the
    dtype), ``pivot (Q,)`` long, a support coordinate of each problem -> ``(k, Q)``. The
    sum-to-one constraint is eliminated through the pivot ``p``, ``w = e_p + Z y``
    (``w_p = 1 - sum y``): the reduced system ``(Z^T A Z) y = Z^T (b - A e_p)``, entries
    ``A_ij - A_ip - A_pj + A_pp``, is the curvature along the simplex itself, so it is as
    well conditioned as the problem (eliminating through ``A_SS^-1`` instead loses everything
    when the bases are nearly collinear, as flash observations make them). It is factored
    with the identity off the support (and at the pivot); pivots that vanish in the
    factorisation get a ridge of their own (``_cholesky_in_place``).
    """
    size, count = linear.shape
    at_pivot = pivot.view(1, count)
    pivot_row = torch.gather(gram, 0, at_pivot.unsqueeze(1).expand(1, size, count))[0]     # A_p. (k, Q)
    pivot_value = torch.gather(pivot_row, 0, at_pivot)                                    # (1, Q)
    free = mask.scatter(0, at_pivot, 0.0)
    reduced = (gram - pivot_row.unsqueeze(0)).sub_(pivot_row.unsqueeze(1)).add_(pivot_value)
    reduced.mul_(free.unsqueeze(0) * free.unsqueeze(1))
    level = gram.diagonal(dim1=0, dim2=1).T.abs() + pivot_value.abs()                     # (k, Q)
    reduced.diagonal(dim1=0, dim2=1).add_(((1 - free) * torch.where(level > 0, level, 1.0)).T)  # identity off it
    factor = _cholesky_in_place(reduced)
    rhs = ((linear - pivot_row) - (torch.gather(linear, 0, at_pivot) - pivot_value)) * free
    step = _cholesky_solve_in_place(factor, rhs.unsqueeze(1))[:, 0] * free
    return step.scatter(0, at_pivot, 1 - step.sum(0, keepdim=True))


def _pivots(gram: Tensor, support: Tensor) -> Tensor:
    """``(Q,)`` the support coordinate of smallest diagonal ``A_pp`` of each problem: the
    pivot whose row and column the reduced system subtracts, so the smallest one cancels the
    fewest digits (3e-11 against 1.5e-10 relative for the first support coordinate, on faces
    of the face-solve test, measured against 40-digit arithmetic). ``(k, k, Q), (k, Q)``."""
    inf = torch.full((), float("inf"), dtype=gram.dtype, device=gram.device)
    return torch.where(support, gram.diagonal(dim1=0, dim2=1).T, inf).argmin(0)


def _packed_face_minimiser(gram: Tensor, linear: Tensor, support: Tensor) -> Tensor:
    """``_face_minimiser`` on the leading ``k x k`` block, ``k`` the block's largest support.

    Each problem's support is gathered to the front (in index order, padded with indices off
    the support, masked out; the padding is never the pivot), so a face solve costs ``O(k^3)`` rather than ``O(n^3)``
    elementwise work: supports grow by one index per round from a vertex, so early rounds
    solve 2x2, 3x3, ... systems. Once the largest support is nearly ``n`` the gathers cost
    more than they save, and the full system is solved. The pivot is ``_pivots``'.
    ``gram (n, n, Q), linear (n, Q), support (n, Q)`` bool -> ``(n, Q)``.
    """
    size, count = linear.shape
    largest = int(support.sum(0).max())
    if largest >= size - 1:
        return _face_minimiser(gram, linear, support.to(linear.dtype), _pivots(gram, support))
    coordinates = torch.arange(size, device=linear.device).unsqueeze(-1)
    order = torch.argsort(torch.where(support, coordinates, coordinates + size), dim=0)[:largest]  # (k, Q)
    flat = (order.unsqueeze(1) * size + order.unsqueeze(0)).reshape(largest * largest, count)   # (k k, Q)
    block = torch.gather(gram.reshape(size * size, count), 0, flat).reshape(largest, largest, count)
    packed_support = torch.gather(support, 0, order)
    packed = _face_minimiser(block, torch.gather(linear, 0, order), packed_support.to(linear.dtype),
                             _pivots(block, packed_support))
    return torch.zeros_like(linear).scatter_(0, order, packed)


def _multipliers(gram: Tensor, magnitude: Optional[Tensor], linear: Tensor, x: Tensor) -> Tuple[Tensor, Tensor]:
    """Simplex Lagrange multipliers ``g_b - mu`` at ``x`` (``g = A x - b``) and their
    rounding bounds, ``(n, Q)`` each (SoA; ``magnitude = |A|``, or None when ``A >= 0``).

    ``g_b`` is rounded by about ``eps (sum_j |A_bj| x_j + |b_b|)``: only the coordinates the
    iterate uses count, so a large basis off the support does not blunt the test for the
    others. At a face minimiser every ``g_s`` on the support equals ``mu``; it is taken as
    the mean weighted by the iterate, ``mu = x^T g`` (``1^T x = 1``), bounded by
    ``x^T bound``, so that a large basis on the support at a tiny weight does not blunt the
    test either.
    """
    product = (gram * x.unsqueeze(0)).sum(1)
    gradient = product - linear
    # |A| x is A x itself for non-negative Gram matrices (those of non-negative designs)
    absolute = product if magnitude is None else (magnitude * x.unsqueeze(0)).sum(1)
    bound = 64 * torch.finfo(x.dtype).eps * (absolute + linear.abs())
    return gradient - (gradient * x).sum(0), bound + (bound * x).sum(0)


def simplex_kkt_residual(gram: Tensor, linear: Tensor, x: Tensor) -> Tensor:
    """Relative KKT residual of simplex points: ``(P, n, n), (P, n), (P, n) -> (P,)``.

    ``max_b |min(x_b, g_b - mu)| / (max|A| + max|b|)`` with ``g = A x - b`` and
    ``mu = x^T g / 1^T x`` (at the minimiser every ``g_b`` on the support equals ``mu``; the
    ``x``-weighted mean ignores coordinates that are zero but for rounding). It is zero
    exactly at the minimiser: stationary on the support, no negative multiplier off it.
    (The solver's own stopping test is per coordinate, see ``_multipliers``.)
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
    magnitude = None if bool((gram >= 0).all()) else gram.abs()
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
            face = _packed_face_minimiser(gram, linear, support)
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
        # Keep sum = 1 exact against rounding (the step and the clamp move it by ~eps).
        new_x = new_x / new_x.sum(0)
        reached = solvable & (alpha >= 1)
        # A multiplier above minus its rounding bound counts as zero.
        multipliers, bound = _multipliers(gram, magnitude, linear, new_x)
        lowest, entering = torch.where(new_support, inf, multipliers + bound).min(0)
        add = reached & (lowest < 0)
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
            magnitude = None if magnitude is None else magnitude[:, :, keep]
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
        gram: ``(P, n, n)`` symmetric positive semi-definite ``A`` (rank-deficient and
            nearly rank-deficient faces are handled, see ``_cholesky_in_place``).
        linear: ``(P, n)`` ``b``.
        initial: optional ``(P, n)`` warm start, projected onto the simplex, with values
            below ``64 eps`` set to 0 (its support is the first face). Default (and for rows
            of ``initial`` that are not finite): the best vertex of the simplex,
            ``argmin_b 1/2 A_bb - b_b``.
        max_rounds: face solves per problem at most (default ``4 n + 8``); problems still
            moving then are returned with ``converged = False``.
        chunk_size: problems per block (default 16384; the working set of a block is about
            ``chunk_size x n^2`` numbers, kept small enough for the caches).
    Returns:
        ``ActiveSetResult`` with ``solution`` (in the input's dtype; the solve itself is
        float64 whatever the input's), ``rounds`` and ``converged`` per problem; problems
        with NaN or infinite entries get NaN and ``converged = False``.
    """
    if gram.dim() != 3 or gram.shape[-1] != gram.shape[-2] or linear.shape != gram.shape[:-1]:
        raise ValueError(f"gram must be (P, n, n) and linear (P, n), got {tuple(gram.shape)} and "
                         f"{tuple(linear.shape)}")
    output_dtype = linear.dtype
    if output_dtype != torch.float64:
        # Face solves of ill-conditioned problems need float64 (64 float32 eps, the weak-pivot
        # and multiplier tests' level, is already 1e-5 relative); the (P, n, n) matrices are small.
        gram, linear = gram.to(torch.float64), linear.to(torch.float64)
    problems, size = linear.shape
    max_rounds = 4 * size + 8 if max_rounds is None else int(max_rounds)
    chunk_size = 16384 if chunk_size is None else max(1, int(chunk_size))
    # Problems with NaN or infinite data are not solved: NaN, converged False.
    finite = torch.isfinite(gram).flatten(1).all(-1) & torch.isfinite(linear).all(-1)
    if not bool(finite.all()):
        gram = torch.where(finite.view(-1, 1, 1), gram, torch.eye(size, dtype=gram.dtype, device=gram.device))
        linear = torch.where(finite.unsqueeze(-1), linear, torch.zeros_like(linear))
    best = (0.5 * torch.diagonal(gram, dim1=-2, dim2=-1) - linear).argmin(-1)
    start = torch.nn.functional.one_hot(best, size).to(linear.dtype)
    if initial is not None:
        warm = project_simplex(initial.to(dtype=linear.dtype, device=linear.device).expand_as(linear))
        # The projection leaves rounding-level values (~1e-17) where the start was 0; they
        # would join the first face and cost a round each to drop again.
        warm = torch.where(warm > 64 * torch.finfo(warm.dtype).eps, warm, torch.zeros_like(warm))
        warm = warm / warm.sum(-1, keepdim=True)
        start = torch.where(torch.isfinite(warm).all(-1, keepdim=True), warm, start)  # else the vertex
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
    solution = torch.where(finite.unsqueeze(-1), solution, torch.full_like(solution, float("nan")))
    return ActiveSetResult(solution=solution.to(output_dtype), rounds=rounds, converged=converged & finite)
