"""Batched accelerated projected gradient (FISTA with adaptive restart) for convex QPs.

Solves, for every problem ``p`` of a batch at once,

    minimise  f_p(x) = 1/2 x^T A_p x - b_p^T x + c_p   over  x in C_p

where ``A_p`` is symmetric positive semi-definite (a Gram matrix) and ``C_p`` is a closed
convex set given by its (exact) projection. The method:

- FISTA (Beck & Teboulle 2009) in the metric of an optional diagonal preconditioner ``D``
  (Jacobi by default: ``D = diag(A)``), so a step is ``x+ = P_D(y - D^-1 grad f(y) / L)``;
- step ``1/L`` from a Lipschitz bound of ``D^-1/2 A D^-1/2`` per problem: a few power
  iterations times a safety factor, capped by the Gershgorin bound (rigorous), and guarded in
  every iteration by the exact curvature test ``d^T A d <= L d^T D d`` on the step just taken
  (a failed test doubles ``L`` and rejects the step);
- adaptive restart (O'Donoghue & Candes 2015): a step that raises the objective is rejected
  and the momentum reset (function scheme); momentum that points against the step is reset
  (gradient scheme);
- one matrix-vector product per iteration (``A y`` is recombined from ``A x`` of the last two
  iterates);
- an optional ``polish`` hook, called at the convergence checks, that proposes a point (e.g.
  the exact minimiser on the face identified so far); it is projected and kept where it
  lowers the objective;
- per-problem stopping on the relative fixed-point residual
  ``||x - P_D(x - D^-1 grad f(x) / L)||_D / max(||x||_D, ||D^-1 b||_D / L)``
  or on the relative objective change over a check window; converged problems leave the
  working set (the working tensors are compacted), so they cost nothing afterwards.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Union

import torch
from torch import Tensor

__all__ = ["QuadraticProgramResult", "accelerated_projected_gradient", "quadratic_objective",
           "lipschitz_bound", "jacobi_metric", "batched_matvec", "choose_rows"]

Projection = Callable[..., Tensor]
Polisher = Callable[[Tensor, Tensor, Tensor], Tensor]


@dataclass
class QuadraticProgramResult:
    """What a batched QP solve returns; ``P`` problems of ``n`` unknowns.

    Attributes:
        solution: ``(P, n)`` the minimisers (feasible: the output of the projection).
        iterations: ``(P,)`` long, gradient iterations spent on each problem (for the simplex
            solvers' default ``method="active_set"``: face solves, plus the iterations of
            any FISTA fallback).
        converged: ``(P,)`` bool, stopped on the residual or the objective criterion.
        residual: ``(P,)`` final relative fixed-point (projected-gradient) residual (for
            ``method="active_set"``: the relative KKT residual, ``simplex_kkt_residual``).
        objective: ``(P,)`` final objective ``1/2 x^T A x - b^T x + c``.
        objective_stalled: ``(P,)`` bool, stopped because the objective stopped changing
            (within ``objective_tol``) rather than on the residual.
        lipschitz: ``(P,)`` the step constants ``L`` used at the end (NaN for
            ``method="active_set"``, which takes no gradient steps).
        no_data: ``(P,)`` bool or None; set by the least-squares front ends for problems that
            had no observation with positive weight (their solution is the default point).
    """

    solution: Tensor
    iterations: Tensor
    converged: Tensor
    residual: Tensor
    objective: Tensor
    objective_stalled: Tensor
    lipschitz: Tensor
    no_data: Optional[Tensor] = None

    def summary(self) -> dict:
        """Plain-number digest (for logs): counts, worst residual, iteration statistics."""
        iterations = self.iterations.to(torch.float64)
        return {
            "problems": int(self.solution.shape[0]),
            "converged": int(self.converged.sum()),
            "objective_stalled": int(self.objective_stalled.sum()),
            "max_residual": float(self.residual.max()) if self.residual.numel() else 0.0,
            "median_iterations": float(iterations.median()) if iterations.numel() else 0.0,
            "max_iterations": int(self.iterations.max()) if self.iterations.numel() else 0,
            "mean_iterations": float(iterations.mean()) if iterations.numel() else 0.0,
        }


def batched_matvec(matrix: Tensor, vector: Tensor) -> Tensor:
    """``(P, n, n) x (P, n) -> (P, n)``.

    Small products use a plain multiply-sum (serial on the CPU, so no thread-pool wake-up per
    call, which costs milliseconds on a loaded machine); larger ones use einsum (batched GEMV).
    """
    if matrix.numel() <= (1 << 15):
        return (matrix * vector.unsqueeze(-2)).sum(-1)
    return torch.einsum("pij,pj->pi", matrix, vector)


def quadratic_objective(gram: Tensor, linear: Tensor, x: Tensor, constant: Optional[Tensor] = None,
                        gram_x: Optional[Tensor] = None) -> Tensor:
    """``1/2 x^T A x - b^T x + c`` per problem: ``(P, n, n), (P, n), (P, n) -> (P,)``."""
    if gram_x is None:
        gram_x = batched_matvec(gram, x)
    value = ((0.5 * gram_x - linear) * x).sum(-1)
    return value if constant is None else value + constant


def jacobi_metric(gram: Tensor, relative_floor: float = 1e-8) -> Tensor:
    """Diagonal preconditioner ``diag(A)``, floored, ``(P, n, n) -> (P, n)``.

    Entries below ``relative_floor * max(diag)`` are raised to it (barely observed unknowns:
    a smaller metric would amplify the rounding noise of their gradients in the steps and the
    residual); a problem whose diagonal is all zero (no data) gets the identity metric.
    """
    diagonal = torch.diagonal(gram, dim1=-2, dim2=-1).clamp_min(0)
    largest = diagonal.amax(dim=-1, keepdim=True)
    metric = torch.maximum(diagonal, largest * relative_floor)
    return torch.where(largest > 0, metric, torch.ones_like(metric))


def lipschitz_bound(gram: Tensor, metric: Optional[Tensor] = None, *, power_iterations: int = 8,
                    safety: float = 1.1) -> Tensor:
    """Step constant ``L >= lambda_max(D^-1/2 A D^-1/2)`` (approximately), ``(P,)``.

    ``min(safety * power-iteration estimate, Gershgorin bound)``; the power iteration on
    ``D^-1/2 A D^-1/2`` starts from the normalised all-ones vector (positive, close to the Perron
    vector of the non-negative Gram matrices of reflectance designs). The solver's curvature
    test catches an underestimate.
    A problem with a zero matrix gets ``L = 1``.
    """
    dtype = gram.dtype
    if metric is None:
        scale = torch.ones(gram.shape[:-1], dtype=dtype, device=gram.device)
    else:
        scale = metric.rsqrt()
    scaled = gram * scale.unsqueeze(-1) * scale.unsqueeze(-2)
    gershgorin = scaled.abs().sum(-1).amax(-1)
    vector = torch.ones_like(scale)
    vector = vector / vector.norm(dim=-1, keepdim=True)
    estimate = torch.zeros_like(gershgorin)
    for _ in range(max(1, power_iterations)):
        image = batched_matvec(scaled, vector)
        estimate = (image * vector).sum(-1)
        norm = image.norm(dim=-1, keepdim=True)
        vector = torch.where(norm > 0, image / norm.clamp_min(torch.finfo(dtype).tiny), vector)
    bound = torch.minimum(safety * estimate.clamp_min(0), gershgorin)
    return torch.where(bound > 0, bound, torch.ones_like(bound))


def _weighted_norm(v: Tensor, metric: Optional[Tensor]) -> Tensor:
    if metric is None:
        return v.norm(dim=-1)
    return (metric * v * v).sum(-1).clamp_min(0).sqrt()


def choose_rows(mask: Tensor, chosen: Tensor, other: Tensor) -> Tensor:
    """Rows of ``chosen`` where ``mask (P,)`` holds, else rows of ``other``, ``(P, ...)``.

    Skips the (slow on CPU) masked select when the mask is uniform, the common case.
    """
    if bool(mask.all()):
        return chosen
    if not bool(mask.any()):
        return other
    return torch.where(mask.reshape(mask.shape + (1,) * (chosen.dim() - 1)), chosen, other)


def _call_projection(project: Projection, z: Tensor, metric: Optional[Tensor]) -> Tensor:
    return project(z) if metric is None else project(z, metric=metric)


@dataclass
class _Working:
    """The working set: tensors of the problems still iterating, indexed by ``index``."""

    index: Tensor
    gram: Tensor
    linear: Tensor
    constant: Optional[Tensor]
    metric: Optional[Tensor]
    step_metric: Tensor       # L * D (or L) per entry: the denominator of the gradient step
    lipschitz: Tensor
    x: Tensor
    x_previous: Tensor
    gram_x: Tensor
    gram_x_previous: Tensor
    objective: Tensor
    objective_at_check: Tensor
    momentum_t: Tensor
    beta: Tensor
    iterations: Tensor
    scale: Tensor             # ||D^-1 b||_D (divided by L when used)

    def select(self, keep: Tensor) -> "_Working":
        values = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            values[name] = None if value is None else value[keep]
        return _Working(**values)


def _fixed_point_residual(work: _Working, project: Projection) -> Tensor:
    """Relative ``||x - P_D(x - D^-1 grad / L)||_D / max(||x||_D, ||D^-1 b||_D / L)``."""
    gradient = work.gram_x - work.linear
    stepped = _call_projection(project, work.x - gradient / work.step_metric, work.metric)
    difference = _weighted_norm(stepped - work.x, work.metric)
    reference = torch.maximum(_weighted_norm(work.x, work.metric), work.scale / work.lipschitz)
    tiny = torch.finfo(work.x.dtype).tiny
    return torch.where(reference > 0, difference / reference.clamp_min(tiny), difference)


def _objective_scale(work: _Working) -> Tensor:
    """Magnitude against which objective changes are judged (never zero)."""
    quadratic = 0.5 * (work.gram_x * work.x).sum(-1).abs()
    linear = (work.linear * work.x).sum(-1).abs()
    value = work.objective.abs()
    tiny = torch.finfo(work.x.dtype).tiny
    floor = (quadratic + linear) * torch.finfo(work.x.dtype).eps
    return torch.maximum(value, floor).clamp_min(tiny)


def _resolve_metric(gram: Tensor, metric: Union[str, Tensor, None]) -> Optional[Tensor]:
    if metric is None or (isinstance(metric, str) and metric == "none"):
        return None
    if isinstance(metric, str):
        if metric != "jacobi":
            raise ValueError(f"metric must be 'jacobi', 'none', None or a tensor, got {metric!r}")
        return jacobi_metric(gram)
    return metric.to(dtype=gram.dtype, device=gram.device).expand(gram.shape[:-1]).clone()


def accelerated_projected_gradient(
    gram: Tensor,
    linear: Tensor,
    project: Projection,
    *,
    constant: Optional[Tensor] = None,
    initial: Optional[Tensor] = None,
    metric: Union[str, Tensor, None] = "jacobi",
    tol: float = 1e-10,
    objective_tol: Optional[float] = None,
    max_iter: int = 5000,
    check_every: int = 10,
    polish: Optional[Polisher] = None,
    lipschitz: Optional[Tensor] = None,
    power_iterations: int = 8,
    chunk_size: Optional[int] = None,
) -> QuadraticProgramResult:
    """Minimise ``1/2 x^T A x - b^T x + c`` over a convex set, for a batch of problems.

    Args:
        gram: ``(P, n, n)`` symmetric positive semi-definite matrices ``A``.
        linear: ``(P, n)`` vectors ``b``.
        project: exact projection onto the feasible set, ``project(z: (P', n)) -> (P', n)``,
            batched over the leading dimension; when a metric is used it is called as
            ``project(z, metric=(P', n))`` and must project in that diagonal metric.
        constant: optional ``(P,)`` ``c`` (only changes the reported objective).
        initial: optional ``(P, n)`` starting points (projected first); default
            ``project(0)`` (the uniform point of a simplex, zero for cones).
        metric: ``"jacobi"`` (default, ``D = diag(A)``), ``None``/``"none"`` (identity), or a
            ``(P, n)`` positive tensor.
        tol: stop a problem when its relative fixed-point residual is ``<= tol``.
        objective_tol: also stop when the relative objective change over ``check_every``
            iterations is ``<= objective_tol`` (default ``8 * eps`` of the dtype: stagnation).
        max_iter: iteration cap per problem.
        check_every: iterations between convergence checks (and compaction, polishing).
        polish: optional ``polish(gram, linear, x) -> candidate (P', n)`` called at the checks;
            non-finite candidates are ignored, the others projected and kept if no worse.
        lipschitz: optional ``(P,)`` step constants in the chosen metric (default:
            ``lipschitz_bound``).
        power_iterations: power iterations of the default Lipschitz estimate.
        chunk_size: solve at most this many problems at a time (independent problems, so
            chunks are solved one after the other); keeps the working tensors small enough
            for the caches. Default: about 2^17 matrix entries per chunk; ``0``: no chunking.
    Returns:
        ``QuadraticProgramResult`` with ``(P, n)`` solutions and per-problem diagnostics.
    """
    if gram.dim() != 3 or gram.shape[-1] != gram.shape[-2]:
        raise ValueError(f"gram must be (P, n, n), got {tuple(gram.shape)}")
    if linear.shape != gram.shape[:-1]:
        raise ValueError(f"linear must be (P, n) = {tuple(gram.shape[:-1])}, got {tuple(linear.shape)}")
    dtype, device = gram.dtype, gram.device
    problems, size = linear.shape
    if chunk_size is None:
        chunk_size = max(256, (1 << 17) // max(1, size * size))
    if chunk_size and problems > chunk_size:
        def part(value, start, stop):
            return (value[start:stop] if isinstance(value, Tensor) and value.dim() and value.shape[0] == problems
                    else value)
        pieces = []
        for start in range(0, problems, chunk_size):
            stop = min(problems, start + chunk_size)
            pieces.append(accelerated_projected_gradient(
                gram[start:stop], linear[start:stop], project,
                constant=part(constant, start, stop), initial=part(initial, start, stop),
                metric=part(metric, start, stop), tol=tol, objective_tol=objective_tol, max_iter=max_iter,
                check_every=check_every, polish=polish, lipschitz=part(lipschitz, start, stop),
                power_iterations=power_iterations, chunk_size=0))
        return QuadraticProgramResult(**{name: torch.cat([getattr(piece, name) for piece in pieces])
                                         for name in ("solution", "iterations", "converged", "residual",
                                                      "objective", "objective_stalled", "lipschitz")})
    eps = torch.finfo(dtype).eps
    if objective_tol is None:
        objective_tol = 8 * eps
    check_every = max(1, int(check_every))
    metric_tensor = _resolve_metric(gram, metric)
    if constant is not None:
        constant = constant.to(dtype=dtype, device=device).expand(problems).clone()

    if lipschitz is None:
        lipschitz_values = lipschitz_bound(gram, metric_tensor, power_iterations=power_iterations)
    else:
        lipschitz_values = lipschitz.to(dtype=dtype, device=device).expand(problems).clone()
    if initial is None:
        start = torch.zeros_like(linear)
    else:
        start = initial.to(dtype=dtype, device=device).expand_as(linear)
    x = _call_projection(project, start, metric_tensor if initial is not None else None)

    gram_x = batched_matvec(gram, x)
    objective = quadratic_objective(gram, linear, x, constant, gram_x)
    if metric_tensor is None:
        scale = linear.norm(dim=-1)
        step_metric = lipschitz_values.unsqueeze(-1).expand(problems, size).clone()
    else:
        scale = _weighted_norm(linear / metric_tensor, metric_tensor)
        step_metric = lipschitz_values.unsqueeze(-1) * metric_tensor

    solution = x.clone()
    out_iterations = torch.zeros(problems, dtype=torch.long, device=device)
    out_converged = torch.zeros(problems, dtype=torch.bool, device=device)
    out_stalled = torch.zeros(problems, dtype=torch.bool, device=device)
    out_residual = torch.full((problems,), float("nan"), dtype=dtype, device=device)
    out_objective = objective.clone()
    out_lipschitz = lipschitz_values.clone()

    work = _Working(
        index=torch.arange(problems, device=device), gram=gram, linear=linear, constant=constant,
        metric=metric_tensor, step_metric=step_metric, lipschitz=lipschitz_values, x=x,
        x_previous=x.clone(), gram_x=gram_x, gram_x_previous=gram_x.clone(), objective=objective,
        objective_at_check=torch.full_like(objective, float("inf")),
        momentum_t=torch.ones(problems, dtype=dtype, device=device),
        beta=torch.zeros(problems, dtype=dtype, device=device),
        iterations=torch.zeros(problems, dtype=torch.long, device=device), scale=scale)

    def finish(done: Tensor, residual: Tensor, converged: Tensor, stalled: Tensor) -> None:
        index = work.index[done]
        solution[index] = work.x[done]
        out_iterations[index] = work.iterations[done]
        out_converged[index] = converged[done]
        out_stalled[index] = stalled[done]
        out_residual[index] = residual[done]
        out_objective[index] = work.objective[done]
        out_lipschitz[index] = work.lipschitz[done]

    # Problems that start at their solution (e.g. A = 0, b = 0) leave before iterating.
    residual = _fixed_point_residual(work, project)
    done = residual <= tol
    if bool(done.any()):
        finish(done, residual, done, torch.zeros_like(done))
        work = work.select(~done)

    total = 0
    while work.index.numel() > 0:
        steps = min(check_every, max_iter - total)
        for _ in range(steps):
            _iterate(work, project)
        total += steps
        if polish is not None:
            _apply_polish(work, project, polish)
        residual = _fixed_point_residual(work, project)
        change = (work.objective_at_check - work.objective).abs() / _objective_scale(work)
        by_residual = residual <= tol
        stalled = (change <= objective_tol) & ~by_residual
        converged = by_residual | stalled
        done = converged | (work.iterations >= max_iter)
        work.objective_at_check = work.objective.clone()
        if bool(done.any()):
            finish(done, residual, converged, stalled)
            if bool(done.all()):
                break
            work = work.select(~done)
        if total >= max_iter:
            break

    return QuadraticProgramResult(solution=solution, iterations=out_iterations, converged=out_converged,
                                  residual=out_residual, objective=out_objective,
                                  objective_stalled=out_stalled, lipschitz=out_lipschitz)


def _iterate(work: _Working, project: Projection) -> None:
    """One FISTA step with restart and curvature safeguard, in place on the working set."""
    dtype = work.x.dtype
    eps = torch.finfo(dtype).eps
    beta = work.beta.unsqueeze(-1)
    y = work.x + beta * (work.x - work.x_previous)
    gram_y = work.gram_x + beta * (work.gram_x - work.gram_x_previous)
    candidate = _call_projection(project, y - (gram_y - work.linear) / work.step_metric, work.metric)
    gram_candidate = batched_matvec(work.gram, candidate)
    step = candidate - y
    gram_step = gram_candidate - gram_y
    curvature = (step * gram_step).sum(-1)
    metric_step = step * step if work.metric is None else work.metric * step * step
    step_norm = metric_step.sum(-1)
    # Rounding in gram_step = A c - A y is about eps * (|A c| + |A y|) * |step|: ignore below it.
    noise = 16 * eps * step.abs().mul(gram_candidate.abs() + gram_y.abs()).sum(-1)
    too_curved = curvature - work.lipschitz * step_norm > noise
    objective = quadratic_objective(work.gram, work.linear, candidate, work.constant, gram_candidate)
    increased = objective > work.objective
    reject = too_curved | increased
    accept = ~reject
    against = ((y - candidate) * (candidate - work.x) * (1 if work.metric is None else work.metric)).sum(-1) > 0

    if bool(too_curved.any()):
        raised = torch.maximum(2 * work.lipschitz, 1.1 * curvature / step_norm.clamp_min(torch.finfo(dtype).tiny))
        work.lipschitz = torch.where(too_curved, raised, work.lipschitz)
        ratio = work.lipschitz if work.metric is None else work.lipschitz.unsqueeze(-1) * work.metric
        work.step_metric = ratio.unsqueeze(-1).expand_as(work.x).clone() if work.metric is None else ratio

    work.x_previous = work.x
    work.gram_x_previous = work.gram_x
    work.x = choose_rows(accept, candidate, work.x)
    work.gram_x = choose_rows(accept, gram_candidate, work.gram_x)
    work.objective = torch.where(accept, objective, work.objective)
    reset = reject | against
    next_t = 0.5 * (1 + torch.sqrt(1 + 4 * work.momentum_t * work.momentum_t))
    work.beta = torch.where(reset, torch.zeros_like(work.beta), (work.momentum_t - 1) / next_t)
    work.momentum_t = torch.where(reset, torch.ones_like(next_t), next_t)
    work.iterations += 1


def _apply_polish(work: _Working, project: Projection, polish: Polisher) -> None:
    """Replace iterates by projected polish candidates where those are finite and no worse."""
    candidate = polish(work.gram, work.linear, work.x)
    finite = torch.isfinite(candidate).all(dim=-1)
    if not bool(finite.any()):
        return
    candidate = choose_rows(finite, candidate, work.x)
    candidate = _call_projection(project, candidate, None)
    gram_candidate = batched_matvec(work.gram, candidate)
    objective = quadratic_objective(work.gram, work.linear, candidate, work.constant, gram_candidate)
    eps = torch.finfo(candidate.dtype).eps
    allowance = 4 * eps * _objective_scale(work)
    better = finite & (objective <= work.objective + allowance)
    if not bool(better.any()):
        return
    work.x = choose_rows(better, candidate, work.x)
    work.gram_x = choose_rows(better, gram_candidate, work.gram_x)
    work.x_previous = choose_rows(better, work.x, work.x_previous)
    work.gram_x_previous = choose_rows(better, work.gram_x, work.gram_x_previous)
    work.objective = torch.where(better, objective, work.objective)
    work.beta = torch.where(better, torch.zeros_like(work.beta), work.beta)
    work.momentum_t = torch.where(better, torch.ones_like(work.momentum_t), work.momentum_t)
