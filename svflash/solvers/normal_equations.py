"""Normal equations of weighted least squares: the Gram matrix, right-hand side and constant.

The reflectance problems are small QPs over many rows; this module reduces the rows to
their Gram form ``1/2 x^T A x - b^T x + c`` (``A = sum_k r_k q_k q_k^T``,
``b = sum_k r_k t_k q_k``, ``c = 1/2 sum_k r_k t_k^2``), batched, without a Python loop over
problems:

- ``weighted_normal_equations``: padded ``(P, K, n)`` designs (rows of weight 0 are padding);
- ``ragged_normal_equations``: ragged packed rows with a group index (one problem per group);
- ``accumulate_normal_equations`` into ``NormalEquations``: sparse rows (a few non-zeros per
  row, as the basis-BRDF design rows), streamed in chunks, with rows that share a column
  pattern reduced by one small matrix product per pattern.

The solvers that take these Gram forms are in ``least_squares``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch
from torch import Tensor

__all__ = [
    "NormalEquations",
    "weighted_normal_equations",
    "ragged_normal_equations",
    "accumulate_normal_equations",
]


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
