"""Batched projected-gradient QP solvers in torch (CPU and CUDA, float32 and float64).

- ``projections``: exact batched projections (simplex, orthant, monotone NDF, basis vectors);
- ``fista``: accelerated projected gradient with adaptive restart for ``1/2 x^T A x - b^T x``;
- ``active_set``: an exact batched active-set method for many small simplex QPs (the
  default solver of the basis weights);
- ``normal_equations``: the Gram form of weighted least squares (padded, ragged and sparse rows);
- ``face_polish``: exact minimisers on the face of an iterate and active-set refinement (the
  solvers' polish step);
- ``least_squares``: the reflectance problems (basis weights, basis BRDFs).
"""
from .active_set import ActiveSetResult, simplex_active_set, simplex_kkt_residual
from .face_polish import basis_face_groups, polish_orthant_face, polish_simplex_face, refine_basis_active_set
from .fista import (
                    QuadraticProgramResult,
                    accelerated_projected_gradient,
                    batched_matvec,
                    jacobi_metric,
                    lipschitz_bound,
                    quadratic_objective,
)
from .least_squares import (
                    basis_least_squares,
                    least_squares_objective,
                    nonnegative_least_squares,
                    partial_simplex_kkt_residual,
                    partial_simplex_quadratic_program,
                    ragged_simplex_least_squares,
                    simplex_least_squares,
                    simplex_quadratic_program,
)
from .normal_equations import (
                    NormalEquations,
                    accumulate_normal_equations,
                    ragged_normal_equations,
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
