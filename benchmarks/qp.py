"""Speed and accuracy of the batched QP solvers against per-problem reference solvers.

Two problems of the method (METHOD.md, "Solving"), generated at random but shaped like the
real ones (Cook-Torrance basis BRDFs with tabulated NDFs, flash at a 5 degree half-angle
from the camera, cosine x sine row weights, partial visibility):

- ``weights``: per vertex, ``min 1/2 sum_k r_k (Q_k . w - t_k)^2`` on the simplex, ``B``
  bases, ``observations x 3`` colour rows; all vertices in one batched solve (Gram
  matrices included in the time); ``ragged_seconds`` times the same problems given as
  shuffled ragged rows (the weights stage's layout, ``ragged_simplex_least_squares``);
- ``basis``: per colour channel, the basis-BRDF QP over ``B * (M + 1)`` coefficients from
  ``--basis-observations`` sparse rows (1 diffuse + 2 NDF-interpolation entries per basis);
  the time includes accumulating the Gram matrix from the sparse rows (generating the rows
  is not timed).

The reference solves a random sample of the same problems one at a time with proxsuite
(dense PROXQP, eps_abs 1e-10) and with OSQP (eps 1e-10, polished) for the weights, with OSQP
for the basis QP (proxsuite takes minutes per channel there; ``--basis-references
osqp,proxsuite`` adds it). Both sides start from the same data and the reference's time
includes building its own normal equations, as ours does: for the weights each vertex's
Gram matrix in numpy, for the basis QP the sparse rows as a scipy.sparse CSR matrix and
``A^T W A`` (chunk by chunk, ``scipy_normal_equations``). ``speedup`` uses the fastest
reference: (reference seconds per problem x number of problems [+ its build]) / our seconds.
For the basis QP, ``speedup_solve_only`` compares the solves alone (both given the Gram
matrix) and ``speedup_reference_given_gram`` the reference's solve alone with our build and
solve (the definition this benchmark used before the reference's build was timed).
``objective_gap`` is the
largest relative gap ``(ours - reference) / reference`` of the weighted least-squares
objective over the sample, both evaluated the same way (positive: ours is worse).

Usage:
    python benchmarks/qp.py --json results.json [--vertices 200000 --bases 9
        --observations 40 --basis-observations 10000000 --reference-sample 200
        --threads 1 --repeat 1]

All problems are float64 on the CPU; the reference solvers do not use torch threads.

Peak memory (``peak_memory_mb``) is the growth of the process's resident-set high-water mark
(``VmHWM`` from /proc/self/status; reset through /proc/self/clear_refs after glibc's
``malloc_trim`` has returned freed heap pages), measured in a separate untimed pass: the extra
memory our solver touches on top of its inputs (the design tensors for ``weights``; for
``basis`` the larger of one 2^20-row chunk's accumulation, the chunk itself excluded, and the
solve; the accumulators are O(n^2), so this does not grow with the number of rows). It counts
every CPU allocation torch makes, but not the inputs, and pages reused
from the heap without being returned to the OS may hide part of it.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
from typing import Dict, Tuple

import numpy as np
import torch

from svflash.solvers.reference import basis_constraints as reference_basis_constraints
from svflash.solvers.reference import proxsuite_qp as reference_qp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from svflash.solvers import (  # noqa: E402
    NormalEquations,
    accumulate_normal_equations,
    basis_least_squares,
    least_squares_objective,
    project_simplex,
    ragged_simplex_least_squares,
    simplex_least_squares,
)

FLASH_HALF_ANGLE = math.radians(5.0)
NDF_BINS = 90
CUTOFF_DEGREES = 60.0


# ----------------------------------------------------------------------------------------
# Memory
# ----------------------------------------------------------------------------------------

def resident_peak_mb() -> float:
    """High-water mark of the resident set size in MiB (VmHWM, else ru_maxrss)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def resident_now_mb() -> float:
    """Current resident set size in MiB (VmRSS)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def reset_resident_peak() -> float:
    """Return freed heap pages to the OS (glibc malloc_trim), reset VmHWM to the current RSS
    (Linux: write 5 to /proc/self/clear_refs), and return that RSS in MiB: the baseline."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
    except OSError:
        pass
    return resident_now_mb()


# ----------------------------------------------------------------------------------------
# Synthetic but realistic problems
# ----------------------------------------------------------------------------------------

def ndf_node_angles(bins: int = NDF_BINS) -> torch.Tensor:
    """Half-angles (radians) of the NDF nodes: Matusik's square-root mapping over [0, 90]."""
    u = torch.arange(bins, dtype=torch.float64) / (bins - 1)
    return u * u * (math.pi / 2)


def cutoff_bin(bins: int = NDF_BINS, degrees: float = CUTOFF_DEGREES) -> int:
    """First node index whose half-angle exceeds the cut-off."""
    angles = ndf_node_angles(bins)
    return int(torch.nonzero(angles > math.radians(degrees))[0])


def random_bases(bases: int, generator: torch.Generator, bins: int = NDF_BINS) -> Dict[str, torch.Tensor]:
    """Random basis BRDFs: diffuse and specular colours (B, 3), tabulated GGX-like NDFs (B, M)."""
    diffuse = torch.rand(bases, 3, generator=generator, dtype=torch.float64) * 0.8 + 0.02
    specular = torch.rand(bases, 1, generator=generator, dtype=torch.float64) * 0.6 + 0.02
    specular = specular * (0.7 + 0.3 * torch.rand(bases, 3, generator=generator, dtype=torch.float64))
    roughness = 0.05 + 0.5 * torch.rand(bases, 1, generator=generator, dtype=torch.float64)
    angles = ndf_node_angles(bins)
    cos2 = torch.cos(angles) ** 2
    alpha2 = roughness ** 2
    ndf = alpha2 / (math.pi * (cos2 * (alpha2 - 1) + 1) ** 2)
    ndf = torch.where(angles > math.radians(CUTOFF_DEGREES), torch.zeros_like(ndf), ndf)
    return {"diffuse": diffuse, "specular": specular, "ndf": ndf}


def flash_geometry(count: int, generator: torch.Generator) -> Dict[str, torch.Tensor]:
    """Random flash observations in the local frame of the normal (0, 0, 1).

    Views over the upper hemisphere up to 80 degrees (uniform in solid angle), the light a
    5 degree half-angle away in a random direction. Returns cosines, the half-angle, the
    V-groove shadowing-masking term G and the geometric factor G / (4 cos_i cos_o).
    """
    cos_o = torch.cos(torch.tensor(math.radians(80.0), dtype=torch.float64)) + \
        (1 - math.cos(math.radians(80.0))) * torch.rand(count, generator=generator, dtype=torch.float64)
    phi = 2 * math.pi * torch.rand(count, generator=generator, dtype=torch.float64)
    sin_o = torch.sqrt((1 - cos_o * cos_o).clamp_min(0))
    view = torch.stack([sin_o * torch.cos(phi), sin_o * torch.sin(phi), cos_o], dim=-1)
    tangent = torch.linalg.cross(view, torch.randn(count, 3, generator=generator, dtype=torch.float64))
    tangent = tangent / tangent.norm(dim=-1, keepdim=True)
    light = view * math.cos(2 * FLASH_HALF_ANGLE) + tangent * math.sin(2 * FLASH_HALF_ANGLE)
    half = view + light
    half = half / half.norm(dim=-1, keepdim=True)
    cos_i = light[:, 2].clamp(min=0.05)
    cos_h = half[:, 2].clamp(-1, 1)
    theta_h = torch.acos(cos_h)
    cos_d = (view * half).sum(-1)
    shadowing = torch.minimum(torch.ones_like(cos_h),
                              torch.minimum(2 * cos_h * cos_o / cos_d, 2 * cos_h * cos_i / cos_d))
    return {"cos_i": cos_i, "cos_o": cos_o, "theta_h": theta_h, "sin_h": torch.sin(theta_h),
            "geometric": shadowing / (4 * cos_i * cos_o)}


def ndf_interpolation(theta_h: torch.Tensor, bins: int = NDF_BINS) -> Tuple[torch.Tensor, torch.Tensor]:
    """Lower node index ``j`` (long) and the weight of node ``j + 1`` for each half-angle."""
    position = torch.sqrt((theta_h / (math.pi / 2)).clamp(0, 1)) * (bins - 1)
    lower = position.floor().clamp(0, bins - 2)
    return lower.to(torch.long), position - lower


def basis_values(bases: Dict[str, torch.Tensor], geometry: Dict[str, torch.Tensor]) -> torch.Tensor:
    """Basis BRDF values ``f_b,c(i, o)``: ``(N, B, 3)``."""
    lower, upper_weight = ndf_interpolation(geometry["theta_h"], bases["ndf"].shape[1])
    ndf = bases["ndf"][:, lower] * (1 - upper_weight) + bases["ndf"][:, lower + 1] * upper_weight  # (B, N)
    specular = bases["specular"].unsqueeze(0) * (ndf.T * geometry["geometric"].unsqueeze(-1)).unsqueeze(-1)
    return bases["diffuse"].unsqueeze(0) / math.pi + specular


def random_vertex_weights(count: int, bases: int, generator: torch.Generator) -> torch.Tensor:
    """Sparse simplex weights: each vertex mixes 1-3 bases (Dirichlet), like segmented materials."""
    scores = torch.rand(count, bases, generator=generator, dtype=torch.float64)
    used = torch.randint(1, 4, (count, 1), generator=generator)
    rank = torch.argsort(torch.argsort(scores, dim=-1, descending=True), dim=-1)
    gamma = -torch.log(torch.rand(count, bases, generator=generator, dtype=torch.float64).clamp_min(1e-300))
    weights = torch.where(rank < used, gamma, torch.zeros_like(gamma))
    return weights / weights.sum(-1, keepdim=True)


def weights_problem(vertices: int, bases: int, observations: int, seed: int, noise: float = 0.05,
                    visibility: float = 0.8, dtype=torch.float64):
    """Padded basis-weight problems: design (P, 3K, B), target (P, 3K), row weights (P, 3K)."""
    generator = torch.Generator().manual_seed(seed)
    basis = random_bases(bases, generator)
    design = torch.empty(vertices, observations * 3, bases, dtype=dtype)
    target = torch.empty(vertices, observations * 3, dtype=dtype)
    row_weights = torch.empty(vertices, observations * 3, dtype=dtype)
    chunk = max(1, (1 << 20) // observations)
    for start in range(0, vertices, chunk):
        stop = min(vertices, start + chunk)
        count = (stop - start) * observations
        geometry = flash_geometry(count, generator)
        values = basis_values(basis, geometry)                             # (N, B, 3)
        truth = random_vertex_weights(stop - start, bases, generator)       # (P, B)
        values = values.reshape(stop - start, observations, bases, 3).permute(0, 1, 3, 2)
        values = values.reshape(stop - start, observations * 3, bases)
        clean = torch.einsum("pkb,pb->pk", values, truth)
        noisy = clean * (1 + noise * torch.randn(clean.shape, generator=generator, dtype=torch.float64))
        seen = (torch.rand(stop - start, observations, generator=generator) < visibility).to(torch.float64)
        weight = seen * geometry["cos_i"].reshape(stop - start, observations) * \
            geometry["sin_h"].reshape(stop - start, observations)
        design[start:stop] = values.to(dtype)
        target[start:stop] = noisy.to(dtype)
        row_weights[start:stop] = weight.repeat_interleave(3, dim=1).to(dtype)
    return design, target, row_weights


def ragged_rows(design: torch.Tensor, target: torch.Tensor, row_weights: torch.Tensor, seed: int):
    """The padded weights problems as ragged packed rows, in a random order: the rows of
    weight 0 (unseen) dropped, ``(N, B), (N,), (N,), group (N,)`` as the weights stage
    builds them (``ragged_simplex_least_squares``)."""
    seen = row_weights > 0
    group = torch.arange(design.shape[0]).unsqueeze(1).expand_as(row_weights)[seen]
    order = torch.randperm(group.numel(), generator=torch.Generator().manual_seed(seed))
    return design[seen][order], target[seen][order], row_weights[seen][order], group[order]


def basis_rows(count: int, bases: Dict[str, torch.Tensor], generator: torch.Generator, noise: float = 0.05):
    """Sparse Cook-Torrance design rows for the basis QP.

    Each observation has, for each basis b, the entries ``w_b * [1/pi, g (1 - a), g a]`` at
    columns ``b (M+1)``, ``b (M+1) + 1 + j`` and ``b (M+1) + 2 + j`` (``j`` the NDF node below
    the half-angle, ``a`` the interpolation weight, ``g = G / (4 cos_i cos_o)``).
    Returns ``(indices (N, 3B), values (N, 3B), targets (N, 3), row_weights (N,))``.
    """
    number, bins = bases["ndf"].shape
    geometry = flash_geometry(count, generator)
    lower, upper_weight = ndf_interpolation(geometry["theta_h"], bins)
    mix = random_vertex_weights(count, number, generator)
    g = geometry["geometric"]
    local = torch.stack([torch.full_like(g, 1 / math.pi), g * (1 - upper_weight), g * upper_weight], dim=-1)
    values = (mix.unsqueeze(-1) * local.unsqueeze(1)).reshape(count, number * 3)
    offsets = torch.arange(number).unsqueeze(0) * (bins + 1)
    columns = torch.stack([offsets.expand(count, number), offsets + 1 + lower.unsqueeze(-1),
                           offsets + 2 + lower.unsqueeze(-1)], dim=-1).reshape(count, number * 3)
    clean = torch.einsum("nb,nbc->nc", mix, basis_values(bases, geometry))
    targets = clean * (1 + noise * torch.randn(clean.shape, generator=generator, dtype=torch.float64))
    weights = geometry["cos_i"] * geometry["sin_h"] * \
        (torch.rand(count, generator=generator) < 0.9).to(torch.float64)
    return columns, values, targets, weights


# ----------------------------------------------------------------------------------------
# Reference solvers
# ----------------------------------------------------------------------------------------

def proxsuite_qp(hessian: np.ndarray, gradient: np.ndarray, equality: np.ndarray, equality_rhs: np.ndarray,
                 inequality: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """The per-problem PROXQP reference, unscaled (as the benchmark has always timed it)."""
    return reference_qp(hessian, gradient, equality, equality_rhs, inequality, lower, scale=False)


def osqp_qp(hessian: np.ndarray, gradient: np.ndarray, equality: np.ndarray, equality_rhs: np.ndarray,
            inequality: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """The same QP with OSQP (eps_abs = eps_rel = 1e-10, polished)."""
    import osqp
    import scipy.sparse as sparse
    constraints = sparse.csc_matrix(np.vstack([equality, inequality]))
    low = np.concatenate([equality_rhs, lower])
    high = np.concatenate([equality_rhs, np.full(inequality.shape[0], np.inf)])
    solver = osqp.OSQP()
    solver.setup(sparse.csc_matrix(np.triu(hessian)), gradient, constraints, low, high, eps_abs=1e-10,
                 eps_rel=1e-10, polishing=True, verbose=False, max_iter=200000)
    return np.array(solver.solve(raise_error=False).x)


REFERENCE_SOLVERS = {"proxsuite": proxsuite_qp, "osqp": osqp_qp}


def reference_weights(design: np.ndarray, target: np.ndarray, row_weights: np.ndarray, solver) -> np.ndarray:
    """One vertex's simplex least squares with a reference solver (Gram formed in numpy)."""
    bases = design.shape[1]
    weighted = design * row_weights[:, None]
    hessian = weighted.T @ design
    gradient = -(weighted.T @ target)
    return solver(hessian, gradient, np.ones((1, bases)), np.ones(1), np.eye(bases), np.zeros(bases))


def scipy_normal_equations(columns: torch.Tensor, values: torch.Tensor, targets: torch.Tensor,
                           weights: torch.Tensor, size: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's own normal equations of a chunk of sparse rows, with scipy.sparse.

    ``A`` as a CSR matrix (``N x size``), then ``A^T W A``, ``A^T W T`` and ``1/2 sum w t^2``:
    what a user of a per-problem QP solver would write. Returns numpy
    ``gram (size, size)``, ``rhs (C, size)``, ``constant (C,)``.
    """
    import scipy.sparse as sparse
    count, slots = columns.shape
    rows = np.repeat(np.arange(count), slots)
    matrix = sparse.csr_matrix((values.numpy().ravel(), (rows, columns.numpy().ravel())), shape=(count, size))
    weight, target = weights.numpy(), targets.numpy()
    gram = (matrix.T @ sparse.diags(weight) @ matrix).toarray()
    rhs = np.asarray(matrix.T @ (weight[:, None] * target)).T
    return gram, rhs, 0.5 * (weight[:, None] * target * target).sum(0)


def basis_constraints(num_bases: int, bins: int, cutoff: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear constraints of the basis QP: equalities (zeros past the cut), their zero
    right-hand side, and ``C x >= 0`` (``svflash.solvers.reference.basis_constraints``)."""
    equality, inequality = reference_basis_constraints(num_bases, bins, cutoff)
    return equality, np.zeros(equality.shape[0]), inequality


# ----------------------------------------------------------------------------------------
# Benchmarks
# ----------------------------------------------------------------------------------------

def relative_gap(ours: np.ndarray, reference: np.ndarray) -> np.ndarray:
    scale = np.maximum(np.abs(reference), 1e-300)
    return (ours - reference) / scale


_START = time.perf_counter()


def log(message: str) -> None:
    """Progress line on stderr with the elapsed wall time."""
    print(f"[{time.perf_counter() - _START:8.1f} s] {message}", file=sys.stderr, flush=True)


def load_average() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def benchmark_weights(args) -> dict:
    log(f"weights: generating {args.vertices} vertices x {args.observations * 3} rows")
    design, target, row_weights = weights_problem(args.vertices, args.bases, args.observations, args.seed)
    log("weights: solving (batched)")
    timings = []
    for _ in range(max(1, args.repeat)):
        start = time.perf_counter()
        result = simplex_least_squares(design, target, row_weights, tol=args.tol)
        timings.append(time.perf_counter() - start)
    log("weights: the same problems as ragged packed rows (the layout the weights stage uses)")
    rows, goals, weights_, group = ragged_rows(design, target, row_weights, args.seed)
    ragged_timings = []
    for _ in range(max(1, args.repeat)):
        start = time.perf_counter()
        ragged = ragged_simplex_least_squares(rows, goals, weights_, group, args.vertices, tol=args.tol)
        ragged_timings.append(time.perf_counter() - start)
    ragged_difference = float((ragged.solution - result.solution).abs().max())
    del rows, goals, weights_, group, ragged
    log("weights: memory pass (untimed)")
    before = reset_resident_peak()
    simplex_least_squares(design, target, row_weights, tol=args.tol)
    peak = resident_peak_mb() - before
    seconds = float(np.median(timings))

    rng = np.random.default_rng(args.seed)
    sample = rng.choice(args.vertices, size=min(args.reference_sample, args.vertices), replace=False)
    design_np, target_np, weights_np = design[sample].numpy(), target[sample].numpy(), row_weights[sample].numpy()
    ours_timings = timings
    timings, solutions = {}, {}
    for name in args.references.split(","):
        solver = REFERENCE_SOLVERS[name]
        log(f"weights: reference {name} on {len(sample)} vertices")
        begin = time.perf_counter()
        solutions[name] = np.stack([reference_weights(d, t, w, solver) for d, t, w in
                                    zip(design_np, target_np, weights_np)])
        timings[name] = (time.perf_counter() - begin) / len(sample)
    ours = result.solution[sample]
    objective_ours = least_squares_objective(design[sample], target[sample], row_weights[sample], ours).numpy()
    gaps, feasible_gaps, violations = {}, {}, {}
    for name, solution in solutions.items():
        reference = torch.from_numpy(solution)
        objective_ref = least_squares_objective(design[sample], target[sample], row_weights[sample],
                                                reference).numpy()
        gaps[name] = float(relative_gap(objective_ours, objective_ref).max())
        # The reference's answer made exactly feasible (it may violate sum = 1 by ~eps_abs,
        # which lowers its objective below the constrained optimum).
        objective_feasible = least_squares_objective(design[sample], target[sample], row_weights[sample],
                                                     project_simplex(reference)).numpy()
        feasible_gaps[name] = float(relative_gap(objective_ours, objective_feasible).max())
        violations[name] = float(max(np.abs(solution.sum(-1) - 1).max(), (-solution).max(initial=0)))
    fastest = min(timings, key=timings.get)
    return {
        "problems": args.vertices, "unknowns": args.bases, "rows_per_problem": args.observations * 3,
        "seconds": seconds, "seconds_all_repeats": ours_timings, "reference": fastest,
        "reference_seconds_per_problem": timings[fastest],
        "speedup": timings[fastest] * args.vertices / seconds,
        "objective_gap": gaps[fastest],
        "speedup_vs": {name: timings[name] * args.vertices / seconds for name in timings},
        "reference_seconds_per_problem_by_solver": timings,
        "objective_gap_vs": gaps,
        "objective_gap_vs_projected_reference": feasible_gaps,
        "reference_constraint_violation": violations,
        "iterations": {"mean": float(result.iterations.double().mean()),
                       "median": float(result.iterations.double().median()),
                       "max": int(result.iterations.max())},
        "residual": float(result.residual.max()),
        "converged": int(result.converged.sum()),
        "objective_stalled": int(result.objective_stalled.sum()),
        "constraint_violation": float(max((result.solution.sum(-1) - 1).abs().max(),
                                          (-result.solution).max().clamp_min(0))),
        "peak_memory_mb": peak,
        "input_memory_mb": (design.numel() + target.numel() + row_weights.numel()) * design.element_size() / 2 ** 20,
        "ragged_seconds": float(np.median(ragged_timings)),
        "ragged_solution_difference": ragged_difference,
    }


def benchmark_basis(args) -> dict:
    generator = torch.Generator().manual_seed(args.seed + 1)
    bins = NDF_BINS
    cutoff = cutoff_bin(bins)
    truth = random_bases(args.bases, generator, bins)
    size = args.bases * (bins + 1)
    chunk = 1 << 20
    accumulate_runs, solve_runs = [], []
    reference_build_seconds, reference_gram = 0.0, None
    for repeat in range(max(1, args.repeat)):
        build_reference = repeat == 0 and args.reference_build
        log(f"basis: accumulating {args.basis_observations} rows and solving (run {repeat + 1})"
            + (", and the reference's scipy.sparse normal equations" if build_reference else ""))
        generator = torch.Generator().manual_seed(args.seed + 2)   # the same rows in every repeat
        accumulate_seconds = 0.0
        equations = NormalEquations.zeros(size, 3, dtype=torch.float64)
        for start in range(0, args.basis_observations, chunk):
            count = min(chunk, args.basis_observations - start)
            columns, values, targets, weights = basis_rows(count, truth, generator)   # not timed
            begin = time.perf_counter()
            accumulate_normal_equations(columns, values, targets, weights, size, out=equations)
            accumulate_seconds += time.perf_counter() - begin
            if build_reference:
                begin = time.perf_counter()
                part = scipy_normal_equations(columns, values, targets, weights, size)
                reference_build_seconds += time.perf_counter() - begin
                reference_gram = part[0] if reference_gram is None else reference_gram + part[0]
            del columns, values, targets, weights
        begin = time.perf_counter()
        result = basis_least_squares(equations.gram, equations.rhs, cutoff, num_bases=args.bases,
                                     constant=equations.constant, tol=args.tol)
        solve_seconds = time.perf_counter() - begin
        accumulate_runs.append(accumulate_seconds)
        solve_runs.append(solve_seconds)
    log("basis: memory pass (untimed): one chunk's accumulation, then the solve")
    columns, values, targets, weights = basis_rows(min(chunk, args.basis_observations), truth, generator)
    before = reset_resident_peak()
    accumulate_normal_equations(columns, values, targets, weights, size)
    peak = resident_peak_mb() - before
    del columns, values, targets, weights
    before = reset_resident_peak()
    basis_least_squares(equations.gram, equations.rhs, cutoff, num_bases=args.bases, constant=equations.constant,
                        tol=args.tol)
    peak = max(peak, resident_peak_mb() - before)
    totals = [a + b for a, b in zip(accumulate_runs, solve_runs)]
    middle = int(np.argsort(totals)[len(totals) // 2])
    accumulate_seconds, solve_seconds = accumulate_runs[middle], solve_runs[middle]

    # Reference: each colour channel's QP with proxsuite and OSQP (same Gram, scaled to O(1)).
    gram = equations.gram.numpy()
    scale = float(np.abs(np.diag(gram)).max())
    equality, equality_rhs, inequality = basis_constraints(args.bases, bins, cutoff)
    timings, objectives = {}, {}
    ours = result.solution.numpy()

    def objective(x: np.ndarray, channel: int) -> float:
        return float(0.5 * x @ gram @ x - equations.rhs[channel].numpy() @ x + equations.constant[channel].item())

    for name in args.basis_references.split(","):
        solver = REFERENCE_SOLVERS[name]
        log(f"basis: reference {name} on the 3 channel QPs")
        begin = time.perf_counter()
        solutions = [solver(gram / scale, -equations.rhs[c].numpy() / scale, equality, equality_rhs, inequality,
                            np.zeros(inequality.shape[0])) for c in range(3)]
        timings[name] = (time.perf_counter() - begin) / 3
        objectives[name] = [objective(x, c) for c, x in enumerate(solutions)]
    ours_objective = [objective(ours[c], c) for c in range(3)]
    gaps = {name: float(max(relative_gap(np.array(ours_objective), np.array(values))))
            for name, values in objectives.items()}
    fastest = min(timings, key=timings.get)
    seconds = accumulate_seconds + solve_seconds
    if args.reference_build:
        build_difference = float(np.abs(reference_gram - gram).max() / np.abs(gram).max())
    else:
        reference_build_seconds, build_difference = float("nan"), float("nan")
    # Both sides from the same sparse rows: the reference builds its normal equations with
    # scipy.sparse, then solves each channel (NaN without the build).
    reference_total = reference_build_seconds + timings[fastest] * 3
    blocks = result.solution.reshape(3, args.bases, bins + 1)
    lobe = blocks[..., 1:]
    return {
        "problems": 3, "unknowns": size, "rows": args.basis_observations, "cutoff_bin": cutoff,
        "seconds": seconds, "accumulate_seconds": accumulate_seconds, "solve_seconds": solve_seconds,
        "seconds_all_repeats": totals,
        "reference": fastest, "reference_seconds_per_problem": timings[fastest],
        "reference_build_seconds": reference_build_seconds,
        "reference_seconds_total": reference_total,
        "reference_build_gram_difference": build_difference,
        "speedup": reference_total / seconds,
        "speedup_solve_only": timings[fastest] * 3 / solve_seconds,
        "speedup_reference_given_gram": timings[fastest] * 3 / seconds,
        "objective_gap": gaps[fastest],
        "speedup_vs": {name: (reference_build_seconds + timings[name] * 3) / seconds for name in timings},
        "reference_seconds_per_problem_by_solver": timings,
        "objective_gap_vs": gaps,
        "iterations": {"mean": float(result.iterations.double().mean()),
                       "max": int(result.iterations.max())},
        "residual": float(result.residual.max()),
        "converged": int(result.converged.sum()),
        "objective_stalled": int(result.objective_stalled.sum()),
        "monotone_violation": float((lobe[..., 1:] - lobe[..., :-1]).clamp_min(0).max()),
        "nonzero_past_cutoff": int((lobe[..., cutoff:] != 0).sum()),
        "peak_memory_mb": peak,
    }


def print_table(results: dict) -> None:
    header = f"{'problem':8} {'seconds':>8} {'ref s/prob':>11} {'ref':>9} {'speedup':>9} {'obj gap':>10} " \
             f"{'iters(mean/max)':>16} {'residual':>9} {'peak MB':>8}"
    print(header)
    print("-" * len(header))
    for name, row in results.items():
        if not isinstance(row, dict) or "seconds" not in row:
            continue
        iterations = row["iterations"]
        print(f"{name:8} {row['seconds']:8.3f} {row['reference_seconds_per_problem']:11.2e} {row['reference']:>9} "
              f"{row['speedup']:9.1f} {row['objective_gap']:10.2e} "
              f"{iterations['mean']:8.1f}/{iterations['max']:<7d} {row['residual']:9.1e} {row['peak_memory_mb']:8.0f}")
    machine = results.get("machine", {})
    print(f"torch {machine.get('torch')}, {machine.get('threads')} threads, {machine.get('cpus')} CPUs, "
          f"load average {machine.get('load_average_before', float('nan')):.2f} before, "
          f"{machine.get('load_average_after', float('nan')):.2f} after")
    for name, row in results.items():
        if isinstance(row, dict) and "speedup_vs" in row:
            others = ", ".join(f"{k}: {v:.1f}x (gap {row['objective_gap_vs'][k]:.1e})"
                               for k, v in row["speedup_vs"].items())
            print(f"{name}: speedup by reference -> {others}")
        if isinstance(row, dict) and "ragged_seconds" in row:
            print(f"{name}: the same problems as ragged rows (the weights stage's layout): "
                  f"{row['ragged_seconds']:.2f} s, answers equal to {row['ragged_solution_difference']:.0e}")
        if isinstance(row, dict) and "speedup_solve_only" in row:
            print(f"{name}: reference's scipy.sparse build {row['reference_build_seconds']:.2f} s, ours "
                  f"{row['accumulate_seconds']:.2f} s; solves alone: {row['speedup_solve_only']:.1f}x; reference "
                  f"given the Gram matrix against our build + solve: {row['speedup_reference_given_gram']:.1f}x")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", required=True, help="file to write the results to")
    parser.add_argument("--vertices", type=int, default=200000)
    parser.add_argument("--bases", type=int, default=9)
    parser.add_argument("--observations", type=int, default=40, help="observations per vertex (x3 colour rows)")
    parser.add_argument("--basis-observations", type=int, default=10000000)
    parser.add_argument("--reference-sample", type=int, default=200)
    parser.add_argument("--tol", type=float, default=1e-10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1; 0: torch's default). On this shared 2-CPU "
                             "machine a 2-thread pool makes each parallel kernel wait for a descheduled "
                             "worker whenever other processes run (measured 10x slower under load), and the "
                             "solvers' kernels are small, so 1 thread is both faster and reproducible.")
    parser.add_argument("--skip", choices=["weights", "basis"], action="append", default=[])
    parser.add_argument("--references", default="proxsuite,osqp",
                        help="reference solvers for the weights QP (comma-separated: proxsuite, osqp)")
    parser.add_argument("--basis-references", default="osqp",
                        help="reference solvers for the basis QP; proxsuite is very slow on it (minutes per "
                             "channel at 1M rows), so only OSQP by default")
    parser.add_argument("--repeat", type=int, default=1, help="time our solver this many times, report the median")
    parser.add_argument("--no-reference-build", dest="reference_build", action="store_false",
                        help="skip building the basis QP's normal equations with scipy.sparse for the "
                             "reference (about 4 s per 2^20 rows); the basis 'speedup' is then NaN")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    results = {"machine": {"torch": torch.__version__, "threads": torch.get_num_threads(),
                           "cpus": os.cpu_count(), "device": "cpu", "dtype": "float64"},
               "arguments": vars(args)}
    results["machine"]["load_average_before"] = load_average()
    if "weights" not in args.skip:
        results["weights"] = benchmark_weights(args)
    if "basis" not in args.skip:
        results["basis"] = benchmark_basis(args)
    results["machine"]["load_average_after"] = load_average()
    print_table(results)
    with open(args.json, "w") as handle:
        json.dump(results, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
