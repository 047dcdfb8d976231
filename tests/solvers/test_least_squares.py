"""Batched least-squares QPs against per-problem reference solvers (proxsuite, scipy nnls)."""
import math

import numpy as np
import pytest
import scipy.optimize
import torch

from svflash.solvers import (
    NormalEquations,
    accelerated_projected_gradient,
    accumulate_normal_equations,
    basis_least_squares,
    least_squares_objective,
    nonnegative_least_squares,
    polish_simplex_face,
    project_basis_coefficients,
    project_simplex,
    quadratic_objective,
    ragged_normal_equations,
    ragged_simplex_least_squares,
    refine_basis_active_set,
    simplex_active_set,
    simplex_kkt_residual,
    simplex_least_squares,
    simplex_quadratic_program,
    weighted_normal_equations,
)

proxsuite = pytest.importorskip("proxsuite")

from svflash.solvers.reference import basis_reference, simplex_reference  # noqa: E402

# ---------------------------------------------------------------- references




def random_simplex_problems(problems, rows, bases, seed, conditioning=None, dtype=torch.float64):
    """Positive designs like BRDF values; optionally nearly collinear columns (ill-conditioned)."""
    generator = torch.Generator().manual_seed(seed)
    design = torch.rand(problems, rows, bases, generator=generator, dtype=torch.float64)
    if conditioning is not None:
        common = torch.rand(problems, rows, 1, generator=generator, dtype=torch.float64)
        design = common + conditioning * design
    design = design * torch.rand(problems, 1, bases, generator=generator, dtype=torch.float64) * 3
    with torch.random.fork_rng():  # Dirichlet draws from the global generator: seed it too
        torch.manual_seed(seed)
        truth = torch.distributions.Dirichlet(torch.full((bases,), 0.4, dtype=torch.float64)).sample((problems,))
    target = torch.einsum("pkb,pb->pk", design, truth)
    target = target + 0.05 * target.abs().mean() * torch.randn(problems, rows, generator=generator, dtype=torch.float64)
    weights = torch.rand(problems, rows, generator=generator, dtype=torch.float64)
    weights = weights * (torch.rand(problems, rows, generator=generator) < 0.8)
    return design.to(dtype), target.to(dtype), weights.to(dtype)


def relative_gap(ours, reference):
    return (ours - reference) / np.maximum(np.abs(reference), 1e-300)


def check_simplex_feasible(solution, atol=1e-7):
    assert torch.all(solution >= 0)
    assert torch.allclose(solution.sum(-1), torch.ones(solution.shape[0], dtype=solution.dtype), atol=atol)


def check_against_reference(design, target, weights, result, tolerance=1e-6):
    references = np.stack([simplex_reference(d, t, w) for d, t, w in
                           zip(design.numpy(), target.numpy(), weights.numpy())])
    ours = least_squares_objective(design, target, weights, result.solution).numpy()
    theirs = least_squares_objective(design, target, weights, torch.from_numpy(references)).numpy()
    assert relative_gap(ours, theirs).max() < tolerance
    return references


# ---------------------------------------------------------------- simplex least squares

@pytest.mark.parametrize("method", ["active_set", "fista"])
@pytest.mark.parametrize("conditioning", [None, 1e-3])
def test_simplex_least_squares_matches_proxsuite(conditioning, method):
    """Both solvers: the active set (default), and FISTA with its active-set polish."""
    design, target, weights = random_simplex_problems(60, 30, 9, seed=1, conditioning=conditioning)
    result = simplex_least_squares(design, target, weights, method=method)
    check_simplex_feasible(result.solution)
    check_against_reference(design, target, weights, result)
    assert torch.all(result.converged)
    if method == "fista":
        assert torch.all(result.iterations > 0)   # it really iterated (a vertex optimum takes 0 face solves)
    assert float(result.residual.max()) < 1e-8
    np.testing.assert_allclose(result.objective.numpy(),
                               least_squares_objective(design, target, weights, result.solution).numpy(),
                               rtol=1e-9, atol=1e-12)


def test_fista_alone_without_polish_matches_proxsuite():
    """The projected-gradient core by itself (no active-set polish), Jacobi and plain metric."""
    design, target, weights = random_simplex_problems(40, 40, 6, seed=2)
    for metric in ("jacobi", None):
        result = simplex_least_squares(design, target, weights, method="fista", polish=False, metric=metric,
                                       max_iter=20000)
        check_simplex_feasible(result.solution)
        check_against_reference(design, target, weights, result)
        assert torch.all(result.converged)
        assert float(result.iterations.float().mean()) > 10  # it really iterated


def test_momentum_accelerates():
    """Plain projected gradient needs ~77k iterations here; FISTA with restart ~1.4k."""
    design, target, weights = random_simplex_problems(20, 40, 6, seed=2, conditioning=0.05)
    result = simplex_least_squares(design, target, weights, method="fista", polish=False, max_iter=6000)
    assert torch.all(result.converged)
    assert float(result.iterations.float().mean()) < 4000
    check_against_reference(design, target, weights, result)


def test_underestimated_lipschitz_is_caught_by_curvature_test():
    design, target, weights = random_simplex_problems(30, 40, 6, seed=3)
    gram, linear, constant = weighted_normal_equations(design, target, weights)
    tiny = torch.full((30,), 1e-3, dtype=torch.float64)
    result = accelerated_projected_gradient(gram, linear, project_simplex, constant=constant, lipschitz=tiny,
                                            metric=None, max_iter=20000)
    # On the simplex only the curvature along feasible steps (sum d = 0) matters, so L may stay
    # below lambda_max(A); the test compares it with lambda_max(P A P), P = I - 11^T/n, the
    # largest curvature d^T A d / d^T d over those steps. A raise sets L = max(2 L, 1.1 d^T A d / d^T d)
    # only while L < d^T A d / d^T d <= lambda_max(P A P), so L ends below 2 lambda_max(P A P); it
    # must also have been raised to the order of that curvature, not left far below it.
    size = gram.shape[-1]
    centring = torch.eye(size, dtype=gram.dtype) - torch.ones(size, size, dtype=gram.dtype) / size
    feasible_curvature = torch.linalg.eigvalsh(centring @ gram @ centring)[:, -1]
    assert torch.all(result.lipschitz >= 0.5 * feasible_curvature)
    assert torch.all(result.lipschitz <= 2 * feasible_curvature * (1 + 1e-9))
    check_simplex_feasible(result.solution)
    check_against_reference(design, target, weights, result)


def test_reports_unconverged_problems_honestly():
    design, target, weights = random_simplex_problems(20, 30, 9, seed=15, conditioning=1e-4)
    result = simplex_least_squares(design, target, weights, method="fista", polish=False, max_iter=7, check_every=5)
    assert torch.all(result.iterations == 7)
    assert not bool(result.converged.any())
    assert float(result.residual.min()) > 1e-10
    check_simplex_feasible(result.solution)


def test_simplex_active_set_alone_from_uniform():
    """The polish by itself (no gradient steps) reaches the optimum from the uniform point."""
    design, target, weights = random_simplex_problems(50, 30, 9, seed=16, conditioning=1e-3)
    gram, linear, constant = weighted_normal_equations(design, target, weights)
    uniform = torch.full((50, 9), 1 / 9, dtype=torch.float64)
    refined = polish_simplex_face(gram, linear, uniform, rounds=40)
    check_simplex_feasible(refined, atol=1e-12)
    ours = quadratic_objective(gram, linear, refined, constant).numpy()
    references = np.stack([simplex_reference(d, t, w) for d, t, w in
                           zip(design.numpy(), target.numpy(), weights.numpy())])
    theirs = least_squares_objective(design, target, weights, torch.from_numpy(references)).numpy()
    assert relative_gap(ours, theirs).max() < 1e-9


def test_ill_conditioned_extreme():
    design, target, weights = random_simplex_problems(40, 25, 9, seed=4, conditioning=1e-5)
    result = simplex_least_squares(design, target, weights)
    check_simplex_feasible(result.solution)
    check_against_reference(design, target, weights, result)


def test_warm_start_and_float32():
    design, target, weights = random_simplex_problems(50, 30, 7, seed=5)
    exact = simplex_least_squares(design, target, weights, method="fista")
    warm = simplex_least_squares(design, target, weights, initial=exact.solution, method="fista")
    assert torch.all(warm.iterations <= exact.iterations)
    single = simplex_least_squares(design.float(), target.float(), weights.float())
    assert single.solution.dtype == torch.float32
    check_simplex_feasible(single.solution, atol=1e-5)
    ours = least_squares_objective(design, target, weights, single.solution.double())
    assert float(relative_gap(ours.numpy(), exact.objective.numpy()).max()) < 1e-4


def test_ragged_equals_padded_and_flags_empty_groups():
    design, target, weights = random_simplex_problems(30, 20, 5, seed=6)
    weights[7] = 0  # a vertex that is never seen
    padded = simplex_least_squares(design, target, weights)
    generator = torch.Generator().manual_seed(0)
    keep = weights.reshape(-1) > 0
    rows = design.reshape(-1, 5)[keep]
    values = target.reshape(-1)[keep]
    row_weights = weights.reshape(-1)[keep]
    group = torch.arange(30).repeat_interleave(20)[keep]
    order = torch.randperm(rows.shape[0], generator=generator)  # unsorted groups
    ragged = ragged_simplex_least_squares(rows[order], values[order], row_weights[order], group[order], 30)
    assert ragged.solution.shape == (30, 5)
    torch.testing.assert_close(ragged.solution, padded.solution, atol=1e-9, rtol=0)
    torch.testing.assert_close(ragged.objective, padded.objective, atol=1e-10, rtol=1e-9)
    assert bool(ragged.no_data[7]) and int(ragged.no_data.sum()) == 1
    assert torch.allclose(ragged.solution[7], torch.full((5,), 0.2, dtype=torch.float64))
    assert bool(padded.no_data[7])


# ---------------------------------------------------------------- the batched active-set method

def reference_objectives(design, target, weights):
    """Objectives of the per-problem proxsuite answers: as returned, and projected onto the
    simplex (proxsuite stops at eps_abs 1e-10, so its sum-to-one may be off by that, which
    can put it slightly below the constrained optimum; made feasible it can only be above)."""
    references = torch.from_numpy(np.stack([simplex_reference(d, t, w) for d, t, w in
                                            zip(design.numpy(), target.numpy(), weights.numpy())]))
    return (least_squares_objective(design, target, weights, references).numpy(),
            least_squares_objective(design, target, weights, project_simplex(references)).numpy())


def check_against_proxsuite(design, target, weights, solution):
    """Ours never above proxsuite's objective (by more than 1e-8 relative) nor above its
    answer made feasible (by more than 1e-12); relative to the objective, or to 1e-12 of
    ``1/2 sum r t^2`` where the optimum is 0."""
    raw, feasible = reference_objectives(design, target, weights)
    ours = least_squares_objective(design, target, weights, solution).numpy()
    floor = 1e-12 * 0.5 * (weights * target * target).sum(-1).numpy()
    assert ((ours - raw) / np.maximum(np.abs(raw), floor)).max() < 1e-8
    assert ((ours - feasible) / np.maximum(np.abs(feasible), floor)).max() < 1e-12
    return ours


@pytest.mark.parametrize("bases", [2, 5, 9, 13])
@pytest.mark.parametrize("conditioning", [None, 1e-3, 1e-6])
def test_simplex_active_set_matches_proxsuite(bases, conditioning):
    design, target, weights = random_simplex_problems(40, 3 * bases + 6, bases, seed=20 + bases,
                                                      conditioning=conditioning)
    gram, linear, _ = weighted_normal_equations(design, target, weights)
    result = simplex_active_set(gram, linear)
    assert torch.all(result.converged)
    check_simplex_feasible(result.solution, atol=1e-13)
    assert float(simplex_kkt_residual(gram, linear, result.solution).max()) < 1e-12
    check_against_proxsuite(design, target, weights, result.solution)
    # no cycling: fewer face solves than bases on average (measured 0.9-10.3 for B = 2-13),
    # at most twice as many in the worst case (the cap is 4 B + 8)
    assert float(result.rounds.double().mean()) <= bases and int(result.rounds.max()) <= 2 * bases


def test_simplex_face_solve_matches_dense_kkt_system():
    """The structure-of-arrays face solve against numpy on the bordered KKT system."""
    from svflash.solvers.active_set import _face_minimiser, _packed_face_minimiser
    design, target, weights = random_simplex_problems(30, 25, 7, seed=31, conditioning=1e-2)
    gram, linear, _ = weighted_normal_equations(design, target, weights)
    generator = torch.Generator().manual_seed(3)
    scattered = torch.rand(30, 7, generator=generator) < 0.5
    scattered[torch.arange(30), torch.randint(0, 7, (30,), generator=generator)] = True
    sparse = torch.zeros(30, 7, dtype=torch.bool)      # at most 3 indices: a 3x3 packed block
    sparse[torch.arange(30).unsqueeze(-1), torch.randint(0, 7, (30, 3), generator=generator)] = True
    soa_gram, soa_linear = gram.permute(1, 2, 0).contiguous(), linear.T.contiguous()
    cases = [(_packed_face_minimiser(soa_gram, soa_linear, chosen.T.contiguous()).T, chosen)
             for chosen in (scattered, sparse, torch.ones(30, 7, dtype=torch.bool))]
    # the unpacked solve with the last support coordinate as the pivot
    last = 6 - torch.flip(scattered, (1,)).to(torch.uint8).argmax(1)
    cases.append((_face_minimiser(soa_gram, soa_linear, scattered.T.to(torch.float64).contiguous(), last).T,
                  scattered))
    assert int(sparse.sum(-1).max()) <= 3 and int(scattered.sum(-1).min()) < 7
    for solved, supports in cases:
        for face, a, b, s_ in zip(solved.numpy(), gram.numpy(), linear.numpy(), supports.numpy()):
            index = np.flatnonzero(s_)
            k = index.size
            system = np.zeros((k + 1, k + 1))
            system[:k, :k] = a[np.ix_(index, index)]
            system[:k, k] = system[k, :k] = 1
            expected = np.zeros(7)
            expected[index] = np.linalg.solve(system, np.concatenate([b[index], [1.0]]))[:k]
            np.testing.assert_allclose(face, expected, rtol=0, atol=1e-9 * np.abs(expected).max())
            assert np.all(face[~s_] == 0)
            assert abs(face.sum() - 1) < 1e-12


def brute_force_simplex(design, target):
    """Exact optimum of small simplex least squares by trying every support: each face
    minimiser from numpy's bordered KKT solve, the best feasible one by its residuals."""
    best = []
    for rows, goal in zip(design.numpy(), target.numpy()):
        size = rows.shape[1]
        candidates = []
        for mask in range(1, 2 ** size):
            index = [b for b in range(size) if mask >> b & 1]
            k = len(index)
            system = np.zeros((k + 1, k + 1))
            system[:k, :k] = rows[:, index].T @ rows[:, index]
            system[:k, k] = system[k, :k] = 1
            try:
                face = np.linalg.solve(system, np.concatenate([rows[:, index].T @ goal, [1.0]]))[:k]
            except np.linalg.LinAlgError:
                continue
            if np.all(face >= 0):
                weights = np.zeros(size)
                weights[index] = face
                candidates.append((0.5 * np.sum((rows @ weights - goal) ** 2), weights))
        best.append(min(candidates, key=lambda pair: pair[0])[1])
    return torch.from_numpy(np.stack(best))


def test_simplex_active_set_with_bases_of_very_different_magnitudes():
    """A basis 10^3-10^6 times larger than the others must not blur them (the multiplier
    test is per coordinate, the face solves have no global ridge). Bases 0 and 1 are nearly collinear and the target
    mixes them: the optimum lies on an ill-conditioned face. Against every support tried."""
    generator = torch.Generator().manual_seed(3)
    design = torch.rand(200, 30, 4, generator=generator, dtype=torch.float64)
    design[:, :, 1] = design[:, :, 0] + 1e-3 * torch.rand(200, 30, generator=generator, dtype=torch.float64)
    target = 0.5 * (design[:, :, 0] + design[:, :, 1]) + 1e-3 * torch.randn(200, 30, generator=generator,
                                                                            dtype=torch.float64)
    for factor in (1.0, 1e3, 1e6):
        scaled = design.clone()
        scaled[:, :, 3] *= factor
        best = least_squares_objective(scaled, target, None, brute_force_simplex(scaled, target))
        gram, linear, constant = weighted_normal_equations(scaled, target)
        # FISTA's steps (Jacobi metric) stall when the diagonal spans 12 decades: only to 1e3
        for method in ("active_set", "fista") if factor <= 1e3 else ("active_set",):
            result = simplex_quadratic_program(gram, linear, constant, method=method)
            assert torch.all(result.converged), (factor, method)
            ours = least_squares_objective(scaled, target, None, result.solution)
            assert float(((ours - best) / best).max()) < 1e-10, (factor, method)


@pytest.mark.parametrize("offset", [1e-7, 1e-9, 1e-11])
def test_simplex_active_set_on_nearly_degenerate_faces(offset):
    """A basis within ``offset`` of the mean of two others: the curvature along that
    direction (offset^2) is below rounding while the slope (offset) is not. Found by a
    review: zeroing such unknowns stopped at non-optimal points or cycled. Against the brute
    force over every support."""
    generator = torch.Generator().manual_seed(41)
    design = torch.rand(150, 8, 5, generator=generator, dtype=torch.float64)
    design[:, :, 4] = 0.5 * (design[:, :, 0] + design[:, :, 1]) + offset * torch.rand(150, 8, generator=generator,
                                                                                        dtype=torch.float64)
    target = torch.rand(150, 8, generator=generator, dtype=torch.float64)
    gram, linear, constant = weighted_normal_equations(design, target)
    result = simplex_active_set(gram, linear)
    assert torch.all(result.converged) and int(result.rounds.max()) <= 10
    best = least_squares_objective(design, target, None, brute_force_simplex(design, target))
    ours = least_squares_objective(design, target, None, result.solution)
    assert float(((ours - best) / (0.5 * (target * target).sum(-1))).max()) < 1e-12


def test_simplex_active_set_degenerate_problems():
    """Identical bases (singular faces), no data, a single basis, vertex and interior optima."""
    design, target, weights = random_simplex_problems(6, 20, 4, seed=33)
    design[0, :, 1] = design[0, :, 0]              # two identical bases: the optimum is a segment
    weights[1] = 0                                  # no data: every point is optimal
    target[2] = design[2, :, 3]                     # exactly basis 3: the optimum is that vertex
    target[3] = design[3] @ torch.tensor([0.25, 0.25, 0.25, 0.25], dtype=torch.float64)  # interior
    gram, linear, _ = weighted_normal_equations(design, target, weights)
    result = simplex_active_set(gram, linear)
    assert torch.all(result.converged)
    check_simplex_feasible(result.solution, atol=1e-13)
    keep = [0, 2, 3, 4, 5]
    check_against_proxsuite(design[keep], target[keep], weights[keep], result.solution[keep])
    assert float(least_squares_objective(design, target, weights, result.solution)[1]) == 0
    assert torch.equal(result.solution[2], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(result.solution[3], torch.full((4,), 0.25, dtype=torch.float64), atol=1e-12, rtol=0)
    one = simplex_active_set(gram[:, :1, :1], linear[:, :1])
    assert torch.equal(one.solution, torch.ones(6, 1, dtype=torch.float64))


def test_simplex_active_set_warm_start_chunks_and_float32():
    design, target, weights = random_simplex_problems(60, 30, 9, seed=34, conditioning=1e-3)
    gram, linear, constant = weighted_normal_equations(design, target, weights)
    cold = simplex_active_set(gram, linear)
    # Problems are independent columns of the blocks: any chunking gives the same answers (to
    # an ulp: a block's largest support decides whether its faces are packed).
    chunked = simplex_active_set(gram, linear, chunk_size=7)
    torch.testing.assert_close(chunked.solution, cold.solution, atol=1e-15, rtol=0)
    assert torch.equal(chunked.rounds, cold.rounds)
    # From the optimum itself: one face solve confirms it.
    again = simplex_active_set(gram, linear, initial=cold.solution)
    assert torch.all(again.rounds == 1)
    torch.testing.assert_close(again.solution, cold.solution, atol=1e-14, rtol=0)
    # From random feasible points: the same optimum.
    with torch.random.fork_rng():
        torch.manual_seed(38)
        start = torch.distributions.Dirichlet(torch.ones(9, dtype=torch.float64)).sample((60,))
    warm = simplex_active_set(gram, linear, initial=start)
    assert torch.all(warm.converged)
    gap = (quadratic_objective(gram, linear, warm.solution, constant)
           - quadratic_objective(gram, linear, cold.solution, constant))
    assert float(gap.abs().max()) <= 1e-12 * float(constant.abs().max())
    design, target, weights = random_simplex_problems(60, 30, 9, seed=37)   # well conditioned
    gram, linear, _ = weighted_normal_equations(design, target, weights)
    single = simplex_active_set(gram.float(), linear.float())
    assert single.solution.dtype == torch.float32
    check_simplex_feasible(single.solution, atol=1e-5)
    ours = least_squares_objective(design, target, weights, single.solution.double()).numpy()
    exact = least_squares_objective(design, target, weights, simplex_active_set(gram, linear).solution).numpy()
    assert relative_gap(ours, exact).max() < 1e-4


def test_unconverged_active_set_problems_go_on_to_fista(monkeypatch):
    """Capped at one face solve, most problems stop early; the FISTA fallback finishes them."""
    import svflash.solvers.least_squares as least_squares_module
    design, target, weights = random_simplex_problems(30, 30, 9, seed=35, conditioning=1e-3)
    gram, linear, constant = weighted_normal_equations(design, target, weights)
    capped = simplex_active_set(gram, linear, max_rounds=1)
    assert int((~capped.converged).sum()) >= 20
    monkeypatch.setattr(least_squares_module, "simplex_active_set",
                        lambda g, b, initial=None, max_rounds=1: simplex_active_set(g, b, initial=initial,
                                                                                   max_rounds=max_rounds))
    result = simplex_least_squares(design, target, weights)
    assert torch.all(result.converged)
    assert torch.all(result.iterations[~capped.converged] > 1)  # gradient iterations were added
    check_against_reference(design, target, weights, result, tolerance=1e-9)


def test_problems_with_nan_or_infinite_data_are_reported_not_solved():
    design, target, weights = random_simplex_problems(6, 20, 4, seed=39)
    gram, linear, constant = weighted_normal_equations(design, target, weights)
    gram[1, 0, 2] = float("nan")
    linear[3, 1] = float("inf")
    clean = simplex_active_set(gram[[0, 2, 4, 5]], linear[[0, 2, 4, 5]])
    for method in ("active_set", "fista"):
        result = simplex_quadratic_program(gram, linear, constant, method=method)
        assert result.converged.tolist() == [True, False, True, False, True, True], method
        assert torch.isnan(result.solution[[1, 3]]).all(), method
        torch.testing.assert_close(result.solution[[0, 2, 4, 5]], clean.solution, atol=1e-12, rtol=0)
    direct = simplex_active_set(gram, linear, initial=torch.full((6, 4), float("nan"), dtype=torch.float64))
    assert direct.converged.tolist() == [True, False, True, False, True, True]
    torch.testing.assert_close(direct.solution[[0, 2, 4, 5]], clean.solution, atol=1e-12, rtol=0)


def test_unknown_method_is_refused_with_the_choices():
    design, target, weights = random_simplex_problems(3, 10, 3, seed=40)
    with pytest.raises(ValueError, match="active_set, fista"):
        simplex_least_squares(design, target, weights, method="newton")


def test_ragged_normal_equations_against_a_loop_over_groups():
    """Groups of very different sizes (0 to 70 rows), blocks forced small, rows shuffled."""
    generator = torch.Generator().manual_seed(36)
    sizes = torch.tensor([0, 1, 70, 3, 0, 12, 5, 40, 2, 9])
    group = torch.repeat_interleave(torch.arange(10), sizes)
    order = torch.randperm(group.numel(), generator=generator)
    group = group[order]
    design = torch.rand(group.numel(), 4, generator=generator, dtype=torch.float64)
    target = torch.rand(group.numel(), generator=generator, dtype=torch.float64)
    weights = torch.rand(group.numel(), generator=generator, dtype=torch.float64)
    weights[::5] = 0
    for block_entries, row_weights in ((1, weights), (200, weights), (1 << 22, weights), (200, None)):
        gram, linear, constant, rows = ragged_normal_equations(design, target, row_weights, group, 10,
                                                               block_entries=block_entries)
        for g in range(10):
            mine = group == g
            q, t = design[mine], target[mine]
            w = weights[mine] if row_weights is not None else torch.ones_like(t)
            torch.testing.assert_close(gram[g], (q * w[:, None]).T @ q, atol=1e-13, rtol=1e-13)
            torch.testing.assert_close(linear[g], (q * (w * t)[:, None]).sum(0), atol=1e-13, rtol=1e-13)
            torch.testing.assert_close(constant[g], 0.5 * (w * t * t).sum(), atol=1e-13, rtol=1e-13)
            assert int(rows[g]) == int((w > 0).sum())
    empty = ragged_normal_equations(design[:0], target[:0], None, group[:0], 0)
    assert [tuple(part.shape) for part in empty] == [(0, 4, 4), (0, 4), (0,), (0,)]


# ---------------------------------------------------------------- non-negative least squares

@pytest.mark.parametrize("conditioning", [None, 1e-3])
def test_nonnegative_least_squares_matches_scipy_nnls(conditioning):
    design, target, weights = random_simplex_problems(40, 30, 8, seed=7, conditioning=conditioning)
    target = target - 0.3 * target.mean()  # some coordinates at zero
    result = nonnegative_least_squares(design, target, weights)
    assert torch.all(result.solution >= 0)
    root = weights.sqrt()
    for p in range(40):
        reference, _ = scipy.optimize.nnls((design[p] * root[p, :, None]).numpy(), (target[p] * root[p]).numpy())
        ours = float(least_squares_objective(design[p:p + 1], target[p:p + 1], weights[p:p + 1],
                                             result.solution[p:p + 1]))
        theirs = float(least_squares_objective(design[p:p + 1], target[p:p + 1], weights[p:p + 1],
                                               torch.from_numpy(reference).unsqueeze(0)))
        assert (ours - theirs) / theirs < 1e-6


def test_nonnegative_fista_alone():
    design, target, weights = random_simplex_problems(20, 40, 5, seed=8)
    result = nonnegative_least_squares(design, target - 0.2 * target.mean(), weights, polish=False, max_iter=20000)
    root = weights.sqrt()
    for p in range(20):
        reference, _ = scipy.optimize.nnls((design[p] * root[p, :, None]).numpy(),
                                           ((target[p] - 0.2 * target.mean()) * root[p]).numpy())
        theirs = 0.5 * np.sum(weights[p].numpy()
                              * ((design[p].numpy() @ reference) - (target[p] - 0.2 * target.mean()).numpy()) ** 2)
        assert (float(result.objective[p]) - theirs) / theirs < 1e-6


# ---------------------------------------------------------------- normal equations

def dense_rows(indices, values, columns):
    dense = np.zeros((indices.shape[0], columns))
    for i in range(indices.shape[0]):
        for s in range(indices.shape[1]):
            dense[i, indices[i, s]] += values[i, s]
    return dense


@pytest.mark.parametrize("min_group_rows", [1, 10 ** 9])
def test_accumulate_normal_equations_matches_dense(min_group_rows):
    """Grouped (matrix product per pattern) and scatter paths, repeated columns, chunks."""
    generator = torch.Generator().manual_seed(9)
    rows, columns = 3000, 25
    patterns = torch.randint(0, columns, (12, 4), generator=generator)
    patterns[0, 1] = patterns[0, 0]  # a repeated column inside a row
    indices = patterns[torch.randint(0, 12, (rows,), generator=generator)]
    indices[:300] = torch.randint(0, columns, (300, 4), generator=generator)  # unique patterns too
    values = torch.rand(rows, 4, generator=generator, dtype=torch.float64)
    targets = torch.rand(rows, 3, generator=generator, dtype=torch.float64)
    weights = torch.rand(rows, generator=generator, dtype=torch.float64)
    equations = accumulate_normal_equations(indices, values, targets, weights, columns, chunk_size=700,
                                            min_group_rows=min_group_rows)
    dense = dense_rows(indices.numpy(), values.numpy(), columns)
    w = weights.numpy()
    np.testing.assert_allclose(equations.gram.numpy(), (dense * w[:, None]).T @ dense, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(equations.rhs.numpy(), ((dense * w[:, None]).T @ targets.numpy()).T,
                               rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(equations.constant.numpy(), 0.5 * (w[:, None] * targets.numpy() ** 2).sum(0), rtol=1e-12)
    assert equations.rows == rows
    # Streaming: two calls into the same accumulators equal one call.
    half = NormalEquations.zeros(columns, 3)
    accumulate_normal_equations(indices[:1500], values[:1500], targets[:1500], weights[:1500], columns, out=half)
    accumulate_normal_equations(indices[1500:], values[1500:], targets[1500:], weights[1500:], columns, out=half)
    np.testing.assert_allclose(half.gram.numpy(), equations.gram.numpy(), rtol=1e-12, atol=1e-10)


def test_accumulate_per_channel_weights_and_vector_targets():
    generator = torch.Generator().manual_seed(10)
    indices = torch.randint(0, 10, (500, 3), generator=generator)
    values = torch.rand(500, 3, generator=generator, dtype=torch.float64)
    targets = torch.rand(500, 2, generator=generator, dtype=torch.float64)
    weights = torch.rand(500, 2, generator=generator, dtype=torch.float64)
    equations = accumulate_normal_equations(indices, values, targets, weights, 10)
    dense = dense_rows(indices.numpy(), values.numpy(), 10)
    assert equations.gram.shape == (2, 10, 10)
    for c in range(2):
        w = weights[:, c].numpy()
        np.testing.assert_allclose(equations.gram[c].numpy(), (dense * w[:, None]).T @ dense, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(equations.rhs[c].numpy(), (dense * w[:, None]).T @ targets[:, c].numpy(), rtol=1e-12)
    single = accumulate_normal_equations(indices, values, targets[:, 0], weights[:, 0], 10)
    assert single.rhs.shape == (10,) and single.constant.shape == ()
    np.testing.assert_allclose(single.gram.numpy(), equations.gram[0].numpy(), rtol=1e-12)


# ---------------------------------------------------------------- basis least squares

def channel_objective(equations, channel, x):
    """1/2 x'Gx - b_c'x + const_c with the shared Gram matrix, in numpy."""
    gram = equations.gram.numpy()
    return 0.5 * x @ gram @ x - equations.rhs[channel].numpy() @ x + float(equations.constant[channel])


def cook_torrance_rows(count, num_bases, bins, seed, bump=False):
    """Sparse rows w_b [1/pi, g(1-a), g a] at (diffuse, node j, node j+1) of every basis.

    ``bump``: the true lobes rise again mid-way (not monotone), so the fit pools bins in the
    middle, between free pools: the active set then has interior pools.
    """
    generator = torch.Generator().manual_seed(seed)
    position = torch.sqrt(torch.rand(count, generator=generator, dtype=torch.float64) * 0.95) * (bins - 1)
    lower = position.floor().clamp(0, bins - 2)
    upper = position - lower
    lower = lower.long()
    g = 0.25 / torch.cos(position / (bins - 1) * 1.2) ** 2
    mix = torch.distributions.Dirichlet(torch.full((num_bases,), 0.5, dtype=torch.float64)).sample((count,))
    local = torch.stack([torch.full_like(g, 1 / math.pi), g * (1 - upper), g * upper], -1)
    values = (mix.unsqueeze(-1) * local.unsqueeze(1)).reshape(count, -1)
    offsets = torch.arange(num_bases).unsqueeze(0) * (bins + 1)
    columns = torch.stack([offsets.expand(count, -1), offsets + 1 + lower.unsqueeze(-1),
                           offsets + 2 + lower.unsqueeze(-1)], -1).reshape(count, -1)
    nodes = torch.arange(bins, dtype=torch.float64)
    lobes = [2.0 * torch.exp(-nodes / (2 + 3 * b)) for b in range(num_bases)]
    if bump:
        lobes = [lobe + 0.8 * torch.exp(-0.5 * ((nodes - bins / 2) / 1.2) ** 2) for lobe in lobes]
    true = torch.stack([torch.cat([torch.tensor([0.3 + 0.2 * b]), lobe])
                        for b, lobe in enumerate(lobes)])  # (B, M + 1)
    dense = torch.zeros(count, num_bases * (bins + 1), dtype=torch.float64)
    dense.scatter_add_(1, columns, values)
    clean = dense @ true.reshape(-1)
    targets = torch.stack([clean * (1 + 0.1 * torch.randn(count, generator=generator, dtype=torch.float64))
                           for _ in range(3)], -1)
    weights = torch.rand(count, generator=generator, dtype=torch.float64)
    return columns, values, targets, weights


@pytest.mark.parametrize("cutoff", [9, 14])
def test_basis_least_squares_matches_proxsuite(cutoff):
    num_bases, bins = 3, 14
    columns, values, targets, weights = cook_torrance_rows(20000, num_bases, bins, seed=11)
    size = num_bases * (bins + 1)
    equations = accumulate_normal_equations(columns, values, targets, weights, size)
    result = basis_least_squares(equations.gram, equations.rhs, cutoff, num_bases=num_bases,
                                 constant=equations.constant)
    assert result.solution.shape == (3, size)
    blocks = result.solution.reshape(3, num_bases, bins + 1)
    assert torch.all(blocks[..., 0] >= 0)
    lobe = blocks[..., 1:]
    assert torch.all(lobe[..., 1:] <= lobe[..., :-1])  # exactly monotone
    assert torch.all(lobe >= 0)
    assert torch.all(lobe[..., cutoff:] == 0)          # exactly zero past the cut-off
    gram = equations.gram.numpy()
    for c in range(3):
        reference = basis_reference(gram, equations.rhs[c].numpy(), num_bases, bins, cutoff)
        ours = channel_objective(equations, c, result.solution[c].numpy())
        assert relative_gap(ours, channel_objective(equations, c, reference)) < 1e-6
    assert torch.all(result.converged)
    assert float(result.residual.max()) < 1e-6


def test_separable_basis_qp_is_solved_by_component_with_the_joint_minimiser():
    """Bases no observation mixes (K-means' one-hot start) make the basis QP separable: it is
    solved as one smaller problem per group of coupled bases, to the joint minimiser."""
    from svflash.solvers.least_squares import _basis_least_squares_joint, basis_components

    num_bases, bins, cutoff = 4, 12, 9
    columns, values, targets, weights = cook_torrance_rows(12000, num_bases, bins, seed=21, bump=True)
    groups = [[0], [1, 2], [3]]
    keep = torch.zeros(len(values), num_bases, 1, dtype=torch.float64)
    for row, group in enumerate(groups):
        keep[row::len(groups), group] = 1.0  # each row sees the bases of one group only
    values = (values.reshape(len(values), num_bases, 3) * keep).reshape(len(values), -1)
    size = num_bases * (bins + 1)
    equations = accumulate_normal_equations(columns, values, targets, weights, size)
    gram = equations.channel_gram().contiguous()
    assert basis_components(gram, num_bases) == [groups] * 3
    split = basis_least_squares(gram, equations.rhs, cutoff, num_bases=num_bases, constant=equations.constant,
                                tol=1e-11)
    joint = _basis_least_squares_joint(gram, equations.rhs, cutoff, num_bases, equations.constant, None, 1e-11,
                                       20000, 25, True, 64, "jacobi", None)
    assert torch.all(split.converged) and float(split.residual.max()) < 1e-9
    exact = quadratic_objective(gram, equations.rhs, split.solution, equations.constant)
    torch.testing.assert_close(split.objective, exact, rtol=1e-12, atol=0)  # the groups' objectives add up
    assert float(relative_gap(exact.numpy(), joint.objective.numpy()).max()) < 1e-10
    torch.testing.assert_close(split.solution, joint.solution, atol=1e-6 * float(joint.solution.abs().max()), rtol=0)
    lobe = split.solution.reshape(3, num_bases, bins + 1)[..., 1:]
    assert torch.all(lobe[..., 1:] <= lobe[..., :-1]) and torch.all(lobe[..., cutoff:] == 0)
    coupled = accumulate_normal_equations(*cook_torrance_rows(2000, num_bases, bins, seed=22), size)
    assert basis_components(coupled.channel_gram(), num_bases) == [[[0, 1, 2, 3]]] * 3  # mixed: one problem


def test_basis_fista_alone_and_projection_is_feasible():
    num_bases, bins, cutoff = 2, 10, 7
    columns, values, targets, weights = cook_torrance_rows(5000, num_bases, bins, seed=12)
    size = num_bases * (bins + 1)
    equations = accumulate_normal_equations(columns, values, targets, weights, size)
    result = basis_least_squares(equations.gram, equations.rhs, cutoff, num_bases=num_bases,
                                 constant=equations.constant, polish=False, max_iter=50000)
    blocks = result.solution.reshape(3, num_bases, bins + 1)
    torch.testing.assert_close(project_basis_coefficients(blocks, cutoff), blocks, atol=0, rtol=0)
    gram = equations.gram.numpy()
    for c in range(3):
        reference = basis_reference(gram, equations.rhs[c].numpy(), num_bases, bins, cutoff)
        ours = channel_objective(equations, c, result.solution[c].numpy())
        assert relative_gap(ours, channel_objective(equations, c, reference)) < 1e-6


def test_basis_active_set_alone_from_zero_and_float32():
    num_bases, bins, cutoff = 2, 12, 9
    columns, values, targets, weights = cook_torrance_rows(8000, num_bases, bins, seed=17, bump=True)
    size = num_bases * (bins + 1)
    equations = accumulate_normal_equations(columns, values, targets, weights, size)
    gram = equations.channel_gram().contiguous()
    refined = refine_basis_active_set(gram, equations.rhs, torch.zeros(3, size, dtype=torch.float64), num_bases,
                                      cutoff, rounds=400)
    blocks = refined.reshape(3, num_bases, bins + 1)
    lobe = blocks[..., 1:1 + cutoff]
    pools = (lobe[..., 1:] == lobe[..., :-1]) & (lobe[..., 1:] > 0)
    assert bool(pools.any()) and bool((~pools).any())  # interior pools and free bins
    torch.testing.assert_close(project_basis_coefficients(blocks, cutoff), blocks, atol=1e-14, rtol=0)
    ours = quadratic_objective(gram, equations.rhs, refined, equations.constant).numpy()
    for c in range(3):
        reference = basis_reference(gram[c].numpy(), equations.rhs[c].numpy(), num_bases, bins, cutoff)
        theirs = float(quadratic_objective(gram[c:c + 1], equations.rhs[c:c + 1], torch.from_numpy(reference)[None],
                                           equations.constant[c:c + 1]))
        assert relative_gap(ours[c], theirs) < 1e-9
    single = basis_least_squares(equations.gram.float(), equations.rhs.float(), cutoff, num_bases=num_bases,
                                 constant=equations.constant.float())
    assert single.solution.dtype == torch.float32
    lobe = single.solution.reshape(3, num_bases, bins + 1)[..., 1:]
    assert torch.all(lobe[..., 1:] <= lobe[..., :-1]) and torch.all(lobe[..., cutoff:] == 0)
    exact = quadratic_objective(gram, equations.rhs, single.solution.double(), equations.constant).numpy()
    assert relative_gap(exact, ours).max() < 1e-4


# ---------------------------------------------------------------- devices

@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available on this machine")
def test_cuda_path_runs_and_agrees_with_cpu():
    design, target, weights = random_simplex_problems(200, 30, 9, seed=13)
    cpu = simplex_least_squares(design, target, weights)
    for dtype in (torch.float64, torch.float32):
        gpu = simplex_least_squares(design.cuda().to(dtype), target.cuda().to(dtype), weights.cuda().to(dtype))
        assert gpu.solution.is_cuda and gpu.solution.dtype == dtype
        atol = 1e-7 if dtype == torch.float64 else 1e-3
        torch.testing.assert_close(gpu.solution.double().cpu(), cpu.solution, atol=atol, rtol=0)
    num_bases, bins = 2, 10
    columns, values, targets, row_weights = cook_torrance_rows(3000, num_bases, bins, seed=14)
    equations = accumulate_normal_equations(columns.cuda(), values.cuda(), targets.cuda(), row_weights.cuda(),
                                            num_bases * (bins + 1))
    result = basis_least_squares(equations.gram, equations.rhs, 7, num_bases=num_bases, constant=equations.constant)
    assert result.solution.is_cuda and torch.all(result.converged)


# ---------------------------------------------------------------- simplex lobes with free albedo

def partial_simplex_problems(problems, rows, lobes, channels, seed, conditioning=None):
    """Rows like the free-diffuse weights problem: lobe values in every row, one albedo column
    per row (its channel); some albedo truly 0, some channels never observed."""
    design, target, weights = random_simplex_problems(problems, rows, lobes, seed, conditioning)
    generator = torch.Generator().manual_seed(seed + 1)
    channel = torch.randint(0, channels, (problems, rows), generator=generator)
    albedo_columns = torch.nn.functional.one_hot(channel, channels).double() * 0.3
    albedo = torch.rand(problems, channels, generator=generator, dtype=torch.float64)
    albedo = albedo * (torch.rand(problems, channels, generator=generator) > 0.3)
    design = torch.cat([design, albedo_columns], dim=-1)
    target = target + torch.einsum("pkc,pc->pk", albedo_columns, albedo)
    target = target - 0.2 * (torch.rand(problems, 1, generator=generator, dtype=torch.float64) < 0.2) * target.abs()
    unobserved = torch.rand(problems, generator=generator) < 0.1       # a channel no row of the problem has
    design[unobserved, :, lobes] = 0.0
    return design, target, weights


@pytest.mark.parametrize("conditioning", [None, 1e-3])
def test_partial_simplex_matches_proxsuite(conditioning):
    from svflash.solvers import partial_simplex_kkt_residual, partial_simplex_quadratic_program
    from svflash.solvers.reference import proxsuite_qp

    lobes, channels = 4, 3
    design, target, weights = partial_simplex_problems(120, 30, lobes, channels, seed=3, conditioning=conditioning)
    gram, linear, constant = weighted_normal_equations(design, target, weights)
    result = partial_simplex_quadratic_program(gram, linear, lobes, constant)
    assert bool(result.converged.all()), result.residual.max()
    solution = result.solution
    assert torch.all(solution >= 0)
    assert torch.allclose(solution[:, :lobes].sum(-1), torch.ones(len(solution), dtype=torch.float64))
    size = lobes + channels
    equality = np.concatenate([np.ones(lobes), np.zeros(channels)])[None]
    gaps = []
    for p in range(len(gram)):
        hessian, gradient = gram[p].numpy(), -linear[p].numpy()
        reference = proxsuite_qp(hessian, gradient, equality, np.ones(1), np.eye(size), np.zeros(size))
        objective = lambda x: 0.5 * x @ hessian @ x + gradient @ x
        gaps.append((objective(solution[p].numpy()) - objective(reference)) / max(abs(objective(reference)), 1e-300))
    assert max(gaps) < 1e-7, max(gaps)
    assert float(partial_simplex_kkt_residual(gram, linear, solution, lobes).max()) < 1e-9
    # albedo that is truly absent comes out 0 exactly where the unconstrained optimum is negative
    assert int((solution[:, lobes:] == 0).sum()) > 0


def test_partial_simplex_without_free_part_is_the_simplex_qp():
    from svflash.solvers import partial_simplex_quadratic_program

    design, target, weights = random_simplex_problems(50, 20, 5, seed=4)
    gram, linear, constant = weighted_normal_equations(design, target, weights)
    ours = partial_simplex_quadratic_program(gram, linear, 5, constant).solution
    theirs = simplex_quadratic_program(gram, linear, constant).solution
    assert torch.allclose(ours, theirs, atol=1e-10)
