"""The reflectance sub-problems against ground truth and slow references."""
import math

import pytest
import torch

from svflash import registry
from svflash.brdf import BrdfModel
from svflash.geometry.mesh import safe_normalize
from svflash.reflectance import (
    fit_basis,
    fit_normals,
    fit_weights,
    kmeans_weights,
    median_brightness_colours,
    reflectance_rows,
    row_weights,
)
from svflash.testing import check_stage


@pytest.fixture(scope="module")
def scene():
    from svflash.testing import small_scene
    return small_scene(num_photos=12, resolution=64, num_basis=2)


@pytest.fixture(scope="module")
def exact(scene):
    """The scene's observations with radiance replaced by the model's exact value at each
    vertex (the rendered photos differ from it by pixel sampling at 64x64)."""
    import dataclasses

    from svflash.brdf import shade

    capture, truth = scene
    obs = truth.observations
    radiance = shade(truth.basis, truth.weights[obs.vertex], obs.light, obs.view, truth.normals[obs.vertex],
                     obs.irradiance)
    return truth.replace(observations=dataclasses.replace(obs, radiance=radiance))


def weighted_relative_residual(rows, basis, weights, vertex):
    from svflash.brdf import apply_design
    predicted = (apply_design(rows.design, basis) * weights[vertex].unsqueeze(-1)).sum(1)
    w = rows.weight.unsqueeze(-1)
    return float((((predicted - rows.target) ** 2 * w).sum() / ((rows.target ** 2) * w).sum()).sqrt())


def test_row_weights_match_the_formula():
    cos_light = torch.tensor([0.5, -0.1, 1.0], dtype=torch.float64)
    theta = torch.tensor([0.3, 0.2, 0.0], dtype=torch.float64)
    confidence = torch.tensor([1.0, 1.0, 0.5], dtype=torch.float64)
    expected = [0.5 * math.sin(0.3), 0.0, 0.0]
    assert torch.allclose(row_weights(cos_light, theta, confidence), torch.tensor(expected, dtype=torch.float64))
    floored = row_weights(cos_light, theta, confidence, min_sin_half=0.5)
    assert torch.allclose(floored, torch.tensor([0.25, 0.0, 0.25], dtype=torch.float64))


def test_median_brightness_colour_matches_a_loop():
    generator = torch.Generator().manual_seed(0)
    vertex = torch.randint(0, 30, (400,), generator=generator)
    colour = torch.rand(400, 3, generator=generator, dtype=torch.float64)
    weight = (torch.rand(400, generator=generator) > 0.2).double()
    colours, has = median_brightness_colours(vertex, colour, weight, 32)
    for p in range(32):
        rows = ((vertex == p) & (weight > 0)).nonzero().squeeze(-1)
        assert bool(has[p]) == (len(rows) > 0)
        if len(rows):
            order = sorted(rows.tolist(), key=lambda r: (colour[r].mean().item(), r))
            assert torch.allclose(colours[p], colour[order[len(order) // 2]])


def test_kmeans_separates_distinct_colours():
    red = torch.tensor([0.6, 0.05, 0.05], dtype=torch.float64) + 0.01 * torch.rand(50, 3, dtype=torch.float64)
    blue = torch.tensor([0.05, 0.1, 0.6], dtype=torch.float64) + 0.01 * torch.rand(60, 3, dtype=torch.float64)
    colours = torch.cat([red, blue])
    weights = kmeans_weights(colours, torch.ones(110, dtype=torch.bool), 2, seed=0)
    labels = weights.argmax(1)
    assert torch.all(weights.sum(1) == 1) and set(weights.unique().tolist()) == {0.0, 1.0}
    assert len(set(labels[:50].tolist())) == 1 and len(set(labels[50:].tolist())) == 1
    assert labels[0] != labels[-1]


def test_basis_fit_reproduces_exact_observations_given_true_weights(exact):
    truth = exact
    options = BrdfModel()
    rows = reflectance_rows(truth.observations, truth.normals, options)
    vertex = truth.observations.vertex
    assert weighted_relative_residual(rows, truth.basis, truth.weights, vertex) < 1e-12
    basis, result = fit_basis(rows, vertex, truth.weights, options, tol=1e-12, ridge=0.0)
    assert bool(result.converged.all())
    assert weighted_relative_residual(rows, basis, truth.weights, vertex) < 1e-5
    assert torch.allclose(basis[:, :, 0], truth.basis[:, :, 0], rtol=1e-3)  # diffuse albedo
    ndf = basis[:, :, 1:]
    assert torch.all(ndf[..., 1:] <= ndf[..., :-1]) and torch.all(ndf >= 0)
    from svflash.brdf import cutoff_index
    assert torch.all(ndf[..., cutoff_index(90):] == 0)


def test_ridge_fills_unobserved_bins_without_moving_the_fit(exact):
    truth = exact
    options = BrdfModel()
    rows = reflectance_rows(truth.observations, truth.normals, options)
    vertex = truth.observations.vertex
    tied, _ = fit_basis(rows, vertex, truth.weights, options, tol=1e-12, ridge=1e-8)
    assert weighted_relative_residual(rows, tied, truth.weights, vertex) < 1e-4
    # bins below the smallest observed half-angle: the ridge makes them equal the first observed bin
    from svflash.brdf import half_vector_angles, interpolation_indices
    theta = half_vector_angles(truth.observations.light, truth.observations.view, truth.normals[vertex]).theta_h
    first = int(interpolation_indices(theta[rows.weight > 0], 90)[0].min())
    ndf = tied[:, :, 1:]
    assert torch.allclose(ndf[..., :first + 1], ndf[..., first:first + 1].expand_as(ndf[..., :first + 1]))


def test_weight_fit_recovers_true_weights(exact):
    truth = exact
    rows = reflectance_rows(truth.observations, truth.normals, BrdfModel())
    weights, result = fit_weights(rows, truth.observations.vertex, truth.basis, truth.num_vertices)
    seen = truth.observations.counts_per_vertex() >= 3
    assert torch.allclose(weights.sum(1), torch.ones_like(weights[:, 0]), atol=1e-12)
    assert (weights >= 0).all()
    error = (weights - truth.weights)[seen].abs().max()
    assert error < 1e-6, error


def test_normal_fit_recovers_true_normals_from_a_tilted_start(exact):
    truth = exact
    generator = torch.Generator().manual_seed(1)
    tilt = safe_normalize(truth.normals + 0.08 * torch.randn(truth.normals.shape, generator=generator,
                                                             dtype=torch.float64))
    normals, info = fit_normals(truth.observations, tilt, truth.basis, truth.weights, BrdfModel(), iterations=40,
                                relative_tol=1e-12)
    seen = truth.observations.counts_per_vertex() >= 5
    assert seen.sum() > 100
    start_error = torch.rad2deg(torch.arccos((tilt * truth.normals).sum(-1).clamp(-1, 1)))[seen]
    error = torch.rad2deg(torch.arccos((normals * truth.normals).sum(-1).clamp(-1, 1)))[seen]
    assert start_error.median() > 3.0
    assert error.median() < 0.05 and torch.quantile(error, 0.9) < 0.5, (error.median(), torch.quantile(error, 0.9))


@pytest.mark.parametrize("kind, name, options", [("brdf", "basis", {"num_basis": 2}), ("weights", "qp", {}),
                                                 ("weights", "qp", {"solver": "fista"}), ("normals", "lsq", {})])
def test_reflectance_stages_conform(scene, kind, name, options):
    cls = registry.get_stage(kind, name)
    config = cls.Config(**options) if options else None
    assert set(check_stage(cls, config=config, scene=scene).values()) == {"passed"}


@pytest.mark.parametrize("method", ["active_set", "fista"])
def test_real_weight_problems_match_proxsuite(scene, method):
    """Weights QP on observations of a rendered capture (pixel sampling noise included)."""
    from svflash.solvers import reference as references
    capture, truth = scene
    rows = reflectance_rows(truth.observations, truth.normals, BrdfModel())
    vertex = truth.observations.vertex
    weights, result = fit_weights(rows, vertex, truth.basis, truth.num_vertices, method=method)
    assert bool(result.converged.all())
    from svflash.brdf import apply_design
    values = apply_design(rows.design, truth.basis)  # (N, B, C)
    gaps = []
    for p in torch.nonzero(truth.observations.counts_per_vertex() >= 4).squeeze(-1)[:40].tolist():
        mine = vertex == p
        design = values[mine].permute(0, 2, 1).reshape(-1, values.shape[1]).numpy()
        target = rows.target[mine].reshape(-1).numpy()
        row_weight = rows.weight[mine].repeat_interleave(3).numpy()
        reference = references.simplex_reference(design, target, row_weight)
        objective = lambda w: 0.5 * float((row_weight * (design @ w - target) ** 2).sum())
        ours = weights[p].numpy()
        assert abs(ours.sum() - 1) < 1e-7 and (ours >= -1e-12).all()
        gaps.append((objective(ours) - objective(reference)) / max(objective(reference), 1e-30))
    assert max(gaps) < 1e-6, max(gaps)


def test_real_basis_problem_matches_proxsuite(scene):
    """Basis QP (2 bases x 91 coefficients per channel) on a rendered capture's observations."""
    from svflash.solvers import reference as references
    capture, truth = scene
    options = BrdfModel()
    rows = reflectance_rows(truth.observations, truth.normals, options)
    vertex = truth.observations.vertex
    from svflash.brdf import cutoff_index
    from svflash.reflectance import _basis_columns
    from svflash.solvers import accumulate_normal_equations
    basis, result = fit_basis(rows, vertex, truth.weights, options, tol=1e-12, ridge=0.0)
    columns, values = _basis_columns(rows.design, truth.weights[vertex], options.num_bins)
    equations = accumulate_normal_equations(columns, values, rows.target, rows.weight, 2 * 91)
    cut = cutoff_index(90, options.cutoff)
    for channel in range(3):
        gram, rhs = equations.gram.numpy(), equations.rhs[channel].numpy()
        reference = references.basis_reference(gram, rhs, 2, 90, cut)
        ours = basis[:, channel].reshape(-1).numpy()
        objective = lambda x: 0.5 * x @ gram @ x - rhs @ x + float(equations.constant[channel])
        gap = (objective(ours) - objective(reference)) / abs(objective(reference))
        assert gap < 1e-6, gap
        ndf = basis[:, channel, 1:]
        assert torch.all(ndf[:, 1:] <= ndf[:, :-1]) and torch.all(ndf[:, cut:] == 0) and torch.all(basis >= 0)


def test_radiance_residual_equals_the_blended_brdf_evaluation(exact):
    """The fast residual of the normals fit against evaluate_blended (the design-row path)."""
    from svflash.reflectance import RadianceResidual, blended_tables, evaluate_blended

    truth = exact
    obs = truth.observations
    generator = torch.Generator().manual_seed(3)
    normals = safe_normalize(truth.normals + 0.3 * torch.randn(truth.normals.shape, generator=generator,
                                                              dtype=torch.float64))
    root_weight = torch.rand(obs.vertex.shape[0], 1, generator=generator, dtype=torch.float64)
    measured = obs.radiance / obs.irradiance
    for options in (BrdfModel(), BrdfModel(fresnel="schlick", ior=1.7, cutoff_degrees=45.0)):
        tables = blended_tables(truth.basis, truth.weights)
        normal = normals[obs.vertex]
        value = evaluate_blended(tables, obs.vertex, obs.light, obs.view, normal, options)
        expected = (value * (normal * obs.light).sum(-1, keepdim=True).clamp_min(0) - measured) * root_weight
        fast = RadianceResidual(tables, obs.vertex, obs.light, obs.view, measured, root_weight, options)(normals)
        assert torch.allclose(fast, expected, rtol=1e-9, atol=1e-12), (fast - expected).abs().max()
