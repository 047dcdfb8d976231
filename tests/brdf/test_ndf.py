"""Tests of svflash.brdf.ndf against slow, independent per-element references."""

import math

import numpy as np
import pytest
import torch
from scipy import integrate

from svflash.brdf import (
    beckmann_ndf,
    cutoff_index,
    evaluate_ndf,
    ggx_ndf,
    interpolation_indices,
    make_basis,
    node_angles,
    tabulate_ndf,
)

DTYPES = [torch.float32, torch.float64]
TOLERANCE = {torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-10, atol=1e-12)}


# ---------------------------------------------------------------- slow references
def reference_node_angle(j, num_bins):
    return (j / (num_bins - 1)) ** 2 * math.pi / 2


def reference_cutoff_index(num_bins, cutoff):
    for j in range(num_bins):
        if reference_node_angle(j, num_bins) > cutoff:
            return j
    return num_bins


def reference_ndf_value(table_row, theta, cutoff):
    """Interpolate one table row at one angle by scanning the node intervals."""
    num_bins = len(table_row)
    if theta > cutoff:
        return 0.0
    theta = min(max(theta, 0.0), math.pi / 2)
    for j in range(num_bins - 1):
        lo, hi = reference_node_angle(j, num_bins), reference_node_angle(j + 1, num_bins)
        if lo <= theta <= hi:
            # linear in the square-root coordinate s = sqrt(theta)
            t = (math.sqrt(theta) - math.sqrt(lo)) / (math.sqrt(hi) - math.sqrt(lo))
            return (1 - t) * table_row[j] + t * table_row[j + 1]
    raise AssertionError("angle not bracketed")


def reference_ggx(theta, alpha):
    c = math.cos(theta)
    tan2 = math.tan(theta) ** 2
    return alpha**2 / (math.pi * c**4 * (alpha**2 + tan2) ** 2)


def reference_beckmann(theta, alpha):
    c = math.cos(theta)
    return math.exp(-math.tan(theta) ** 2 / alpha**2) / (math.pi * alpha**2 * c**4)


# ---------------------------------------------------------------- nodes and cut-off
@pytest.mark.parametrize("dtype", DTYPES)
def test_node_angles_match_square_root_mapping(dtype):
    for num_bins in (2, 5, 90):
        angles = node_angles(num_bins, dtype=dtype)
        assert angles.shape == (num_bins,) and angles.dtype == dtype
        expected = torch.tensor([reference_node_angle(j, num_bins) for j in range(num_bins)], dtype=dtype)
        torch.testing.assert_close(angles, expected, **TOLERANCE[dtype])
    assert float(node_angles(90)[0]) == 0.0
    assert float(node_angles(90)[-1]) == pytest.approx(math.pi / 2, abs=1e-15)


def test_cutoff_index_matches_scan():
    assert cutoff_index(90) == reference_cutoff_index(90, math.pi / 3) == 73
    for num_bins in (2, 3, 10, 45, 90, 128):
        for cutoff in (0.0, 0.1, math.pi / 4, math.pi / 3, 1.3, math.pi / 2):
            assert cutoff_index(num_bins, cutoff) == reference_cutoff_index(num_bins, cutoff)
    # the first node beyond is strictly beyond, the one before is not
    angles = node_angles(90)
    j = cutoff_index(90)
    assert angles[j] > math.pi / 3 >= angles[j - 1]


# ---------------------------------------------------------------- interpolation
@pytest.mark.parametrize("dtype", DTYPES)
def test_interpolation_indices_match_definition(dtype):
    generator = torch.Generator().manual_seed(0)
    theta = torch.rand(500, generator=generator, dtype=torch.float64) * (math.pi / 2)
    theta = torch.cat([theta, torch.tensor([0.0, math.pi / 2, 2.0, -0.1], dtype=torch.float64)]).to(dtype)
    num_bins = 90
    index_low, frac = interpolation_indices(theta, num_bins)
    assert index_low.dtype == torch.long and frac.dtype == dtype
    assert index_low.shape == theta.shape == frac.shape
    for k, value in enumerate(theta.tolist()):
        clamped = min(max(value, 0.0), math.pi / 2)
        u = math.sqrt(clamped / (math.pi / 2)) * (num_bins - 1)
        j0 = min(max(math.floor(u), 0), num_bins - 2)
        if abs(u - round(u)) > 1e-3:  # away from node boundaries the floor is unambiguous
            assert int(index_low[k]) == j0
            assert float(frac[k]) == pytest.approx(u - j0, abs=1e-4)
    assert (frac >= 0).all() and (frac <= 1).all()
    assert (index_low >= 0).all() and (index_low <= num_bins - 2).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_evaluate_ndf_exact_at_nodes(dtype):
    num_bins = 90
    generator = torch.Generator().manual_seed(1)
    table = torch.rand(num_bins, generator=generator, dtype=torch.float64).to(dtype)
    values = evaluate_ndf(table, node_angles(num_bins, dtype=dtype), cutoff=math.pi / 2)
    torch.testing.assert_close(values, table, **TOLERANCE[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_evaluate_ndf_linear_between_nodes(dtype):
    num_bins = 90
    generator = torch.Generator().manual_seed(2)
    table = torch.rand(num_bins, generator=generator, dtype=torch.float64)
    js = torch.arange(num_bins - 1, dtype=torch.float64)
    for t in (0.25, 0.5, 0.9):
        theta = ((js + t) / (num_bins - 1)) ** 2 * (math.pi / 2)
        values = evaluate_ndf(table.to(dtype), theta.to(dtype), cutoff=math.pi / 2)
        expected = (1 - t) * table[:-1] + t * table[1:]
        torch.testing.assert_close(values, expected.to(dtype), **TOLERANCE[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_evaluate_ndf_matches_reference_and_shapes(dtype):
    num_bins = 90
    generator = torch.Generator().manual_seed(3)
    table = torch.rand(3, num_bins, generator=generator, dtype=torch.float64)
    theta = torch.rand(200, generator=generator, dtype=torch.float64) * (math.pi / 2)
    values = evaluate_ndf(table.to(dtype), theta.to(dtype))
    assert values.shape == (200, 3) and values.dtype == dtype
    expected = torch.tensor(
        [[reference_ndf_value(table[c].tolist(), th, math.pi / 3) for c in range(3)] for th in theta.tolist()],
        dtype=torch.float64,
    )
    torch.testing.assert_close(values.double(), expected, rtol=1e-4, atol=1e-4)
    # a single table gives theta's shape; extra theta dims are kept
    single = evaluate_ndf(table[0].to(dtype), theta.reshape(20, 10).to(dtype))
    assert single.shape == (20, 10)
    torch.testing.assert_close(single.reshape(-1), values[:, 0])
    multi = evaluate_ndf(table.reshape(1, 3, num_bins).to(dtype), theta.reshape(20, 10).to(dtype))
    assert multi.shape == (20, 10, 1, 3)
    torch.testing.assert_close(multi.reshape(200, 3), values)


@pytest.mark.parametrize("dtype", DTYPES)
def test_evaluate_ndf_cutoff_exact(dtype):
    table = torch.ones(90, dtype=dtype)
    cutoff = math.pi / 3
    above = torch.tensor([cutoff + 1e-5, cutoff + 1e-3, 1.2, math.pi / 2], dtype=dtype)
    below = torch.tensor([cutoff - 1e-5, 0.5, 0.0], dtype=dtype)
    assert (evaluate_ndf(table, above) == 0).all()
    assert (evaluate_ndf(table, below) > 0.99).all()
    # other cut-offs are honoured too
    assert float(evaluate_ndf(table, torch.tensor([0.51], dtype=dtype), cutoff=0.5)) == 0.0


def test_evaluate_ndf_gradient_finite_at_zero():
    table = torch.linspace(2.0, 0.0, 90, dtype=torch.float64)
    theta = torch.tensor([0.0, 1e-9, 0.3], dtype=torch.float64, requires_grad=True)
    evaluate_ndf(table, theta).sum().backward()
    assert torch.isfinite(theta.grad).all()
    table_param = table.clone().requires_grad_(True)
    evaluate_ndf(table_param, theta.detach()).sum().backward()
    assert torch.isfinite(table_param.grad).all() and table_param.grad.abs().sum() > 0


# ---------------------------------------------------------------- tabulation
def test_tabulate_ndf_running_minimum_and_cutoff():
    num_bins = 90
    bumpy = lambda theta: 2.0 + torch.sin(7.0 * theta) - theta  # noqa: E731  (not monotone)
    table = tabulate_ndf(bumpy, num_bins)
    assert table.shape == (num_bins,)
    expected, running = [], math.inf
    for j in range(num_bins):
        theta = reference_node_angle(j, num_bins)
        value = 0.0 if theta > math.pi / 3 else max(2.0 + math.sin(7.0 * theta) - theta, 0.0)
        running = min(running, value)
        expected.append(running)
    torch.testing.assert_close(table, torch.tensor(expected, dtype=torch.float64))
    assert (table[1:] <= table[:-1]).all()
    assert (table[cutoff_index(num_bins):] == 0).all()
    assert (table[: cutoff_index(num_bins)] > 0).all()


@pytest.mark.parametrize("name,fn", [("ggx", ggx_ndf), ("beckmann", beckmann_ndf)])
def test_tabulated_analytic_ndf_non_increasing(name, fn):
    for alpha in (0.05, 0.3, 0.8):
        table = tabulate_ndf(lambda theta: fn(theta, alpha), 90)
        assert (table[1:] <= table[:-1]).all(), name
        assert (table[cutoff_index(90):] == 0).all(), name
        assert torch.isfinite(table).all()


# ---------------------------------------------------------------- analytic NDFs
@pytest.mark.parametrize("name,fn,reference",
                         [("ggx", ggx_ndf, reference_ggx), ("beckmann", beckmann_ndf, reference_beckmann)])
@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.6])
def test_analytic_ndf_normalised_and_matches_formula(name, fn, reference, alpha):
    def integrand(theta):
        value = float(fn(torch.tensor(theta, dtype=torch.float64), alpha))
        return value * math.cos(theta) * math.sin(theta) * 2 * math.pi

    peak = min(alpha, 0.5)
    total = sum(
        integrate.quad(integrand, a, b, limit=200, epsabs=1e-10)[0]
        for a, b in ((0.0, peak), (peak, math.pi / 2))
    )
    assert total == pytest.approx(1.0, abs=1e-3), name
    theta = np.linspace(0.0, 1.5, 31)
    values = fn(torch.tensor(theta), alpha).numpy()
    expected = np.array([reference(t, alpha) for t in theta])
    np.testing.assert_allclose(values, expected, rtol=1e-10, atol=1e-300)


@pytest.mark.parametrize("dtype", DTYPES)
def test_analytic_ndf_finite_at_grazing(dtype):
    theta = torch.tensor([0.0, 1.0, math.pi / 2, math.pi / 2 + 0.1], dtype=dtype)
    for fn in (ggx_ndf, beckmann_ndf):
        values = fn(theta, 0.2)
        assert values.dtype == dtype
        assert torch.isfinite(values).all()
        assert float(values[-1]) == 0.0


# ---------------------------------------------------------------- ground-truth basis
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("ndf", ["ggx", "beckmann"])
def test_make_basis_layout(dtype, ndf):
    generator = torch.Generator().manual_seed(4)
    diffuse = torch.rand(4, 3, generator=generator, dtype=torch.float64).to(dtype)
    specular = torch.rand(4, 3, generator=generator, dtype=torch.float64).to(dtype)
    roughness = torch.tensor([0.05, 0.1, 0.3, 0.6], dtype=dtype)
    basis = make_basis(diffuse, specular, roughness, num_bins=90, ndf=ndf)
    assert basis.shape == (4, 3, 91) and basis.dtype == dtype
    assert torch.equal(basis[..., 0], diffuse)
    fn = {"ggx": reference_ggx, "beckmann": reference_beckmann}[ndf]
    for b in range(4):
        running, column = math.inf, []
        for j in range(90):
            theta = reference_node_angle(j, 90)
            value = 0.0 if theta > math.pi / 3 else fn(theta, float(roughness[b]))
            running = min(running, value)
            column.append(running)
        expected = specular[b].double()[:, None] * torch.tensor(column, dtype=torch.float64)[None, :]
        torch.testing.assert_close(basis[b, :, 1:].double(), expected, rtol=1e-5, atol=1e-6)
    assert (basis[..., 2:] <= basis[..., 1:-1]).all()
    assert (basis[..., 1 + cutoff_index(90):] == 0).all()


def test_make_basis_rejects_unknown_ndf():
    with pytest.raises(ValueError):
        make_basis(torch.ones(1, 3), torch.ones(1, 3), torch.ones(1), ndf="phong")
