"""The reflectance least-squares problems, as batched constrained QPs solved by FISTA.

Problem-level entry points (all batched, no Python loop over problems):

- ``simplex_least_squares``: per vertex ``min 1/2 sum_k r_k (q_k . w - t_k)^2`` over the
  simplex, from padded ``(P, K, B)`` designs (rows of weight 0 are padding);
- ``ragged_simplex_least_squares``: the same from ragged packed rows with a group index;
- ``nonnegative_least_squares``: the same over the orthant;
- ``basis_least_squares``: the basis-BRDF QP per colour channel over stacked coefficient
  vectors ``[rho_d, D_1..D_M]`` of ``B`` bases (non-negative diffuse, monotone NDF with a
  cut-off), from Gram matrices built by ``accumulate_normal_equations`` out of sparse rows.

The simplex problems are solved by default with the exact batched active-set method of
``active_set`` (``method="active_set"``), FISTA taking over any problem it leaves
unconverged; ``method="fista"`` runs the projected-gradient solver alone (with polishing).

Each returns a ``QuadraticProgramResult`` whose ``objective`` is the full weighted
least-squares value ``1/2 sum_k r_k (q_k . x - t_k)^2`` and which reports iterations,
convergence and the final relative residual per problem. The solvers polish by default: at
each convergence check the exact minimiser on the face the iterate lies on (its support, or
for the NDF its pools of tied bins) is proposed, which gives machine-precision answers once
FISTA has found the active constraints.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch
from torch import Tensor

from .active_set import simplex_active_set, simplex_kkt_residual
from .fista import (
    QuadraticProgramResult,
    accelerated_projected_gradient,
    batched_matvec,
    choose_rows,
    quadratic_objective,
)
from .projections import project_basis_coefficients, project_nonnegative, project_simplex

__all__ = [
    "NormalEquations",
    "weighted_normal_equations",
    "ragged_normal_equations",
    "accumulate_normal_equations",
    "simplex_quadratic_program",
    "simplex_least_squares",
    "ragged_simplex_least_squares",
    "nonnegative_least_squares",
    "basis_least_squares",
    "least_squares_objective",
]


# ----------------------------------------------------------------------------------------
# Normal equations
# ----------------------------------------------------------------------------------------

def weighted_normal_equations(design: Tensor, target: Tensor, row_weights: Optional[Tensor] = None, *,
                              chunk_size: Optional[int] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """Gram form of padded weighted least-squares problems.

    Args:
        design: ``(P, K, n)`` rows ``q_k`` per problem (padding rows must be finite).
        target: ``(P, K)`` targets ``t_k``.
        row_weights: ``(P, K)`` non-negative row weights ``r_k`` (0 marks padding); None = 1.
        chunk_size: problems per block (default: about 2^18 design entries per block, which
            keeps the temporaries in cache; the products are batched within a block).
    Returns:
        ``gram (P, n, n) = sum_k r_k q_k q_k^T``, ``linear (P, n) = sum_k r_k t_k q_k`` and
        ``constant (P,) = 1/2 sum_k r_k t_k^2``, so the objective is
        ``1/2 x^T gram x - linear^T x + constant``.
    """
    if design.dim() != 3:
        raise ValueError(f"design must be (P, K, n), got {tuple(design.shape)}")
    if target.shape != design.shape[:2]:
        raise ValueError(f"target must be (P, K) = {tuple(design.shape[:2])}, got {tuple(target.shape)}")
    if row_weights is not None and row_weights.shape != target.shape:
        raise ValueError(f"row_weights must be (P, K) = {tuple(target.shape)}, got {tuple(row_weights.shape)}")
    problems, rows, size = design.shape
    if chunk_size is None:
        chunk_size = max(1, (1 << 18) // max(1, rows * size))
    gram = design.new_empty(problems, size, size)
    linear = design.new_empty(problems, size)
    constant = design.new_empty(problems)
    for start in range(0, problems, chunk_size):
        stop = min(problems, start + chunk_size)
        block, values = design[start:stop], target[start:stop]
        if row_weights is None:
            weighted, weights = block, torch.ones_like(values)
        else:
            weights = row_weights[start:stop]
            weighted = block * weights.unsqueeze(-1)
        # [q, t] augmented: one product gives the Gram matrix and the right-hand side.
        augmented = torch.cat([block, values.unsqueeze(-1)], dim=-1)
        products = torch.matmul(weighted.transpose(1, 2), augmented)
        block_gram = products[:, :, :size]
        gram[start:stop] = 0.5 * (block_gram + block_gram.transpose(1, 2))  # symmetric to the last bit
        linear[start:stop] = products[:, :, size]
        constant[start:stop] = 0.5 * (weights * values * values).sum(-1)
    return gram, linear, constant


def _padding_blocks(sorted_counts: Tensor, size: int, block_entries: int) -> list:
    """``[(first, last, width), ...]``: half-open ranges of groups (in increasing row count) to
    pad together, and the count they are padded to (the range's last, largest). Groups whose
    counts share a power-of-two class, at most about ``block_entries / (width x size)``
    groups per block (at least one): padding wastes at most half of a block, and the loop
    that uses them runs over blocks, not groups."""
    classes = torch.ceil(torch.log2(sorted_counts.clamp_min(1).to(torch.float64))).to(torch.long)
    boundaries = torch.nonzero(classes[1:] != classes[:-1]).flatten() + 1
    edges = [0] + boundaries.tolist() + [int(sorted_counts.numel())]
    counts = sorted_counts.tolist()
    blocks = []
    for first, last in zip(edges[:-1], edges[1:]):
        step = max(1, block_entries // (max(1, counts[last - 1]) * max(1, size)))
        for start in range(first, last, step):
            stop = min(last, start + step)
            blocks.append((start, stop, counts[stop - 1]))
    return blocks


def ragged_normal_equations(design: Tensor, target: Tensor, row_weights: Optional[Tensor], group: Tensor,
                            num_groups: int, *, block_entries: int = 1 << 22
                            ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gram form of ragged packed least-squares problems (no loop over groups).

    The rows are sorted by their group's row count (stable), so that groups of similar size
    are neighbours; blocks of groups of one power-of-two size class are then padded to
    their largest group (padding rows have weight 0) and reduced by
    ``weighted_normal_equations``' batched products. That is several times faster than
    scatter-adding every row's outer product.

    Args:
        design: ``(N, n)`` rows of all groups, packed in any order.
        target: ``(N,)`` targets.
        row_weights: ``(N,)`` non-negative weights, or None for 1.
        group: ``(N,)`` long, the problem index ``0..num_groups-1`` of each row.
        num_groups: number of problems ``G``.
        block_entries: padded design entries per block, about (bounds the memory; a group
            larger than that is a block of its own).
    Returns:
        ``gram (G, n, n)``, ``linear (G, n)``, ``constant (G,)`` as in
        ``weighted_normal_equations``, and ``rows (G,)`` long: rows with positive weight.
    """
    if design.dim() != 2:
        raise ValueError(f"design must be (N, n), got {tuple(design.shape)}")
    count, size = design.shape
    if target.shape != (count,) or group.shape != (count,):
        raise ValueError("target and group must be (N,) with N = design.shape[0]")
    if row_weights is None:
        row_weights = torch.ones_like(target)
    group = group.to(device=design.device, dtype=torch.long)
    if count and (int(group.min()) < 0 or int(group.max()) >= num_groups):
        raise ValueError(f"group indices must lie in [0, {num_groups})")
    dtype, device = design.dtype, design.device
    gram = torch.zeros(num_groups, size, size, dtype=dtype, device=device)
    linear = torch.zeros(num_groups, size, dtype=dtype, device=device)
    constant = torch.zeros(num_groups, dtype=dtype, device=device)
    rows = torch.bincount(group[row_weights > 0], minlength=num_groups)
    counts = torch.bincount(group, minlength=num_groups)
    if num_groups == 0:
        return gram, linear, constant, rows
    # Groups by increasing row count; rows in that group order.
    group_order = torch.argsort(counts, stable=True)
    rank = torch.empty_like(group_order)
    rank[group_order] = torch.arange(num_groups, device=device)
    key = rank[group]
    row_order = torch.argsort(key.to(torch.int32) if num_groups < 2 ** 31 else key, stable=True)
    sorted_counts = counts[group_order]
    ends = torch.cumsum(sorted_counts, 0)
    starts = ends - sorted_counts
    for first, last, width in _padding_blocks(sorted_counts, size, block_entries):
        if width == 0:
            continue
        begin, end = int(starts[first]), int(ends[last - 1])
        picked = row_order[begin:end]
        local = key.index_select(0, picked) - first
        # Slot of each row in the padded block: its group's row times the width, plus its
        # place among the group's rows.
        slot = torch.arange(end - begin, device=device) - (starts[first:last] - begin).index_select(0, local)
        slot += local * width
        groups = last - first
        padded = torch.zeros(groups * width, size, dtype=dtype, device=device)
        padded_target = torch.zeros(groups * width, dtype=dtype, device=device)
        padded_weight = torch.zeros(groups * width, dtype=dtype, device=device)
        padded.index_copy_(0, slot, design.index_select(0, picked))
        padded_target.index_copy_(0, slot, target.index_select(0, picked))
        padded_weight.index_copy_(0, slot, row_weights.index_select(0, picked))
        block = weighted_normal_equations(padded.view(groups, width, size), padded_target.view(groups, width),
                                          padded_weight.view(groups, width))
        members = group_order[first:last]
        gram[members], linear[members], constant[members] = block
    return gram, linear, constant, rows


@dataclass
class NormalEquations:
    """Accumulated normal equations of a sparse weighted least-squares problem.

    Attributes:
        gram: ``(n, n)`` ``sum_i r_i a_i a_i^T`` (shared by the channels), or ``(C, n, n)``
            when the row weights differ per channel.
        rhs: ``(C, n)`` ``sum_i r_i t_ic a_i`` (``(n,)`` for one-dimensional targets).
        constant: ``(C,)`` ``1/2 sum_i r_i t_ic^2`` (``()`` for one-dimensional targets).
        rows: number of rows accumulated so far.
    """

    gram: Tensor
    rhs: Tensor
    constant: Tensor
    rows: int = 0

    @staticmethod
    def zeros(num_columns: int, channels: Optional[int] = None, *, per_channel_gram: bool = False,
              dtype: torch.dtype = torch.float64, device: Union[str, torch.device, None] = None
              ) -> "NormalEquations":
        """Empty accumulators; ``channels=None`` means one-dimensional targets."""
        shape = () if channels is None else (channels,)
        gram_shape = ((channels, num_columns, num_columns) if per_channel_gram and channels
                      else (num_columns, num_columns))
        return NormalEquations(gram=torch.zeros(gram_shape, dtype=dtype, device=device),
                               rhs=torch.zeros(shape + (num_columns,), dtype=dtype, device=device),
                               constant=torch.zeros(shape, dtype=dtype, device=device), rows=0)

    def channel_gram(self) -> Tensor:
        """``(C, n, n)`` Gram matrices, one per channel (a broadcast view when shared)."""
        channels = 1 if self.rhs.dim() == 1 else self.rhs.shape[0]
        if self.gram.dim() == 3:
            return self.gram
        return self.gram.unsqueeze(0).expand(channels, *self.gram.shape)


# Seed of the integer hash coefficients (fixed: the hash is an implementation detail).
_HASH_GENERATOR_SEED = 20181204


def _pattern_keys(column_indices: Tensor, num_columns: int, seed: int = _HASH_GENERATOR_SEED,
                  block_rows: int = 8192) -> Tensor:
    """Two independent random linear hashes of each row's index pattern, ``(N, S) -> (N, 2)``.

    The coefficients are integers below ``2^52 / (S n)``, so every key is an exact integer in
    float64: equal patterns give bit-equal keys, and two different patterns share both keys
    with probability about ``(S n / 2^52)^2`` (below 1e-21 for the basis design). Computed
    ``block_rows`` rows at a time so that the float64 copy of the indices stays in cache.
    """
    count, slots = column_indices.shape
    bound = max(2, int(2 ** 52 // (max(1, slots) * max(1, num_columns))))
    generator = torch.Generator().manual_seed(seed)
    coefficients = torch.randint(1, bound, (slots, 2), generator=generator, dtype=torch.int64)
    coefficients = coefficients.to(device=column_indices.device, dtype=torch.float64)
    keys = torch.empty(count, 2, dtype=torch.float64, device=column_indices.device)
    for start in range(0, count, block_rows):
        stop = min(count, start + block_rows)
        torch.mm(column_indices[start:stop].to(torch.float64), coefficients, out=keys[start:stop])
    return keys


def _accumulate_outer_products(equations: NormalEquations, indices: Tensor, values: Tensor, targets: Tensor,
                               weights: Tensor, chunk_rows: int = 1 << 14) -> None:
    """Scatter-add each row's ``r a a^T`` (generic path for rows without repeated patterns)."""
    size = equations.gram.shape[-1]
    flat_gram = equations.gram.view(-1)
    channels = targets.shape[1]
    rhs = equations.rhs.view(channels, size)
    for start in range(0, indices.shape[0], chunk_rows):
        index = indices[start:start + chunk_rows]
        block = values[start:start + chunk_rows]
        goals = targets[start:start + chunk_rows]
        weight = weights[start:start + chunk_rows].clamp_min(0)
        weighted = block * weight.unsqueeze(-1)
        keys = (index.unsqueeze(-1) * size + index.unsqueeze(-2)).reshape(-1)
        flat_gram.index_add_(0, keys, (weighted.unsqueeze(-1) * block.unsqueeze(-2)).reshape(-1))
        for channel in range(channels):
            rhs[channel].index_add_(0, index.reshape(-1), (weighted * goals[:, channel:channel + 1]).reshape(-1))
        equations.constant.view(channels).add_(0.5 * (weight.unsqueeze(-1) * goals * goals).sum(0))


def _check_columns(indices: Tensor, num_columns: int) -> None:
    if indices.numel():
        lowest, highest = torch.aminmax(indices)
        if int(lowest) < 0 or int(highest) >= num_columns:
            raise ValueError(f"column indices must lie in [0, {num_columns}), got [{int(lowest)}, {int(highest)}]")


def _accumulate_chunk(equations: NormalEquations, indices: Tensor, values: Tensor, targets: Tensor,
                      weights: Tensor, min_group_rows: int) -> None:
    """Add one chunk of rows to shared-Gram accumulators (``targets`` is ``(N, C)``).

    Rows are sorted by their pattern hash; each pattern occurring at least
    ``min_group_rows`` times is reduced by one ``(S + C) x (S + C)`` product of its rows of
    ``sqrt(r) [values | targets]`` (which gives the Gram block, the right-hand side and the
    squared targets at once) and scattered into the Gram matrix.
    """
    slots = indices.shape[1]
    size = equations.gram.shape[-1]
    channels = targets.shape[1]
    keys = _pattern_keys(indices, size)
    sorted_keys, order = torch.sort(keys[:, 0])
    _, counts = torch.unique_consecutive(sorted_keys, return_counts=True)
    ends = torch.cumsum(counts, 0)
    starts = ends - counts
    second = keys[:, 1][order]
    if not bool((second == torch.repeat_interleave(second[starts], counts)).all()):
        # Two patterns share the first key: take the generic path for this chunk.
        _check_columns(indices, size)
        _accumulate_outer_products(equations, indices, values, targets, weights)
        return
    patterns = indices.index_select(0, order[starts])
    _check_columns(patterns, size)  # every row equals its pattern's representative
    large = counts >= min_group_rows
    if bool(large.any()):
        large_order = order[torch.repeat_interleave(large, counts)] if not bool(large.all()) else order
        block = torch.cat([values, targets], dim=1).index_select(0, large_order)
        block.mul_(weights.index_select(0, large_order).clamp_min(0).sqrt().unsqueeze(-1))
        large_ends = torch.cumsum(counts[large], 0).tolist()
        large_starts = [0] + large_ends[:-1]
        local = torch.stack([block[a:b].T @ block[a:b] for a, b in zip(large_starts, large_ends)])
        # local: (U, S + C, S + C); scatter all patterns at once.
        kept = patterns[large]
        rows = kept.unsqueeze(-1).expand(-1, slots, slots)
        columns = kept.unsqueeze(-2).expand(-1, slots, slots)
        equations.gram.index_put_((rows.reshape(-1), columns.reshape(-1)),
                                  local[:, :slots, :slots].reshape(-1), accumulate=True)
        rhs = equations.rhs.view(channels, size)
        for channel in range(channels):
            rhs[channel].index_put_((kept.reshape(-1),), local[:, :slots, slots + channel].reshape(-1),
                                    accumulate=True)
        equations.constant.view(channels).add_(
            0.5 * torch.diagonal(local[:, slots:, slots:], dim1=-2, dim2=-1).sum(0))
    if not bool(large.all()):
        small_rows = order[~torch.repeat_interleave(large, counts)]
        _accumulate_outer_products(equations, indices[small_rows], values[small_rows], targets[small_rows],
                                   weights[small_rows])


def accumulate_normal_equations(column_indices: Tensor, values: Tensor, targets: Tensor,
                                row_weights: Optional[Tensor], num_columns: int, *,
                                out: Optional[NormalEquations] = None, chunk_size: int = 1 << 16,
                                dtype: torch.dtype = torch.float64, min_group_rows: int = 32
                                ) -> NormalEquations:
    """Accumulate ``sum_i r_i a_i a_i^T`` and ``sum_i r_i t_i a_i`` from sparse rows, in chunks.

    Row ``i`` has ``S`` non-zeros ``values[i, s]`` at columns ``column_indices[i, s]``
    (repeated columns within a row add up). Rows are processed ``chunk_size`` at a time, so
    memory stays ``O(chunk_size * S)`` however many rows there are; call repeatedly with
    ``out=`` to stream more rows than fit in memory. Rows sharing a column pattern (as the
    Cook-Torrance design rows of one half-angle bin do) are grouped with an exact-integer hash
    (verified) and reduced with one small matrix product per pattern; rows whose pattern
    occurs fewer than ``min_group_rows`` times in a chunk go through a scatter-add of their
    outer products.

    Args:
        column_indices: ``(N, S)`` long, column of each non-zero, in ``[0, num_columns)``.
        values: ``(N, S)`` the non-zeros.
        targets: ``(N,)`` or ``(N, C)`` targets (one column per colour channel).
        row_weights: ``(N,)`` non-negative weights shared by the channels, ``(N, C)``
            per-channel weights (then one Gram matrix per channel), or None for 1; negative
            weights count as 0.
        num_columns: ``n``, the number of unknowns.
        out: accumulators to add to (from a previous call or ``NormalEquations.zeros``).
        chunk_size: rows per chunk.
        dtype: accumulation dtype (float64 recommended for millions of rows).
        min_group_rows: smallest pattern count handled by a matrix product.
    Returns:
        The ``NormalEquations`` (``out`` updated in place when given).
    """
    if column_indices.dim() != 2 or values.shape != column_indices.shape:
        raise ValueError(f"column_indices and values must both be (N, S), got "
                         f"{tuple(column_indices.shape)} and {tuple(values.shape)}")
    count = column_indices.shape[0]
    one_dimensional = targets.dim() == 1
    targets2 = targets.unsqueeze(-1) if one_dimensional else targets
    if targets2.shape[0] != count:
        raise ValueError(f"targets must have N = {count} rows, got {tuple(targets.shape)}")
    channels = targets2.shape[1]
    device = values.device
    if row_weights is None:
        row_weights = torch.ones(count, dtype=dtype, device=device)
    per_channel = row_weights.dim() == 2
    if out is None:
        out = NormalEquations.zeros(num_columns, None if one_dimensional else channels,
                                    per_channel_gram=per_channel and not one_dimensional,
                                    dtype=dtype, device=device)
    if per_channel:
        if row_weights.shape != (count, channels):
            raise ValueError(f"per-channel row_weights must be (N, C) = ({count}, {channels})")
        # One shared-Gram accumulation per channel, into that channel's slices.
        for channel in range(channels):
            view = NormalEquations(gram=out.gram[channel] if out.gram.dim() == 3 else out.gram,
                                   rhs=out.rhs.view(channels, num_columns)[channel],
                                   constant=out.constant.view(channels)[channel])
            accumulate_normal_equations(column_indices, values, targets2[:, channel], row_weights[:, channel],
                                        num_columns, out=view, chunk_size=chunk_size, dtype=dtype,
                                        min_group_rows=min_group_rows)
        out.rows += count
        return out
    for start in range(0, count, chunk_size):
        stop = min(count, start + chunk_size)
        _accumulate_chunk(out, column_indices[start:stop].to(torch.long),
                          values[start:stop].to(dtype), targets2[start:stop].to(dtype),
                          row_weights[start:stop].to(dtype), min_group_rows)
    out.rows += count
    return out


# ----------------------------------------------------------------------------------------
# Face polishers: exact minimisers on the face of the current iterate
# ----------------------------------------------------------------------------------------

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


# ----------------------------------------------------------------------------------------
# Public problem-level solvers
# ----------------------------------------------------------------------------------------

def least_squares_objective(design: Tensor, target: Tensor, row_weights: Optional[Tensor], x: Tensor) -> Tensor:
    """``1/2 sum_k r_k (q_k . x - t_k)^2`` per problem from residuals (no cancellation).

    ``design (P, K, n), target (P, K), row_weights (P, K) or None, x (P, n) -> (P,)``.
    """
    residual = torch.einsum("pkn,pn->pk", design, x) - target
    squared = residual * residual
    if row_weights is not None:
        squared = squared * row_weights
    return 0.5 * squared.sum(-1)


def _solver_options(tol: float, max_iter: int, check_every: int, metric: Union[str, Tensor, None],
                    objective_tol: Optional[float]) -> dict:
    return {"tol": tol, "max_iter": max_iter, "check_every": check_every, "metric": metric,
            "objective_tol": objective_tol}


SIMPLEX_METHODS = ("active_set", "fista")


def _check_simplex_method(method: str) -> None:
    if method not in SIMPLEX_METHODS:
        raise ValueError(f"method must be one of {', '.join(SIMPLEX_METHODS)}, got {method!r}")


def _simplex_by_active_set(gram: Tensor, linear: Tensor, constant: Optional[Tensor], initial: Optional[Tensor],
                           fallback_options: dict, polish: bool) -> QuadraticProgramResult:
    """``simplex_active_set``, then FISTA (with polish) for any problem it left unconverged.

    ``residual`` is the relative KKT residual (``simplex_kkt_residual``) of every answer;
    ``iterations`` counts face solves plus the fallback's gradient iterations;
    ``objective_stalled`` is the fallback's; ``lipschitz`` is NaN (no gradient steps).
    """
    active = simplex_active_set(gram, linear, initial=initial)
    solution, iterations, converged = active.solution, active.rounds.clone(), active.converged.clone()
    stalled = torch.zeros_like(converged)
    if not bool(converged.all()):            # capped, or non-finite data (whose answer is NaN)
        rows = torch.nonzero(~converged).flatten()
        finite = torch.isfinite(solution[rows]).all(-1)
        uniform = torch.full_like(solution[rows], 1.0 / solution.shape[-1])
        fallback = accelerated_projected_gradient(
            gram[rows], linear[rows], project_simplex, constant=None if constant is None else constant[rows],
            initial=choose_rows(finite, solution[rows], uniform),
            polish=polish_simplex_face if polish else None, **fallback_options)
        solution = solution.clone()
        solution[rows] = fallback.solution
        iterations[rows] += fallback.iterations
        converged[rows] = fallback.converged
        stalled[rows] = fallback.objective_stalled
    lipschitz = torch.full_like(solution[:, 0], float("nan"))
    return QuadraticProgramResult(solution=solution, iterations=iterations, converged=converged,
                                  residual=simplex_kkt_residual(gram, linear, solution),
                                  objective=quadratic_objective(gram, linear, solution, constant),
                                  objective_stalled=stalled, lipschitz=lipschitz)


def simplex_quadratic_program(gram: Tensor, linear: Tensor, constant: Optional[Tensor] = None, *,
                              initial: Optional[Tensor] = None, method: str = "active_set", tol: float = 1e-10,
                              max_iter: int = 3000, check_every: int = 10, polish: bool = True,
                              metric: Union[str, Tensor, None] = "jacobi",
                              objective_tol: Optional[float] = None) -> QuadraticProgramResult:
    """``min 1/2 w^T A w - b^T w + c`` over the simplex, batched: ``(P, B, B), (P, B) -> (P, B)``.

    ``method``: ``"active_set"`` (default: ``simplex_active_set``, exact, no gradient
    iterations; any problem it leaves unconverged goes on to FISTA) or ``"fista"``
    (accelerated projected gradient, polished at each check when ``polish``). ``tol``,
    ``max_iter``, ``check_every``, ``metric`` and ``objective_tol`` are FISTA's, so they
    apply to ``"fista"`` and to the active-set fallback. Problems whose Gram matrix is zero
    (no data) get the uniform point and ``no_data = True``.
    """
    _check_simplex_method(method)
    options = _solver_options(tol, max_iter, check_every, metric, objective_tol)
    if method == "active_set":
        result = _simplex_by_active_set(gram, linear, constant, initial, options, polish)
    else:
        result = accelerated_projected_gradient(
            gram, linear, project_simplex, constant=constant, initial=initial,
            polish=polish_simplex_face if polish else None, **options)
    no_data = torch.diagonal(gram, dim1=-2, dim2=-1).abs().amax(-1) == 0
    if bool(no_data.any()):
        uniform = torch.full_like(result.solution, 1.0 / gram.shape[-1])
        result.solution = torch.where(no_data.unsqueeze(-1), uniform, result.solution)
    result.no_data = no_data
    return result


def simplex_least_squares(design: Tensor, target: Tensor, row_weights: Optional[Tensor] = None, *,
                          initial: Optional[Tensor] = None, method: str = "active_set", tol: float = 1e-10,
                          max_iter: int = 3000,
                          check_every: int = 10, polish: bool = True,
                          metric: Union[str, Tensor, None] = "jacobi",
                          objective_tol: Optional[float] = None) -> QuadraticProgramResult:
    """Per-problem simplex-constrained weighted least squares (the basis-weight QP).

    ``min_w 1/2 sum_k r_pk (q_pk . w - t_pk)^2  s.t. w >= 0, sum_b w_b = 1``, for every ``p``.

    Args:
        design: ``(P, K, B)`` rows ``q_pk`` (basis BRDF values of observation ``k`` of vertex
            ``p``); ragged problems are padded with rows of weight 0 (finite values).
        target: ``(P, K)`` targets ``t_pk``.
        row_weights: ``(P, K)`` non-negative weights ``r_pk`` (visibility x cos x sin); None = 1.
        initial: optional ``(P, B)`` warm start (e.g. the previous alternation's weights).
        method: ``"active_set"`` (default, exact; FISTA for any problem it leaves unconverged)
            or ``"fista"``; see ``simplex_quadratic_program``. The options below are FISTA's.
        tol: relative fixed-point residual at which a problem stops.
        max_iter: iteration cap per problem.
        check_every: iterations between checks / polishing / compaction.
        polish: propose the exact minimiser on the current support at each check.
        metric: ``"jacobi"`` (diagonal preconditioning, default), ``None``, or ``(P, B)``.
        objective_tol: relative objective change treated as stagnation (default ``8 eps``).
    Returns:
        ``QuadraticProgramResult``: ``solution (P, B)``, per-problem ``iterations``,
        ``converged``, ``residual``, ``objective`` (the weighted least-squares value),
        ``no_data`` (problems without any positive-weight row: uniform weights).
    """
    _check_simplex_method(method)
    gram, linear, constant = weighted_normal_equations(design, target, row_weights)
    return simplex_quadratic_program(gram, linear, constant, initial=initial, method=method, tol=tol,
                                     max_iter=max_iter,
                                     check_every=check_every, polish=polish, metric=metric,
                                     objective_tol=objective_tol)


def ragged_simplex_least_squares(design: Tensor, target: Tensor, row_weights: Optional[Tensor], group: Tensor,
                                 num_groups: int, *, initial: Optional[Tensor] = None,
                                 method: str = "active_set", tol: float = 1e-10, max_iter: int = 3000,
                                 check_every: int = 10, polish: bool = True,
                                 metric: Union[str, Tensor, None] = "jacobi",
                                 objective_tol: Optional[float] = None) -> QuadraticProgramResult:
    """``simplex_least_squares`` for ragged packed rows: one problem per group.

    Args:
        design: ``(N, B)`` rows of all vertices, packed in any order.
        target: ``(N,)`` targets.
        row_weights: ``(N,)`` non-negative weights (None = 1).
        group: ``(N,)`` long vertex index of each row, sorted or not, in ``[0, num_groups)``.
        num_groups: ``G``, the number of problems.
        (other arguments as in ``simplex_least_squares``)
    Returns:
        ``QuadraticProgramResult`` with ``solution (G, B)``; groups with no positive-weight
        row get the uniform point and ``no_data = True``.
    """
    _check_simplex_method(method)
    gram, linear, constant, rows = ragged_normal_equations(design, target, row_weights, group, num_groups)
    result = simplex_quadratic_program(gram, linear, constant, initial=initial, method=method, tol=tol,
                                       max_iter=max_iter,
                                       check_every=check_every, polish=polish, metric=metric,
                                       objective_tol=objective_tol)
    no_data = rows == 0
    uniform = torch.full_like(result.solution, 1.0 / design.shape[-1])
    result.solution = torch.where(no_data.unsqueeze(-1), uniform, result.solution)
    result.no_data = no_data | result.no_data
    return result


def nonnegative_least_squares(design: Tensor, target: Tensor, row_weights: Optional[Tensor] = None, *,
                              initial: Optional[Tensor] = None, tol: float = 1e-10, max_iter: int = 5000,
                              check_every: int = 10, polish: bool = True,
                              metric: Union[str, Tensor, None] = "jacobi",
                              objective_tol: Optional[float] = None) -> QuadraticProgramResult:
    """Per-problem non-negative weighted least squares ``min 1/2 sum_k r_k (q_k . x - t_k)^2, x >= 0``.

    Args:
        design: ``(P, K, n)``; target: ``(P, K)``; row_weights: ``(P, K)`` or None.
        (other arguments as in ``simplex_least_squares``)
    Returns:
        ``QuadraticProgramResult`` with ``solution (P, n)``.
    """
    gram, linear, constant = weighted_normal_equations(design, target, row_weights)
    result = accelerated_projected_gradient(
        gram, linear, project_nonnegative, constant=constant, initial=initial,
        polish=polish_orthant_face if polish else None,
        **_solver_options(tol, max_iter, check_every, metric, objective_tol))
    result.no_data = torch.diagonal(gram, dim1=-2, dim2=-1).abs().amax(-1) == 0
    return result


def partial_simplex_kkt_residual(gram: Tensor, linear: Tensor, x: Tensor, simplex_size: int) -> Tensor:
    """Relative KKT residual of points whose first ``simplex_size`` coordinates lie on the
    simplex and whose others are non-negative: the larger of ``simplex_kkt_residual`` of the
    simplex block (with the gradient of the whole problem) and ``|min(x_d, g_d)|`` of the rest,
    over ``max|A| (1 + max x) + max|b|``. ``(P, n, n), (P, n), (P, n) -> (P,)``."""
    gradient = batched_matvec(gram, x) - linear
    w, g = x[:, :simplex_size], gradient[:, :simplex_size]
    level = (g * w).sum(-1, keepdim=True) / w.sum(-1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)
    natural = torch.minimum(w, g - level).abs().amax(-1)
    if x.shape[1] > simplex_size:
        natural = torch.maximum(natural, torch.minimum(x[:, simplex_size:], gradient[:, simplex_size:]).abs().amax(-1))
    largest = torch.maximum(gram.amax(dim=(-2, -1)), -gram.amin(dim=(-2, -1)))
    magnitude = largest * (1 + x.abs().amax(-1)) + linear.abs().amax(-1)
    return natural / magnitude.clamp_min(torch.finfo(x.dtype).tiny)


def partial_simplex_quadratic_program(gram: Tensor, linear: Tensor, simplex_size: int,
                                      constant: Optional[Tensor] = None, *, initial: Optional[Tensor] = None,
                                      max_rounds: Optional[int] = None) -> QuadraticProgramResult:
    """``min 1/2 x^T A x - b^T x + c`` with ``x = [w; d]``, ``w`` (the first ``simplex_size``
    coordinates) on the simplex and ``d >= 0``, batched: ``(P, n, n), (P, n) -> (P, n)``.

    The free part is eliminated exactly: for a set F of free ``d`` coordinates (the others
    held at 0), ``d_F = A_FF^-1 (b_F - A_Fw w)`` and ``w`` solves the Schur-complement QP
    ``min 1/2 w^T (A_ww - A_wF A_FF^-1 A_Fw) w - (b_w - A_wF A_FF^-1 b_F)^T w`` on the simplex,
    by :func:`simplex_active_set` (exact). An active set on ``d`` follows: coordinates that
    come out negative are held at 0, held ones whose gradient is negative are freed, until
    nothing changes (at most ``max_rounds``, default ``2 (n - simplex_size) + 2``). ``A_FF``
    gets a ridge of ``64 eps mean(diag A)`` (a ``d`` no row touches stays 0). ``residual`` is
    :func:`partial_simplex_kkt_residual`; ``converged`` says it is at most ``1e-9``.
    """
    problems, size = linear.shape
    free_size = size - simplex_size
    if not 0 < simplex_size <= size:
        raise ValueError(f"simplex_size must be in 1..{size}, got {simplex_size}")
    if free_size == 0:
        return simplex_quadratic_program(gram, linear, constant, initial=initial)
    dtype = gram.dtype
    ridge = (64 * torch.finfo(dtype).eps * _mean_diagonal(gram)).view(-1, 1, 1)
    threshold = 64 * torch.finfo(dtype).eps * (gram.abs().amax(dim=(-2, -1)) + linear.abs().amax(-1))
    eye = torch.eye(free_size, dtype=dtype, device=gram.device)
    free = torch.ones(problems, free_size, dtype=torch.bool, device=gram.device)
    w = torch.zeros(problems, simplex_size, dtype=dtype, device=gram.device)
    d = torch.zeros(problems, free_size, dtype=dtype, device=gram.device)
    start = None if initial is None else initial[:, :simplex_size].to(dtype)
    max_rounds = 2 * free_size + 2 if max_rounds is None else max_rounds
    rounds = torch.zeros(problems, dtype=torch.long, device=gram.device)
    index = torch.arange(problems, device=gram.device)   # the problems whose free set changed
    for _ in range(max_rounds):
        g_, b_, free_ = gram[index], linear[index], free[index]
        a_ww, a_wd = g_[:, :simplex_size, :simplex_size], g_[:, :simplex_size, simplex_size:]
        a_dd, b_w, b_d = g_[:, simplex_size:, simplex_size:], b_[:, :simplex_size], b_[:, simplex_size:]
        mask = free_.to(dtype)
        inner = a_dd * (mask.unsqueeze(-1) * mask.unsqueeze(-2)) + torch.diag_embed(1 - mask) + ridge[index] * eye
        coupling = a_wd * mask.unsqueeze(-2)                                   # (P, S, D), held columns 0
        solved = torch.linalg.solve(inner, torch.cat([coupling.transpose(1, 2), (b_d * mask).unsqueeze(-1)], -1))
        schur = a_ww - coupling @ solved[..., :simplex_size]
        schur = 0.5 * (schur + schur.transpose(1, 2))
        reduced = b_w - (coupling @ solved[..., simplex_size:])[..., 0]
        w_ = simplex_active_set(schur, reduced, initial=None if start is None else start[index]).solution
        d_ = (solved[..., simplex_size:] - solved[..., :simplex_size] @ w_.unsqueeze(-1))[..., 0] * mask
        gradient = (a_wd.transpose(1, 2) @ w_.unsqueeze(-1))[..., 0] + batched_matvec(a_dd, d_) - b_d
        hold = free_ & (d_ < 0)
        release = ~free_ & (gradient < -threshold[index].unsqueeze(-1))
        changed = (hold | release).any(-1)
        w[index], d[index] = w_, d_
        free[index] = (free_ & ~hold) | release
        rounds[index] += changed.long()
        start = w
        index = index[changed]
        if index.numel() == 0:
            break
    solution = torch.cat([w, d.clamp_min(0)], dim=-1)
    residual = partial_simplex_kkt_residual(gram, linear, solution, simplex_size)
    no_data = torch.diagonal(gram, dim1=-2, dim2=-1).abs().amax(-1) == 0
    return QuadraticProgramResult(solution=solution, iterations=rounds, converged=residual <= 1e-9,
                                  residual=residual, objective=quadratic_objective(gram, linear, solution, constant),
                                  objective_stalled=torch.zeros_like(no_data),
                                  lipschitz=torch.full_like(solution[:, 0], float("nan")), no_data=no_data)


def basis_least_squares(gram: Tensor, rhs: Tensor, cutoff_index: Optional[int], *, num_bases: int,
                        constant: Optional[Tensor] = None, initial: Optional[Tensor] = None,
                        tol: float = 1e-10, max_iter: int = 20000, check_every: int = 25,
                        polish: bool = True, polish_rounds: int = 64, metric: Union[str, Tensor, None] = "jacobi",
                        objective_tol: Optional[float] = None) -> QuadraticProgramResult:
    """The basis-BRDF QP, one problem per colour channel.

    ``min_f 1/2 f^T A_c f - b_c^T f + const_c`` over stacked coefficient vectors
    ``f = [f_1, .., f_B]``, ``f_b = [rho_d, D_1..D_M]`` with ``rho_d >= 0``,
    ``D_1 >= .. >= D_M >= 0`` and ``D_j = 0`` for ``j >= cutoff_index`` (0-based NDF index).

    Args:
        gram: ``(C, n, n)`` or shared ``(n, n)``, ``n = B * (M + 1)``
            (``accumulate_normal_equations``; column ``b * (M + 1)`` is basis ``b``'s diffuse
            term, columns ``b * (M + 1) + 1 + j`` its NDF bin ``j``).
        rhs: ``(C, n)`` right-hand sides.
        cutoff_index: first NDF bin forced to zero (e.g. the bin of 60 degrees); None for none.
        num_bases: ``B``.
        constant: optional ``(C,)`` ``1/2 sum r t^2`` so that ``objective`` is the weighted
            least-squares value.
        initial: optional ``(C, n)`` warm start.
        (tol, max_iter, check_every, polish, metric, objective_tol as in
        ``simplex_least_squares``; the polish is ``refine_basis_active_set`` with
        ``polish_rounds`` rounds per check.)
    Returns:
        ``QuadraticProgramResult`` with ``solution (C, n)``; reshape to ``(C, B, M + 1)``.
    """
    if rhs.dim() == 1:
        rhs = rhs.unsqueeze(0)
    channels, size = rhs.shape
    if size % num_bases:
        raise ValueError(f"n = {size} is not a multiple of num_bases = {num_bases}")
    if gram.dim() == 2:
        gram = gram.unsqueeze(0).expand(channels, size, size)
    if gram.shape != (channels, size, size):
        raise ValueError(f"gram must be (C, n, n) = {(channels, size, size)} or (n, n), got {tuple(gram.shape)}")
    components = basis_components(gram, num_bases)
    if any(len(groups) > 1 for groups in components):  # separable: smaller problems, same minimiser
        return _basis_least_squares_by_component(gram, rhs, cutoff_index, components, constant, initial, tol,
                                                 max_iter, check_every, polish, polish_rounds, metric,
                                                 objective_tol)
    return _basis_least_squares_joint(gram, rhs, cutoff_index, num_bases, constant, initial, tol, max_iter,
                                      check_every, polish, polish_rounds, metric, objective_tol)


def basis_components(gram: Tensor, num_bases: int) -> list:
    """Per problem, the groups of bases the QP couples: bases ``b`` and ``b'`` are coupled when
    their block of ``gram`` ``(P, n, n)`` has a nonzero entry (some observation sees both,
    e.g. a vertex blending them), and a group is a connected component of that graph (sorted
    lists of basis indices). One-hot weights (the K-means start) give ``B`` groups of one."""
    problems, size, _ = gram.shape
    coefficients = size // num_bases
    coupled = (gram.reshape(problems, num_bases, coefficients, num_bases, coefficients) != 0).any(4).any(2)
    components = []
    for links in coupled.cpu().numpy():
        unseen, parts = set(range(num_bases)), []
        while unseen:
            stack, part = [min(unseen)], set()
            while stack:
                basis = stack.pop()
                if basis in part:
                    continue
                part.add(basis)
                stack.extend(int(b) for b in links[basis].nonzero()[0] if b not in part)
            unseen -= part
            parts.append(sorted(part))
        components.append(parts)
    return components


def _basis_least_squares_by_component(gram: Tensor, rhs: Tensor, cutoff_index: Optional[int], components: list,
                                      constant: Optional[Tensor], initial: Optional[Tensor], tol: float,
                                      max_iter: int, check_every: int, polish: bool, polish_rounds: int, metric,
                                      objective_tol) -> QuadraticProgramResult:
    """The basis QP solved as independent problems, one per group of coupled bases (the
    objective separates over them, and so does the constraint set, basis by basis); groups of
    the same size are solved as one batch. Per problem the result reports the sum of the
    groups' objectives, the worst residual, the most iterations and whether all converged."""
    channels, size = rhs.shape
    coefficients = size // sum(len(part) for part in components[0])
    pieces = [(channel, part) for channel, parts in enumerate(components) for part in parts]
    solution = torch.zeros_like(rhs)
    iterations = torch.zeros(channels, dtype=torch.long, device=rhs.device)
    converged = torch.ones(channels, dtype=torch.bool, device=rhs.device)
    stalled = torch.zeros(channels, dtype=torch.bool, device=rhs.device)
    residual = torch.zeros(channels, dtype=rhs.dtype, device=rhs.device)
    objective = torch.zeros(channels, dtype=rhs.dtype, device=rhs.device) if constant is None else \
        constant.to(rhs).reshape(-1).expand(channels).clone()
    lipschitz = torch.zeros(channels, dtype=rhs.dtype, device=rhs.device)
    arange = torch.arange(coefficients, device=rhs.device)
    for count in sorted({len(part) for _, part in pieces}):
        batch = [(channel, part) for channel, part in pieces if len(part) == count]
        which = torch.tensor([channel for channel, _ in batch], device=rhs.device)
        columns = torch.stack([(torch.tensor(part, device=rhs.device).unsqueeze(-1) * coefficients + arange).reshape(-1)
                               for _, part in batch])
        sub_gram = gram[which.unsqueeze(-1).unsqueeze(-1), columns.unsqueeze(-1), columns.unsqueeze(1)]
        def part_of(values):  # the batch's columns of a (P, n) tensor (None and names pass through)
            return torch.gather(values.expand_as(rhs)[which], 1, columns) if isinstance(values, Tensor) else values
        result = _basis_least_squares_joint(sub_gram, part_of(rhs), cutoff_index, count, None, part_of(initial), tol,
                                            max_iter, check_every, polish, polish_rounds, part_of(metric),
                                            objective_tol)
        solution[which.unsqueeze(-1), columns] = result.solution
        iterations.scatter_reduce_(0, which, result.iterations, "amax")
        converged.scatter_reduce_(0, which, result.converged, "amin")
        stalled.scatter_reduce_(0, which, result.objective_stalled, "amax")
        residual.scatter_reduce_(0, which, result.residual, "amax")
        lipschitz.scatter_reduce_(0, which, result.lipschitz, "amax")
        objective.index_add_(0, which, result.objective)
    return QuadraticProgramResult(solution=solution, iterations=iterations, converged=converged, residual=residual,
                                  objective=objective, objective_stalled=stalled, lipschitz=lipschitz)


def _basis_least_squares_joint(gram: Tensor, rhs: Tensor, cutoff_index: Optional[int], num_bases: int,
                               constant: Optional[Tensor], initial: Optional[Tensor], tol: float, max_iter: int,
                               check_every: int, polish: bool, polish_rounds: int, metric, objective_tol
                               ) -> QuadraticProgramResult:
    """``basis_least_squares`` of ``(P, n, n)`` Grams as one batch of ``P`` problems."""
    channels, size = rhs.shape
    coefficients = size // num_bases

    def project(z: Tensor, metric: Optional[Tensor] = None) -> Tensor:
        shape = (z.shape[0], num_bases, coefficients)
        projected = project_basis_coefficients(z.reshape(shape), cutoff_index,
                                               metric=None if metric is None else metric.reshape(shape))
        return projected.reshape(z.shape)

    def polish_face(gram_: Tensor, linear_: Tensor, x: Tensor) -> Tensor:
        return refine_basis_active_set(gram_, linear_, x, num_bases, cutoff_index, rounds=polish_rounds)

    if constant is not None:
        constant = constant.reshape(-1).expand(channels)
    return accelerated_projected_gradient(
        gram.contiguous(), rhs, project, constant=constant, initial=initial,
        polish=polish_face if polish else None,
        **_solver_options(tol, max_iter, check_every, metric, objective_tol))
