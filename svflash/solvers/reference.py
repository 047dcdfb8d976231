"""Slow per-problem reference solvers (proxsuite, a dev extra) for tests and benchmarks.

One dense PROXQP solve per problem: the obvious reference the batched solvers are checked
against. Not used by the pipeline.
"""
from __future__ import annotations

import numpy as np

__all__ = ["proxsuite_qp", "simplex_reference", "basis_constraints", "basis_reference"]


def proxsuite_qp(hessian: np.ndarray, gradient: np.ndarray, equality: np.ndarray, equality_rhs: np.ndarray,
                 inequality: np.ndarray, lower: np.ndarray, scale: bool = True) -> np.ndarray:
    """``min 1/2 x'Hx + g'x, E x = e, C x >= lower`` with dense PROXQP at eps_abs 1e-10.

    ``scale``: solve the copy divided by the largest diagonal entry of H (same minimiser,
    an absolute tolerance that means the same for every problem's units).
    """
    import proxsuite

    factor = max(float(np.abs(np.diag(hessian)).max()), 1e-300) if scale else 1.0
    size = hessian.shape[0]
    problem = proxsuite.proxqp.dense.QP(size, equality.shape[0], inequality.shape[0])
    problem.settings.eps_abs = 1e-10
    problem.settings.eps_rel = 0.0
    problem.settings.max_iter = 100000
    problem.settings.verbose = False
    problem.init(hessian / factor, gradient / factor, equality if equality.shape[0] else None,
                 equality_rhs if equality.shape[0] else None, inequality, lower,
                 np.full(inequality.shape[0], 1e30))
    problem.solve()
    return np.array(problem.results.x)


def simplex_reference(design: np.ndarray, target: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``min 1/2 Σ_k w_k (design_k · x − target_k)²`` on the simplex; design ``(K, B)``."""
    bases = design.shape[1]
    weighted = design * weights[:, None]
    return proxsuite_qp(weighted.T @ design, -(weighted.T @ target), np.ones((1, bases)), np.ones(1),
                        np.eye(bases), np.zeros(bases))


def basis_constraints(num_bases: int, bins: int, cutoff: int) -> tuple[np.ndarray, np.ndarray]:
    """Equality ``(E, n)`` and inequality ``(I, n)`` rows of the basis QP, ``n = B (M + 1)``:
    ρd >= 0, D_j - D_{j+1} >= 0 and D >= 0 below the cut-off, D_j = 0 from it on."""
    size = num_bases * (bins + 1)
    equalities, inequalities = [], []
    for b in range(num_bases):
        offset = b * (bins + 1)
        row = np.zeros(size)
        row[offset] = 1
        inequalities.append(row)
        for j in range(min(cutoff, bins)):
            row = np.zeros(size)
            row[offset + 1 + j] = 1
            if j + 1 < min(cutoff, bins):
                row[offset + 2 + j] = -1
            inequalities.append(row)
        for j in range(cutoff, bins):
            row = np.zeros(size)
            row[offset + 1 + j] = 1
            equalities.append(row)
    return np.array(equalities).reshape(-1, size), np.array(inequalities)


def basis_reference(gram: np.ndarray, rhs: np.ndarray, num_bases: int, bins: int, cutoff: int) -> np.ndarray:
    """The basis QP ``min 1/2 f'Af - b'f`` of one channel under ``basis_constraints``."""
    equality, inequality = basis_constraints(num_bases, bins, cutoff)
    return proxsuite_qp(gram, -rhs, equality, np.zeros(equality.shape[0]), inequality, np.zeros(len(inequality)))
