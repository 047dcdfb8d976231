"""brdf=free_diffuse: per-vertex albedo plus simplex-blended specular lobes, against ground
truth made in that form and against slow references (proxsuite, loops)."""
import dataclasses
import math

import pytest
import torch

from svflash import registry
from svflash.brdf import BrdfModel
from svflash.reflectance import (
    brightness_quantile_colours,
    fit_basis,
    fit_weights,
    reflectance_rows,
    unit_diffuse_bases,
)
from svflash.testing import check_stage


@pytest.fixture(scope="module")
def scene():
    from svflash.testing import small_scene
    return small_scene(num_photos=12, resolution=64, num_basis=2)


def textured_truth(truth, seed: int = 0):
    """The scene's state in the free-diffuse form: its two lobes without diffuse, a random
    albedo per vertex (texture no basis explains), its weights; observations exact."""
    from svflash.brdf import shade

    generator = torch.Generator().manual_seed(seed)
    lobes = truth.basis.clone()
    lobes[:, :, 0] = 0.0
    albedo = 0.05 + 0.6 * torch.rand(truth.num_vertices, 3, generator=generator, dtype=torch.float64)
    basis = torch.cat([lobes, unit_diffuse_bases(3, lobes.shape[2] - 1)])
    weights = torch.cat([truth.weights, albedo], dim=-1)
    obs = truth.observations
    radiance = shade(basis, weights[obs.vertex], obs.light, obs.view, truth.normals[obs.vertex], obs.irradiance)
    return truth.replace(basis=basis, weights=weights,
                         observations=dataclasses.replace(obs, radiance=radiance),
                         brdf_model={"fresnel": "constant", "ior": 1.5, "cutoff_degrees": 60.0, "diffuse_bases": 3})


def test_unit_diffuse_bases_reflect_one_channel_each():
    from svflash.brdf import evaluate_brdf

    bases = unit_diffuse_bases(3, 90)
    light = view = normal = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    albedo = torch.tensor([[0.2, 0.5, 0.7]], dtype=torch.float64)
    value = evaluate_brdf(bases, albedo, light, view, normal)
    assert torch.allclose(value, albedo / math.pi)


def test_brightness_quantile_colour_matches_a_loop():
    generator = torch.Generator().manual_seed(0)
    vertex = torch.randint(0, 20, (300,), generator=generator)
    colour = torch.rand(300, 3, generator=generator, dtype=torch.float64)
    weight = (torch.rand(300, generator=generator) > 0.2).double()
    for quantile in (0.0, 0.3, 0.95, 1.0):
        colours, has = brightness_quantile_colours(vertex, colour, weight, 22, quantile)
        for p in range(22):
            rows = ((vertex == p) & (weight > 0)).nonzero().squeeze(-1)
            assert bool(has[p]) == (len(rows) > 0)
            if len(rows):
                order = sorted(rows.tolist(), key=lambda r: (colour[r].mean().item(), r))
                rank = min(int(math.floor(len(order) * quantile)), len(order) - 1)
                assert torch.allclose(colours[p], colour[order[rank]])


def test_weights_recover_true_albedo_and_lobe_weights(scene):
    _, truth = scene
    textured = textured_truth(truth)
    rows = reflectance_rows(textured.observations, textured.normals, BrdfModel(diffuse_bases=3))
    weights, result = fit_weights(rows, textured.observations.vertex, textured.basis, textured.num_vertices,
                                  diffuse_bases=3)
    seen = textured.observations.counts_per_vertex() >= 6
    assert bool(result.converged[seen].all())
    assert torch.allclose(weights[:, :2].sum(1), torch.ones(textured.num_vertices, dtype=torch.float64))
    assert (weights >= 0).all()
    albedo_error = (weights[seen, 2:] - textured.weights[seen, 2:]).abs().max()
    lobe_error = (weights[seen, :2] - textured.weights[seen, :2]).abs().max()
    assert albedo_error < 1e-6 and lobe_error < 1e-5, (albedo_error, lobe_error)


def test_lobe_fit_with_fixed_albedo_recovers_the_lobes(scene):
    _, truth = scene
    textured = textured_truth(truth)
    rows = reflectance_rows(textured.observations, textured.normals, BrdfModel(diffuse_bases=3))
    fixed = textured.basis[2:]
    basis, result = fit_basis(rows, textured.observations.vertex, textured.weights, BrdfModel(), tol=1e-12,
                              ridge=0.0, fixed=fixed, fitted_diffuse=False)
    assert basis.shape == textured.basis.shape
    assert torch.equal(basis[2:], fixed)                      # the albedo bases are kept
    assert torch.all(basis[:2, :, 0] == 0)                    # the lobes have no diffuse term
    from svflash.brdf import apply_design
    predicted = (apply_design(rows.design, basis) * textured.weights[textured.observations.vertex].unsqueeze(-1)).sum(1)
    w = rows.weight.unsqueeze(-1)
    relative = float((((predicted - rows.target) ** 2 * w).sum() / ((rows.target ** 2) * w).sum()).sqrt())
    assert relative < 1e-5, relative


def test_fixed_bases_fit_equals_a_fit_of_the_residual_target(scene):
    """Subtracting the fixed bases' part of each observation is what ``fixed`` does."""
    _, truth = scene
    textured = textured_truth(truth)
    rows = reflectance_rows(textured.observations, textured.normals, BrdfModel(diffuse_bases=3))
    vertex = textured.observations.vertex
    from svflash.brdf import apply_design
    known = torch.einsum("nfc,nf->nc", apply_design(rows.design, textured.basis[2:]), textured.weights[vertex, 2:])
    residual_rows = dataclasses.replace(rows, target=rows.target - known)
    expected, _ = fit_basis(residual_rows, vertex, textured.weights[:, :2], BrdfModel(), tol=1e-12, ridge=1e-8,
                            fitted_diffuse=False)
    ours, _ = fit_basis(rows, vertex, textured.weights, BrdfModel(), tol=1e-12, ridge=1e-8,
                        fixed=textured.basis[2:], fitted_diffuse=False)
    assert torch.allclose(ours[:2], expected, rtol=1e-6, atol=1e-9)


def test_group_prior_goes_from_the_data_to_the_group_mean(scene):
    """A weak prior leaves the fit as the data have it; a strong one gives every vertex of a
    group the group's mean lobe weights; the albedo is never pulled."""
    _, truth = scene
    textured = textured_truth(truth)
    rows = reflectance_rows(textured.observations, textured.normals, BrdfModel(diffuse_bases=3))
    vertex, count = textured.observations.vertex, textured.num_vertices
    seen = textured.observations.counts_per_vertex() >= 6
    groups = (torch.arange(count) % 2).long()
    free, _ = fit_weights(rows, vertex, textured.basis, count, diffuse_bases=3)
    weak, result = fit_weights(rows, vertex, textured.basis, count, diffuse_bases=3, groups=groups,
                               prior_strength=1e-4, rounds=2)
    assert bool(result.converged.all())
    change = (weak[seen] - free[seen]).abs().amax(-1)
    assert float(change.median()) < 1e-3 and float(torch.quantile(change, 0.9)) < 0.02   # some lobes are ill-posed
    strong, result = fit_weights(rows, vertex, textured.basis, count, diffuse_bases=3, groups=groups,
                                 prior_strength=1e4, rounds=3)
    assert bool(result.converged.all())
    for group in (0, 1):
        lobes = strong[seen & (groups == group), :2]
        assert float((lobes - lobes.mean(0)).abs().max()) < 0.02
    # the albedo still fits each vertex: its error stays small although the lobes are held
    assert float((strong[seen, 2:] - textured.weights[seen, 2:]).abs().median()) < 0.05


def test_free_diffuse_stage_conforms_and_keeps_albedo_apart(scene):
    cls = registry.get_stage("brdf", "free_diffuse")
    assert set(check_stage(cls, config=cls.Config(num_basis=2), scene=scene).values()) == {"passed"}
    capture, truth = scene
    state = cls(cls.Config(num_basis=2))(capture, truth.replace(basis=None, weights=None, brdf_model={}))
    assert state.basis.shape == (5, 3, 91) and state.weights.shape == (truth.num_vertices, 5)
    assert state.brdf_model["diffuse_bases"] == 3
    assert torch.all(state.basis[:2, :, 0] == 0) and torch.equal(state.basis[2:], unit_diffuse_bases(3, 90))
    assert torch.allclose(state.weights[:, :2].sum(1), torch.ones(truth.num_vertices, dtype=torch.float64))
    # a second call refits the lobes and keeps the weights
    again = cls(cls.Config(num_basis=2))(capture, state)
    assert torch.equal(again.weights, state.weights) and not torch.equal(again.basis, state.basis)


def test_weights_stage_on_a_free_diffuse_state_conforms(scene):
    _, truth = scene
    textured = textured_truth(truth)
    cls = registry.get_stage("weights", "qp")
    assert set(check_stage(cls, scene=(scene[0], textured)).values()) == {"passed"}


def test_free_diffuse_result_round_trips_and_renders_the_same(scene, tmp_path):
    from svflash.io.result import load_result, save_result

    _, truth = scene
    textured = textured_truth(truth).replace(observations=None)
    save_result(tmp_path, textured)
    loaded, options = load_result(tmp_path, dtype=torch.float64)
    assert options["diffuse_bases"] == 3 and loaded.brdf_model["diffuse_bases"] == 3
    assert torch.allclose(loaded.weights, textured.weights, atol=1e-6)
    assert BrdfModel.of(loaded).brdf_kwargs() == BrdfModel().brdf_kwargs()   # renders as the paper's model


def test_poisson_carries_albedo_without_normalising_it(scene):
    _, truth = scene
    textured = textured_truth(truth).replace(observations=None)
    state = registry.get_stage("geometry", "poisson")({"depth": 6})(scene[0], textured)
    assert torch.allclose(state.weights[:, :2].sum(1), torch.ones(state.num_vertices, dtype=torch.float64))
    # the albedo keeps its level (a normalised albedo would sum to 1 with the lobes)
    assert abs(float(state.weights[:, 2:].mean()) - float(textured.weights[:, 2:].mean())) < 0.05
