"""Face polishers: exact minimisers on the face of the current iterate, and active-set
refinement from there.

A projected-gradient iterate that has found the active constraints is one face solve away
from the exact answer; these functions propose that answer (batched over problems) and
refine the face by a few primal active-set rounds:

- ``polish_simplex_face``: simplex iterates (``simplex_active_set`` started from them);
- ``polish_orthant_face``: non-negative iterates (face solves ``A_SS x_S = b_S``);
- ``refine_basis_active_set``: the basis-BRDF constraint set (non-negative diffuse, monotone
  NDF with a cut-off), whose faces are pools of tied NDF bins (``basis_face_groups``).

``least_squares`` passes them to FISTA as its ``polish`` step.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from .active_set import simplex_active_set
from .fista import batched_matvec, choose_rows

__all__ = [
    "polish_simplex_face",
    "polish_orthant_face",
    "basis_face_groups",
    "refine_basis_active_set",
]


def _mean_diagonal(gram: Tensor) -> Tensor:
    diagonal = torch.diagonal(gram, dim1=-2, dim2=-1)
    value = diagonal.abs().mean(-1)
    return torch.where(value > 0, value, torch.ones_like(value))


def _orthant_face_minimiser(gram: Tensor, linear: Tensor, support: Tensor) -> Tensor:
    """Minimiser of ``1/2 x^T A x - b^T x`` with ``x = 0`` off ``support``.

    Batched Cholesky of ``A_SS`` (identity off the support, a ridge of ``64 eps mean(diag A)``
    so that rank-deficient faces still factor). ``(P, n, n), (P, n), (P, n) bool -> (P, n)``;
    rows that fail to factor are NaN. (The simplex's face solve, with its sum-to-one
    constraint, is ``active_set._face_minimiser``.)
    """
    dtype = linear.dtype
    mask = support.to(dtype)
    scale = _mean_diagonal(gram)
    ridge = 64 * torch.finfo(dtype).eps * scale
    inner = torch.where(support.unsqueeze(-1) & support.unsqueeze(-2), gram, torch.zeros((), dtype=dtype))
    inner = inner + torch.diag_embed((1 - mask) * scale.unsqueeze(-1) + ridge.unsqueeze(-1))
    factor, info = torch.linalg.cholesky_ex(inner)
    solution = torch.cholesky_solve((linear * mask).unsqueeze(-1), factor)[..., 0] * mask
    good = (info == 0) & torch.isfinite(solution).all(-1)
    return torch.where(good.unsqueeze(-1), solution, torch.full_like(solution, float("nan")))


def _refine_orthant_active_set(gram: Tensor, linear: Tensor, x: Tensor, rounds: int) -> Tensor:
    """Primal active-set refinement of non-negative iterates (batched, a few rounds).

    Each round: solve on the face of the current support; move toward that face minimiser
    as far as feasibility allows (a step that never raises the objective), dropping the
    coordinates that reach zero; at a face minimiser, add the coordinate with the most
    negative Lagrange multiplier, or stop (the point is optimal). Problems leave the loop as
    they finish, so later rounds cost only what still moves.
    """
    x = x.clone()
    support = x > 0
    index = torch.arange(x.shape[0], device=x.device)
    dtype = x.dtype
    eps = torch.finfo(dtype).eps
    # Multipliers above -threshold count as zero: rounding of A x - b.
    magnitude = gram.abs().amax(dim=(-2, -1)) * x.abs().sum(-1).clamp_min(1) + linear.abs().amax(-1)
    thresholds = 64 * eps * magnitude
    inf = torch.full((), float("inf"), dtype=dtype, device=x.device)
    for _ in range(max(0, rounds)):
        if index.numel() == 0:
            break
        whole = index.numel() == x.shape[0]
        g_ = gram if whole else gram[index]
        b_ = linear if whole else linear[index]
        x_ = x if whole else x[index]
        s_ = support if whole else support[index]
        face = _orthant_face_minimiser(g_, b_, s_)
        solvable = torch.isfinite(face).all(-1)
        face = choose_rows(solvable, face, x_)
        direction = face - x_
        blocking = s_ & (direction < 0)
        ratios = torch.where(blocking, x_ / (-direction).clamp_min(torch.finfo(dtype).tiny), inf)
        alpha = ratios.amin(-1).clamp(max=1.0) * solvable.to(dtype)
        moved = x_ + alpha.unsqueeze(-1) * direction
        hit = blocking & (ratios <= alpha.unsqueeze(-1))
        s_ = s_ & ~hit
        moved = (moved * s_.to(dtype)).clamp_min(0)
        reached = solvable & (alpha >= 1)
        multipliers = torch.where(s_, inf, batched_matvec(g_, moved) - b_)
        lowest, entering = multipliers.min(-1)
        add = reached & (lowest < -(thresholds if whole else thresholds[index]))
        s_ = s_ | (torch.nn.functional.one_hot(entering, x.shape[1]).bool() & add.unsqueeze(-1))
        if whole:
            x, support = moved, s_
        else:
            x[index] = moved
            support[index] = s_
        keep = solvable & (~reached | add)
        index = index[keep]
    return x


def polish_simplex_face(gram: Tensor, linear: Tensor, x: Tensor, rounds: Optional[int] = None) -> Tensor:
    """Active-set refinement of simplex iterates: ``rounds`` (default ``B``) face solves.

    ``simplex_active_set`` started from ``x``: the face solve is the KKT system
    ``[A_SS 1; 1^T 0] [w_S; -mu] = [b_S; 1]`` with ``w = 0`` off the support ``S``.
    ``(P, B, B), (P, B), (P, B) -> (P, B)``, feasible.
    """
    rounds = x.shape[-1] if rounds is None else rounds
    return simplex_active_set(gram, linear, initial=x, max_rounds=rounds).solution


def polish_orthant_face(gram: Tensor, linear: Tensor, x: Tensor, rounds: Optional[int] = None) -> Tensor:
    """Active-set refinement of non-negative iterates (face solves ``A_SS x_S = b_S``)."""
    return _refine_orthant_active_set(gram, linear, x, x.shape[-1] if rounds is None else rounds)


def _reverse_cumulative_all(flags: Tensor) -> Tensor:
    """``out[..., j] = all(flags[..., j:])`` along the last dimension."""
    return torch.flip(torch.cumprod(torch.flip(flags, (-1,)).to(torch.int32), dim=-1), (-1,)).bool()


def basis_face_groups(tied: Tensor, diffuse_zero: Tensor, num_coefficients: int) -> Tensor:
    """Free variables of a face of the basis constraint set.

    Args:
        tied: ``(P, B, c)`` bool, active NDF constraints: ``tied[..., j]`` is ``D_j = D_{j+1}``
            for ``j < c - 1`` and ``D_{c-1} = 0`` for ``j = c - 1`` (``c`` the cut-off).
        diffuse_zero: ``(P, B)`` bool, ``rho_d = 0`` active.
        num_coefficients: ``M + 1``.
    Returns:
        ``group (P, B * (M + 1))`` long: the free variable each coefficient equals, or
        ``B * (M + 1)`` for coefficients fixed at zero (including all bins past the cut-off).
    """
    problems, bases, cutoff = tied.shape
    size = bases * num_coefficients
    zero_bins = _reverse_cumulative_all(tied)
    previous_tied = torch.cat([torch.zeros_like(tied[..., :1]), tied[..., :-1]], dim=-1)
    starts = torch.zeros(problems, bases, num_coefficients, dtype=torch.bool, device=tied.device)
    free = torch.zeros_like(starts)
    starts[..., 0] = ~diffuse_zero
    free[..., 0] = ~diffuse_zero
    starts[..., 1:1 + cutoff] = ~previous_tied & ~zero_bins
    free[..., 1:1 + cutoff] = ~zero_bins
    starts, free = starts.reshape(problems, size), free.reshape(problems, size)
    group = torch.cumsum(starts.to(torch.long), dim=-1) - 1
    return torch.where(free, group, torch.full_like(group, size))


def _group_minimiser(gram: Tensor, linear: Tensor, group: Tensor,
                     workspace: Optional[Tuple[Tensor, Tensor]] = None) -> Tensor:
    """Minimiser over ``x = E z`` (``E`` one-hot from ``group``; fixed coefficients 0), batched.

    Solves ``(E^T A E) z = E^T b`` by Cholesky; the reductions are scatter-adds, not products
    with ``E``. Pools without data get a tiny ridge (value 0). ``workspace`` optionally holds
    reusable ``(P, n + 1, n)`` and ``(P, n + 1, n + 1)`` buffers. Returns ``(P, n)``, NaN
    where the factorisation fails.
    """
    problems, size = linear.shape
    dtype = linear.dtype
    count = int(group.masked_fill(group >= size, -1).amax()) + 1 if problems else 0
    if count == 0:
        return torch.zeros_like(linear)
    if workspace is None or workspace[0].shape[0] < problems:
        workspace = (linear.new_empty(problems, size + 1, size), linear.new_empty(problems, size + 1, size + 1))
    rows, reduced = workspace[0][:problems].zero_(), workspace[1][:problems].zero_()
    rows.scatter_add_(1, group.unsqueeze(-1).expand(problems, size, size), gram)
    reduced.scatter_add_(2, group.unsqueeze(1).expand(problems, size + 1, size), rows)
    reduced = reduced[:, :count, :count]
    reduced_rhs = linear.new_zeros(problems, size + 1).scatter_add_(1, group, linear)[:, :count]
    diagonal = torch.diagonal(reduced, dim1=-2, dim2=-1)
    largest = diagonal.abs().amax(-1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
    ridge = torch.where(diagonal > 0, torch.zeros_like(diagonal), largest) + largest * 64 * torch.finfo(dtype).eps
    factor, info = torch.linalg.cholesky_ex(reduced + torch.diag_embed(ridge))
    solution = torch.cholesky_solve(reduced_rhs.unsqueeze(-1), factor)[..., 0]
    padded = torch.cat([solution, solution.new_zeros(problems, size + 1 - count)], dim=-1)
    values = torch.gather(padded, 1, group.clamp_max(size))
    values = torch.where(group < size, values, torch.zeros_like(values))
    good = (info == 0) & torch.isfinite(values).all(-1)
    return torch.where(good.unsqueeze(-1), values, torch.full_like(values, float("nan")))


def _snap_to_face(x: Tensor, group: Tensor) -> Tensor:
    """Replace each pool by its mean (removes rounding splits of tied values), zeros fixed."""
    problems, size = x.shape
    sums = x.new_zeros(problems, size + 1).scatter_add_(1, group, x)
    counts = x.new_zeros(problems, size + 1).scatter_add_(1, group, torch.ones_like(x))
    means = sums / counts.clamp_min(1)
    means[:, size] = 0
    return torch.gather(means, 1, group).clamp_min(0)


def refine_basis_active_set(gram: Tensor, linear: Tensor, x: Tensor, num_bases: int, cutoff_index: Optional[int],
                            rounds: int = 64, relative_tie: float = 1e-12, release_all: bool = True) -> Tensor:
    """Primal active-set refinement for the basis QP (pools of tied NDF bins), batched.

    The face of ``x`` is given by its active constraints (ties ``D_j = D_{j+1}``, the last
    pool at zero, ``rho_d = 0``). Each round solves on the face, moves toward the face
    minimiser as far as the inactive constraints allow (merging the pools or zeroing what
    blocks), and at a face minimiser releases the active constraint with the most negative
    multiplier (splitting a pool: the multiplier of ``D_r = D_{r+1}`` inside a pool starting
    at ``s`` is ``sum_{l=s..r} grad_l``). Stops per problem when the multipliers are all
    non-negative (the point is optimal) or after ``rounds`` rounds.

    Args:
        gram: ``(P, n, n)``; linear: ``(P, n)``; x: ``(P, n)`` feasible, ``n = B (M + 1)``.
        num_bases: ``B``; cutoff_index: first NDF bin fixed at zero (None: ``M``).
    Returns:
        ``(P, n)`` feasible points with objective no higher than ``x``'s (up to rounding).
    """
    problems, size = x.shape
    coefficients = size // num_bases
    bins = coefficients - 1
    cutoff = bins if cutoff_index is None else max(0, min(int(cutoff_index), bins))
    dtype, device = x.dtype, x.device
    eps = torch.finfo(dtype).eps
    blocks = x.reshape(problems, num_bases, coefficients)
    if cutoff == 0:
        fixed = blocks.clone()
        fixed[..., 1:] = 0
        return fixed.reshape(problems, size).clamp_min(0)
    lobe = blocks[..., 1:1 + cutoff]
    following = torch.cat([lobe[..., 1:], torch.zeros_like(lobe[..., :1])], dim=-1)
    largest = blocks.abs().amax(dim=-1, keepdim=True)
    tied = (lobe - following).abs() <= relative_tie * largest
    diffuse_zero = blocks[..., 0] <= relative_tie * largest[..., 0]
    magnitude = gram.abs().amax(dim=(-2, -1)) * x.abs().sum(-1).clamp_min(1) + linear.abs().amax(-1)
    threshold = 4096 * eps * magnitude
    group = basis_face_groups(tied, diffuse_zero, coefficients)
    x = _snap_to_face(x, group)
    index = torch.arange(problems, device=device)
    positions = torch.arange(cutoff, device=device)
    workspace = (x.new_empty(problems, size + 1, size), x.new_empty(problems, size + 1, size + 1))
    inf = torch.full((), float("inf"), dtype=dtype, device=device)
    for _ in range(max(0, rounds)):
        if index.numel() == 0:
            break
        whole = index.numel() == problems
        g_ = gram if whole else gram[index]
        b_, x_ = linear[index], x[index]
        t_, z_ = tied[index], diffuse_zero[index]
        count = index.numel()
        face = _group_minimiser(g_, b_, basis_face_groups(t_, z_, coefficients), workspace)
        solvable = torch.isfinite(face).all(-1)
        face = choose_rows(solvable, face, x_)
        direction = (face - x_).reshape(count, num_bases, coefficients)
        current = x_.reshape(count, num_bases, coefficients)
        # Inactive constraints that the move would violate: the ratio test.
        lobe_x, lobe_d = current[..., 1:1 + cutoff], direction[..., 1:1 + cutoff]
        next_x = torch.cat([lobe_x[..., 1:], torch.zeros_like(lobe_x[..., :1])], -1)
        next_d = torch.cat([lobe_d[..., 1:], torch.zeros_like(lobe_d[..., :1])], -1)
        slack, rate = (lobe_x - next_x).clamp_min(0), lobe_d - next_d
        lobe_blocking = ~t_ & (rate < 0)
        lobe_ratio = torch.where(lobe_blocking, slack / (-rate).clamp_min(torch.finfo(dtype).tiny), inf)
        diffuse_blocking = ~z_ & (direction[..., 0] < 0)
        diffuse_ratio = torch.where(diffuse_blocking,
                                    current[..., 0].clamp_min(0)
                                    / (-direction[..., 0]).clamp_min(torch.finfo(dtype).tiny), inf)
        alpha = torch.minimum(lobe_ratio.flatten(1).amin(-1), diffuse_ratio.amin(-1)).clamp(max=1.0)
        alpha = alpha * solvable.to(dtype)
        step = alpha.reshape(count, 1, 1)
        t_ = t_ | (lobe_blocking & (lobe_ratio <= step))
        z_ = z_ | (diffuse_blocking & (diffuse_ratio <= step[..., 0]))
        group_ = basis_face_groups(t_, z_, coefficients)
        moved = _snap_to_face(x_ + alpha.unsqueeze(-1) * (face - x_), group_)
        reached = solvable & (alpha >= 1)
        # Multipliers of the active constraints at face minimisers.
        gradient = (batched_matvec(g_, moved) - b_).reshape(count, num_bases, coefficients)
        lobe_gradient = torch.cumsum(gradient[..., 1:1 + cutoff], dim=-1)
        inactive_at = torch.where(~t_, positions, torch.full_like(positions, -1).expand_as(t_))
        last_inactive = torch.cummax(inactive_at, dim=-1).values
        before = torch.cat([torch.full_like(last_inactive[..., :1], -1), last_inactive[..., :-1]], dim=-1)
        offset = torch.where(before >= 0, torch.gather(lobe_gradient, -1, before.clamp_min(0)),
                             torch.zeros_like(lobe_gradient))
        lobe_multiplier = torch.where(t_, lobe_gradient - offset, inf)
        diffuse_multiplier = torch.where(z_, gradient[..., 0], inf)
        multipliers = torch.cat([diffuse_multiplier.unsqueeze(-1), lobe_multiplier], dim=-1).flatten(1)
        negative = multipliers < -threshold[index].unsqueeze(-1)
        if release_all:
            released = negative
        else:
            which = multipliers.argmin(-1)
            released = torch.nn.functional.one_hot(which, multipliers.shape[1]).bool() & negative
        released = released & reached.unsqueeze(-1)
        release = released.any(-1)
        released = released.reshape(count, num_bases, 1 + cutoff)
        z_ = z_ & ~released[..., 0]
        t_ = t_ & ~released[..., 1:]
        x[index], tied[index], diffuse_zero[index] = moved, t_, z_
        index = index[solvable & (~reached | release)]
    return x
