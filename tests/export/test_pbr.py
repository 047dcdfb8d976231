"""GGX fits of tabulated lobes, checked against the analytic parameters they were made
from, scipy's scalar minimisation and scipy's quadrature."""
import math

import numpy as np
import pytest
import torch
from scipy.integrate import quad
from scipy.optimize import minimize_scalar

from svflash.brdf.ndf import beckmann_ndf, ggx_ndf, make_basis, tabulate_ndf
from svflash.export.pbr import (
    fit_lobes,
    fit_vertices,
    ggx_fits_of_basis,
    gltf_parameters,
    linear_blend_error,
    lobe_quadrature,
    specular_albedo,
    table_values,
)

CUTOFF = math.pi / 3


def ggx_basis(alphas, specular, diffuse=0.3, num_bins=90):
    count = len(alphas)
    return make_basis(torch.full((count, 3), diffuse, dtype=torch.float64),
                      torch.as_tensor(specular, dtype=torch.float64), torch.as_tensor(alphas, dtype=torch.float64),
                      num_bins=num_bins).numpy()


def test_fit_recovers_the_ggx_parameters_of_a_ggx_table():
    alphas = [0.03, 0.12, 0.3, 0.45]
    specular = [[0.1, 0.2, 0.3], [0.05, 0.05, 0.05], [0.4, 0.2, 0.1], [0.3, 0.3, 0.3]]
    fits = ggx_fits_of_basis(ggx_basis(alphas, specular), CUTOFF)
    for fit, alpha, colour in zip(fits, alphas, specular):
        assert fit.alpha == pytest.approx(alpha, rel=0.01)
        np.testing.assert_allclose(fit.colour, colour, rtol=0.01)
        assert fit.error < 0.02
        assert fit.roughness == pytest.approx(math.sqrt(fit.alpha))


def test_fit_matches_scipy_on_a_beckmann_lobe():
    """A non-GGX lobe: the grid + parabola α equals scipy's bounded minimisation of the same
    weighted least squares (closed-form k inside)."""
    table = tabulate_ndf(lambda t: beckmann_ndf(t, 0.2)).numpy()
    specular = np.stack([0.2 * table, 0.1 * table, 0.05 * table])  # (C, M)
    theta, weights = lobe_quadrature(table.shape[-1], CUTOFF)
    target = table_values(specular, theta, CUTOFF)  # (C, Q)

    def objective(log_alpha):
        shape = ggx_ndf(torch.as_tensor(theta), math.exp(log_alpha)).numpy()
        k = (target * shape * weights).sum(-1) / (shape * shape * weights).sum()
        return float(((target - k[:, None] * shape) ** 2 * weights).sum())

    reference = minimize_scalar(objective, bounds=(math.log(1e-3), 0.0), method="bounded", options={"xatol": 1e-9})
    alpha, colour, error = fit_lobes(target[None], theta, weights)
    assert alpha[0] == pytest.approx(math.exp(reference.x), rel=2e-3)
    energy = float((target ** 2 * weights).sum())
    assert error[0] == pytest.approx(math.sqrt(reference.fun / energy), rel=1e-2, abs=1e-4)
    assert error[0] > 0.01  # Beckmann is not GGX: the error is measured, not zero


def test_specular_albedo_is_the_cosine_weighted_integral():
    alphas, rho = [0.1, 0.4], [[0.2] * 3, [0.1] * 3]
    albedo = specular_albedo(ggx_basis(alphas, rho), CUTOFF)
    for b, alpha in enumerate(alphas):
        integral, _ = quad(lambda t, a=alpha: float(ggx_ndf(torch.tensor(t, dtype=torch.float64), a))
                           * math.cos(t) * math.sin(t), 0, CUTOFF, limit=200)
        np.testing.assert_allclose(albedo[b], rho[b][0] * 2 * math.pi * integral, rtol=5e-3)
    assert albedo[0, 0] < rho[0][0]  # the cut-off removes part of the lobe


def test_vertex_fits_agree_with_basis_fits_and_beat_the_linear_blend():
    basis = ggx_basis([0.05, 0.2, 0.45], [[0.1, 0.2, 0.3], [0.05] * 3, [0.3] * 3])
    weights = np.random.default_rng(0).dirichlet(np.ones(3), size=300)
    weights[:3] = np.eye(3)
    alpha, colour, error = fit_vertices(basis, weights, CUTOFF)
    fits = ggx_fits_of_basis(basis, CUTOFF)
    for b, fit in enumerate(fits):
        assert alpha[b] == pytest.approx(fit.alpha, rel=0.01)
        np.testing.assert_allclose(colour[b], fit.colour, rtol=0.01)
    linear = linear_blend_error(basis, weights, fits, CUTOFF)
    assert np.all(error <= linear + 2e-3)
    assert error[3:].mean() < linear[3:].mean()


@pytest.mark.parametrize("fresnel, scale", [("constant", 1.0), ("schlick", 0.04)])
def test_gltf_parameters_closed_form(fresnel, scale):
    diffuse = np.array([[0.5, 0.2, 0.1]])
    colour = np.array([[0.2, 0.1, 0.5]])
    values = gltf_parameters(diffuse, colour, np.array([0.25]), fresnel, 1.5)
    np.testing.assert_allclose(values["f0"], colour * scale)
    np.testing.assert_allclose(values["base_colour"], diffuse / (1 - colour * scale))
    np.testing.assert_allclose(values["roughness"], [0.5])


def glTF_errors(diffuse, f0, base, metallic, dielectric):
    """The mapping's relative error, written out from glTF's definitions (pbr's module docstring):
    diffuse (1-s)(1-m)b at v·h = 1, F0 = m·b + (1-m)·s."""
    m = np.asarray(metallic)[..., None]
    rendered_diffuse = (1 - dielectric) * (1 - m) * base
    rendered_f0 = m * base + (1 - m) * dielectric
    residual = ((rendered_diffuse - diffuse) ** 2).sum(-1) + ((rendered_f0 - f0) ** 2).sum(-1)
    return residual / ((diffuse ** 2).sum(-1) + (f0 ** 2).sum(-1))


def test_metallic_parameters_closed_forms():
    from svflash.export.pbr import metallic_parameters

    # a dielectric with glTF's F0: metallic 0, base = ρd / (1 - 0.04), exact
    plastic = metallic_parameters(np.array([[0.5, 0.2, 0.1]]), np.full((1, 3), 0.04))
    assert plastic["metallic"][0] == 0.0 and plastic["error"][0] < 1e-12
    np.testing.assert_allclose(plastic["base_colour"][0], np.array([0.5, 0.2, 0.1]) / 0.96)
    # a conductor (no diffuse, coloured F0): metallic 1, base = F0, exact
    copper = metallic_parameters(np.zeros((1, 3)), np.array([[0.95, 0.64, 0.54]]))
    assert copper["metallic"][0] == 1.0 and copper["error"][0] < 1e-12
    np.testing.assert_allclose(copper["base_colour"][0], [0.95, 0.64, 0.54])
    # grey diffuse under a strong grey specular: a partial metallic explains both exactly
    grey = metallic_parameters(np.full((1, 3), 0.3), np.full((1, 3), 0.33))
    assert 0.2 < grey["metallic"][0] < 0.6 and grey["error"][0] < 1e-4
    # with KHR_materials_specular a weak or coloured dielectric F0 is matched; core glTF cannot
    weak = [metallic_parameters(np.array([[0.4, 0.4, 0.4]]), np.array([[0.01, 0.02, 0.06]]), free)
            for free in (False, True)]
    assert weak[1]["error"][0] < 1e-9 < weak[0]["error"][0]
    np.testing.assert_allclose(weak[1]["dielectric_f0"][0], [0.01, 0.02, 0.06])


@pytest.mark.parametrize("free", [False, True])
def test_metallic_parameters_against_scipy(free):
    """The grid search's error is its parameters' own error (recomputed from glTF's definitions)
    and within the grid's resolution of L-BFGS-B from several starts over (m, b, s) per point."""
    from scipy.optimize import minimize

    from svflash.export.pbr import DIELECTRIC_F0, MAX_DIELECTRIC_F0, metallic_parameters

    rng = np.random.default_rng(3)
    diffuse = rng.uniform(0.0, 0.8, (24, 3)) * rng.uniform(0, 1, (24, 1))
    f0 = rng.uniform(0.0, 1.0, (24, 3)) ** 2
    values = metallic_parameters(diffuse, f0, free)
    recomputed = glTF_errors(diffuse, f0, values["base_colour"], values["metallic"], values["dielectric_f0"])
    np.testing.assert_allclose(values["error"], recomputed, atol=1e-12)
    if not free:
        np.testing.assert_allclose(values["dielectric_f0"], DIELECTRIC_F0)
    for index in range(len(diffuse)):
        def error(x):
            s = x[4:] if free else np.full(3, DIELECTRIC_F0)
            return glTF_errors(diffuse[index], f0[index], x[1:4], x[0], s)
        bounds = [(0, 1)] * 4 + ([(0, MAX_DIELECTRIC_F0)] * 3 if free else [])
        best = min(minimize(error, np.r_[m, np.full(3, 0.5), np.full(3 if free else 0, 0.04)], bounds=bounds,
                            method="L-BFGS-B").fun for m in (0.0, 0.25, 0.5, 0.75, 1.0))
        assert values["error"][index] <= best + 3e-3, index
