"""Projections against slow, independently written references (per-row loops, OSQP)."""
import numpy as np
import pytest
import scipy.sparse as sparse
import torch

from svflash.solvers import (
    isotonic_nonincreasing,
    project_basis_coefficients,
    project_monotone_nonnegative,
    project_nonnegative,
    project_simplex,
)

osqp = pytest.importorskip("osqp")


# ---------------------------------------------------------------- slow references

def michelot_simplex(point):
    """Michelot (1986): repeatedly drop negative coordinates of the affine projection."""
    point = np.asarray(point, dtype=np.float64)
    active = np.ones(point.size, dtype=bool)
    while True:
        shift = (point[active].sum() - 1.0) / active.sum()
        candidate = np.where(active, point - shift, 0.0)
        negative = active & (candidate < 0)
        if not negative.any():
            return np.maximum(candidate, 0.0)
        active &= ~negative


def pava_nonincreasing(values, weights):
    """Pool-adjacent-violators, one row, weighted, non-increasing."""
    pools = []  # [mean, weight, count]
    for value, weight in zip(values, weights):
        pools.append([float(value), float(weight), 1])
        while len(pools) > 1 and pools[-2][0] < pools[-1][0]:
            mean_b, weight_b, count_b = pools.pop()
            mean_a, weight_a, count_a = pools[-1]
            total = weight_a + weight_b
            pools[-1] = [(mean_a * weight_a + mean_b * weight_b) / total, total, count_a + count_b]
    return np.concatenate([[mean] * count for mean, _, count in pools])


def osqp_weighted_projection(point, weights, constraints, lower, upper):
    """argmin 1/2 sum_i w_i (x_i - p_i)^2 s.t. lower <= C x <= upper, with tight OSQP."""
    solver = osqp.OSQP()
    solver.setup(sparse.diags(weights).tocsc(), -weights * point, sparse.csc_matrix(constraints), lower, upper,
                 eps_abs=1e-12, eps_rel=1e-12, polishing=True, verbose=False, max_iter=200000)
    return solver.solve(raise_error=False).x


def monotone_constraints(size, cutoff):
    """Rows of x_j - x_{j+1} >= 0, x_{c-1} >= 0, x_j = 0 (j >= c), as (C, lower, upper)."""
    rows, lower, upper = [], [], []
    for j in range(size):
        row = np.zeros(size)
        if j < cutoff - 1:
            row[j], row[j + 1] = 1, -1
            rows.append(row); lower.append(0.0); upper.append(np.inf)
        elif j == cutoff - 1:
            row[j] = 1
            rows.append(row); lower.append(0.0); upper.append(np.inf)
        else:
            row[j] = 1
            rows.append(row); lower.append(0.0); upper.append(0.0)
    return np.array(rows), np.array(lower), np.array(upper)


# ---------------------------------------------------------------- simplex

def test_simplex_matches_michelot_loop():
    generator = torch.Generator().manual_seed(0)
    points = torch.randn(300, 9, generator=generator, dtype=torch.float64) * 2
    points[:20] = points[:20].round()  # ties
    projected = project_simplex(points)
    reference = np.stack([michelot_simplex(p) for p in points.numpy()])
    np.testing.assert_allclose(projected.numpy(), reference, atol=1e-14)
    assert torch.all(projected >= 0)
    assert torch.allclose(projected.sum(-1), torch.ones(300, dtype=torch.float64), atol=1e-14)


def test_simplex_keeps_feasible_points_and_batches_leading_dimensions():
    generator = torch.Generator().manual_seed(1)
    feasible = torch.distributions.Dirichlet(torch.ones(6, dtype=torch.float64)).sample((40,))
    assert torch.allclose(project_simplex(feasible), feasible, atol=1e-15)
    points = torch.randn(4, 5, 7, generator=generator, dtype=torch.float64)
    flat = project_simplex(points.reshape(-1, 7)).reshape(4, 5, 7)
    assert torch.equal(project_simplex(points), flat)


def test_weighted_simplex_matches_osqp():
    generator = torch.Generator().manual_seed(2)
    points = torch.randn(40, 8, generator=generator, dtype=torch.float64)
    weights = torch.rand(40, 8, generator=generator, dtype=torch.float64) * 10 + 0.05
    projected = project_simplex(points, metric=weights)
    constraints = np.vstack([np.ones((1, 8)), np.eye(8)])
    lower, upper = np.r_[1.0, np.zeros(8)], np.r_[1.0, np.full(8, np.inf)]
    for p, w, ours in zip(points.numpy(), weights.numpy(), projected.numpy()):
        reference = osqp_weighted_projection(p, w, constraints, lower, upper)
        np.testing.assert_allclose(ours, reference, atol=1e-8)
    assert torch.all(projected >= 0)
    assert torch.allclose(projected.sum(-1), torch.ones(40, dtype=torch.float64), atol=1e-13)


def test_nonnegative():
    x = torch.tensor([[-1.0, 0.0, 2.0]])
    assert torch.equal(project_nonnegative(x), torch.tensor([[0.0, 0.0, 2.0]]))


# ---------------------------------------------------------------- isotonic / monotone

@pytest.mark.parametrize("weighted", [False, True])
def test_isotonic_matches_pava_loop(weighted):
    generator = torch.Generator().manual_seed(3)
    values = torch.randn(200, 40, generator=generator, dtype=torch.float64)
    values[:50] = values[:50].round()  # plateaus and ties
    values[50:100] = torch.sort(values[50:100], dim=-1).values  # increasing: pools everything
    weights = torch.rand(200, 40, generator=generator, dtype=torch.float64) + 0.01 if weighted else None
    fit = isotonic_nonincreasing(values, metric=weights)
    w = np.ones((200, 40)) if weights is None else weights.numpy()
    reference = np.stack([pava_nonincreasing(v, ww) for v, ww in zip(values.numpy(), w)])
    np.testing.assert_allclose(fit.numpy(), reference, atol=1e-12)
    assert torch.all(fit[:, 1:] <= fit[:, :-1])  # exactly, in floating point


def test_isotonic_chunked_equals_unchunked(monkeypatch):
    from svflash.solvers import projections
    generator = torch.Generator().manual_seed(4)
    values = torch.randn(64, 30, generator=generator, dtype=torch.float64)
    whole = isotonic_nonincreasing(values)
    monkeypatch.setattr(projections, "_ISOTONIC_CHUNK_ELEMENTS", 30 * 30 * 5)
    assert torch.equal(isotonic_nonincreasing(values), whole)


@pytest.mark.parametrize("cutoff", [None, 0, 1, 9, 16])
def test_monotone_nonnegative_matches_osqp(cutoff):
    generator = torch.Generator().manual_seed(5)
    size = 16
    points = torch.randn(25, size, generator=generator, dtype=torch.float64) + 0.3
    weights = torch.rand(25, size, generator=generator, dtype=torch.float64) * 3 + 0.1
    effective = size if cutoff is None else cutoff
    constraints, lower, upper = monotone_constraints(size, effective)
    for metric in (None, weights):
        projected = project_monotone_nonnegative(points, cutoff, metric=metric)
        assert torch.all(projected[:, 1:] <= projected[:, :-1])
        assert torch.all(projected >= 0)
        assert torch.all(projected[:, effective:] == 0)
        w = np.ones((25, size)) if metric is None else metric.numpy()
        for p, ww, ours in zip(points.numpy(), w, projected.numpy()):
            reference = osqp_weighted_projection(p, ww, constraints, lower, upper)
            np.testing.assert_allclose(ours, reference, atol=1e-7)


def test_monotone_projection_is_optimal_variational_inequality():
    """<p - P(p), y - P(p)> <= 0 for feasible y: the defining property of a projection."""
    generator = torch.Generator().manual_seed(6)
    points = torch.randn(100, 20, generator=generator, dtype=torch.float64)
    projected = project_monotone_nonnegative(points, 12)
    for _ in range(20):
        steps = torch.rand(100, 20, generator=generator, dtype=torch.float64)
        feasible = torch.flip(torch.cumsum(torch.flip(steps, (-1,)), -1), (-1,))
        feasible[:, 12:] = 0
        feasible = project_monotone_nonnegative(feasible, 12)  # enforce monotone after zeroing
        inner = ((points - projected) * (feasible - projected)).sum(-1)
        assert torch.all(inner <= 1e-12)


def test_basis_coefficients_split_diffuse_and_lobe():
    generator = torch.Generator().manual_seed(7)
    x = torch.randn(3, 4, 13, generator=generator, dtype=torch.float64)
    projected = project_basis_coefficients(x, 8)
    assert torch.equal(projected[..., 0], x[..., 0].clamp_min(0))
    assert torch.equal(projected[..., 1:], project_monotone_nonnegative(x[..., 1:], 8))
    assert torch.all(projected[..., 9:] == 0)
    weights = torch.rand(3, 4, 13, generator=generator, dtype=torch.float64) + 0.1
    weighted = project_basis_coefficients(x, 8, metric=weights)
    assert torch.equal(weighted[..., 1:], project_monotone_nonnegative(x[..., 1:], 8, metric=weights[..., 1:]))


def test_projections_float32():
    generator = torch.Generator().manual_seed(8)
    x = torch.randn(50, 10, generator=generator)
    s = project_simplex(x)
    assert s.dtype == torch.float32
    assert torch.allclose(s.sum(-1), torch.ones(50), atol=1e-6)
    m = project_monotone_nonnegative(x, 7)
    assert m.dtype == torch.float32 and torch.all(m[:, 1:] <= m[:, :-1]) and torch.all(m[:, 7:] == 0)
    np.testing.assert_allclose(m.double().numpy(), project_monotone_nonnegative(x.double(), 7).numpy(), atol=1e-6)
