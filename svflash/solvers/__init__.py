"""Batched projected-gradient QP solvers in torch (CPU and CUDA, float32 and float64).

- ``projections``: exact batched projections (simplex, orthant, monotone NDF, basis vectors);
- ``fista``: accelerated projected gradient with adaptive restart for ``1/2 x^T A x - b^T x``;
- ``active_set``: an exact batched active-set method for many small simplex QPs (the
  default solver of the basis weights);
- ``least_squares``: the reflectance problems (basis weights, basis BRDFs) and the
  normal-equation builders.
"""
from .active_set import ActiveSetResult, simplex_active_set, simplex_kkt_residual
from .fista import (
                    QuadraticProgramResult,
                    accelerated_projected_gradient,
                    batched_matvec,
                    jacobi_metric,
                    lipschitz_bound,
                    quadratic_objective,
)
from .least_squares import (
                    NormalEquations,
                    accumulate_normal_equations,
                    basis_face_groups,
                    basis_least_squares,
                    least_squares_objective,
                    nonnegative_least_squares,
                    partial_simplex_kkt_residual,
                    partial_simplex_quadratic_program,
                    polish_orthant_face,
                    polish_simplex_face,
                    ragged_normal_equations,
                    ragged_simplex_least_squares,
                    refine_basis_active_set,
                    simplex_least_squares,
                    simplex_quadratic_program,
                    weighted_normal_equations,
)
from .projections import (
                    isotonic_nonincreasing,
                    project_basis_coefficients,
                    project_monotone_nonnegative,
                    project_nonnegative,
                    project_simplex,
)

__all__ = [
    "ActiveSetResult", "simplex_active_set", "simplex_kkt_residual",
    "QuadraticProgramResult", "accelerated_projected_gradient", "batched_matvec", "jacobi_metric",
    "lipschitz_bound", "quadratic_objective",
    "NormalEquations", "accumulate_normal_equations", "basis_face_groups", "basis_least_squares",
    "least_squares_objective", "nonnegative_least_squares", "partial_simplex_kkt_residual",
    "partial_simplex_quadratic_program",
    "refine_basis_active_set", "polish_orthant_face",
    "polish_simplex_face", "ragged_normal_equations", "ragged_simplex_least_squares", "simplex_least_squares",
    "simplex_quadratic_program", "weighted_normal_equations",
    "isotonic_nonincreasing", "project_basis_coefficients", "project_monotone_nonnegative",
    "project_nonnegative", "project_simplex",
]
