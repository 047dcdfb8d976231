"""The reflectance least-squares problems, as batched constrained QPs solved by FISTA.

Problem-level entry points (all batched, no Python loop over problems):

- ``simplex_least_squares``: per vertex ``min 1/2 sum_k r_k (q_k . w - t_k)^2`` over the
  simplex, from padded ``(P, K, B)`` designs (rows of weight 0 are padding);
- ``ragged_simplex_least_squares``: the same from ragged packed rows with a group index;
- ``nonnegative_least_squares``: the same over the orthant;
- ``partial_simplex_quadratic_program``: a simplex block and a non-negative rest;
- ``basis_least_squares``: the basis-BRDF QP per colour channel over stacked coefficient
  vectors ``[rho_d, D_1..D_M]`` of ``B`` bases (non-negative diffuse, monotone NDF with a
  cut-off), from Gram matrices built by ``accumulate_normal_equations`` out of sparse rows.

The Gram forms come from ``normal_equations``; the face polishers from ``face_polish``.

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

from typing import Optional, Union

import torch
from torch import Tensor

from .active_set import simplex_active_set, simplex_kkt_residual
from .face_polish import _mean_diagonal, polish_orthant_face, polish_simplex_face, refine_basis_active_set
from .fista import (
    QuadraticProgramResult,
    accelerated_projected_gradient,
    batched_matvec,
    choose_rows,
    quadratic_objective,
)
from .normal_equations import ragged_normal_equations, weighted_normal_equations
from .projections import project_basis_coefficients, project_nonnegative, project_simplex

__all__ = [
    "simplex_quadratic_program",
    "simplex_least_squares",
    "ragged_simplex_least_squares",
    "nonnegative_least_squares",
    "basis_least_squares",
    "least_squares_objective",
]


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
