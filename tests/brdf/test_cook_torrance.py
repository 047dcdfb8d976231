"""Tests of svflash.brdf.cook_torrance against slow, independent per-element references."""

import math

import numpy as np
import pytest
import torch

from svflash.brdf import (
    DesignRows,
    apply_design,
    cutoff_index,
    dense_design,
    design_rows,
    evaluate_brdf,
    half_vector_angles,
    make_basis,
    schlick_fresnel,
    shade,
    vgroove_shadowing,
)

DTYPES = [torch.float32, torch.float64]
NUM_BINS = 90
CUTOFF = math.pi / 3


# ---------------------------------------------------------------- slow references (numpy/math)
def reference_angles(light, view, normal):
    """Per-observation cosines and θh from the textbook formulas."""
    half = np.asarray(light) + np.asarray(view)
    half = half / np.linalg.norm(half)
    cos_light = float(np.dot(normal, light))
    cos_view = float(np.dot(normal, view))
    cos_half = float(np.dot(normal, half))
    cos_diff = float(np.dot(view, half))
    theta_h = math.acos(max(-1.0, min(1.0, cos_half)))
    return cos_light, cos_view, cos_half, cos_diff, theta_h


def reference_shadowing(cos_half, cos_view, cos_light, cos_diff):
    g = min(1.0, 2 * cos_half * cos_view / cos_diff, 2 * cos_half * cos_light / cos_diff)
    return min(1.0, max(0.0, g))


def reference_row(light, view, normal, num_bins=NUM_BINS, cutoff=CUTOFF, fresnel="constant", ior=1.5):
    """Dense row Φ (M+1,) of one observation, written out term by term."""
    row = np.zeros(num_bins + 1)
    cos_light, cos_view, cos_half, cos_diff, theta_h = reference_angles(light, view, normal)
    if cos_light <= 0 or cos_view <= 0:
        return row
    row[0] = 1 / math.pi
    if theta_h > cutoff:
        return row
    g = reference_shadowing(cos_half, cos_view, cos_light, cos_diff)
    f = 1.0
    if fresnel == "schlick":
        f0 = ((ior - 1) / (ior + 1)) ** 2
        f = f0 + (1 - f0) * (1 - cos_diff) ** 5
    scale = g * f / (4 * cos_light * cos_view)
    u = math.sqrt(theta_h / (math.pi / 2)) * (num_bins - 1)
    j0 = min(max(int(math.floor(u)), 0), num_bins - 2)
    t = u - j0
    row[1 + j0] += (1 - t) * scale
    row[2 + j0] += t * scale
    return row


def reference_brdf(basis, weights, light, view, normal, **options):
    """Σ_b w_b f_b for every observation, (N, C), by explicit loops."""
    basis = np.asarray(basis, dtype=np.float64)
    out = np.zeros((len(light), basis.shape[1]))
    for k in range(len(light)):
        row = reference_row(light[k], view[k], normal[k], num_bins=basis.shape[-1] - 1, **options)
        for b in range(basis.shape[0]):
            for c in range(basis.shape[1]):
                out[k, c] += weights[k][b] * float(np.dot(row, basis[b, c]))
    return out


# ---------------------------------------------------------------- direction generators
def unit(vectors):
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def rotate(vectors, axes, angles):
    """Rodrigues rotation of each vector about its (unit, perpendicular or not) axis."""
    angles = np.asarray(angles)[:, None]
    cross = np.cross(axes, vectors)
    dot = np.sum(axes * vectors, axis=-1, keepdims=True)
    return vectors * np.cos(angles) + cross * np.sin(angles) + axes * dot * (1 - np.cos(angles))


def perpendicular(vectors, rng):
    return unit(np.cross(vectors, rng.normal(size=vectors.shape)))


def arbitrary_directions(count, seed):
    """Random light/view/normal, with a normal near the upper hemisphere of both (not grazing)."""
    rng = np.random.default_rng(seed)
    normal = unit(rng.normal(size=(count, 3)))
    light = unit(rng.normal(size=(count, 3)))
    view = unit(rng.normal(size=(count, 3)))
    # flip most into the upper hemisphere, keep about a sixth back-facing
    flip_light = (np.sum(light * normal, -1) < 0) & (rng.random(count) < 0.85)
    flip_view = (np.sum(view * normal, -1) < 0) & (rng.random(count) < 0.85)
    light[flip_light] *= -1
    view[flip_view] *= -1
    # keep well away from grazing so that epsilon guards never matter here
    keep = (np.abs(np.sum(light * normal, -1)) > 0.05) & (np.abs(np.sum(view * normal, -1)) > 0.05)
    return light[keep], view[keep], normal[keep]


def colocated_directions(count, seed, theta_d_deg=5.0, max_theta_h_deg=75.0):
    """Near co-located flash/camera: i and o at ±θd from h, normal θh away from h."""
    rng = np.random.default_rng(seed)
    half = unit(rng.normal(size=(count, 3)))
    axis = perpendicular(half, rng)
    theta_d = math.radians(theta_d_deg)
    light = rotate(half, axis, np.full(count, theta_d))
    view = rotate(half, axis, np.full(count, -theta_d))
    tilt_axis = perpendicular(half, rng)
    theta_h = rng.random(count) * math.radians(max_theta_h_deg)
    normal = rotate(half, tilt_axis, theta_h)
    return unit(light), unit(view), unit(normal)


def as_tensors(dtype, *arrays):
    return [torch.tensor(np.asarray(a), dtype=dtype) for a in arrays]


def random_basis(num_bases, dtype, seed=0):
    generator = torch.Generator().manual_seed(seed)
    diffuse = torch.rand(num_bases, 3, generator=generator, dtype=torch.float64)
    specular = torch.rand(num_bases, 3, generator=generator, dtype=torch.float64)
    roughness = 0.05 + 0.5 * torch.rand(num_bases, generator=generator, dtype=torch.float64)
    return make_basis(diffuse, specular, roughness, num_bins=NUM_BINS).to(dtype)


def random_weights(count, num_bases, seed=0):
    rng = np.random.default_rng(seed)
    weights = rng.random((count, num_bases))
    return weights / weights.sum(axis=1, keepdims=True)


def direction_sets():
    light_a, view_a, normal_a = arbitrary_directions(300, seed=10)
    light_c, view_c, normal_c = colocated_directions(200, seed=11)
    return {"arbitrary": (light_a, view_a, normal_a), "colocated5deg": (light_c, view_c, normal_c)}


TOLERANCE = {torch.float32: dict(rtol=2e-3, atol=2e-4), torch.float64: dict(rtol=1e-7, atol=1e-9)}


# ---------------------------------------------------------------- angles, G, F
@pytest.mark.parametrize("dtype", DTYPES)
def test_half_vector_angles_match_reference(dtype):
    light, view, normal = arbitrary_directions(200, seed=1)
    angles = half_vector_angles(*as_tensors(dtype, light, view, normal))
    expected = np.array([reference_angles(light[k], view[k], normal[k]) for k in range(len(light))])
    for field, column in zip(("cos_light", "cos_view", "cos_half", "cos_diff", "theta_h"), expected.T):
        value = getattr(angles, field)
        assert value.dtype == dtype and value.shape == (len(light),)
        np.testing.assert_allclose(value.double().numpy(), column, rtol=1e-4, atol=1e-4, err_msg=field)
    # θh exactly 0 when the normal is the half vector
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype)
    assert float(half_vector_angles(n, n, n).theta_h) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_vgroove_shadowing_reference_symmetry_range(dtype):
    light, view, normal = arbitrary_directions(400, seed=2)
    forward = half_vector_angles(*as_tensors(dtype, light, view, normal))
    backward = half_vector_angles(*as_tensors(dtype, view, light, normal))
    g_forward = vgroove_shadowing(forward.cos_half, forward.cos_view, forward.cos_light, forward.cos_diff)
    g_backward = vgroove_shadowing(backward.cos_half, backward.cos_view, backward.cos_light, backward.cos_diff)
    torch.testing.assert_close(g_forward, g_backward, rtol=1e-5, atol=1e-6)
    assert (g_forward >= 0).all() and (g_forward <= 1).all()
    expected, valid = [], []
    for k in range(len(light)):
        cl, cv, ch, cd, _ = reference_angles(light[k], view[k], normal[k])
        expected.append(reference_shadowing(ch, cv, cl, cd))
        valid.append(cl > 0 and cv > 0)
    valid = np.array(valid)
    np.testing.assert_allclose(g_forward.double().numpy()[valid], np.array(expected)[valid], rtol=1e-4, atol=1e-5)
    assert 0 < (g_forward < 1).float().mean() < 1  # both the clamp and the groove term occur


def test_schlick_fresnel_formula():
    cos_diff = torch.linspace(-0.2, 1.2, 15, dtype=torch.float64)
    for ior in (1.3, 1.5, 2.0):
        f0 = ((ior - 1) / (ior + 1)) ** 2
        expected = [f0 + (1 - f0) * (1 - min(1.0, max(0.0, c))) ** 5 for c in cos_diff.tolist()]
        np.testing.assert_allclose(schlick_fresnel(cos_diff, ior).numpy(), expected, rtol=1e-12)
    assert float(schlick_fresnel(torch.tensor(1.0), 1.5)) == pytest.approx(0.04)


# ---------------------------------------------------------------- design rows
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fresnel", ["constant", "schlick"])
def test_dense_design_matches_reference_rows(dtype, fresnel):
    for name, (light, view, normal) in direction_sets().items():
        rows = design_rows(*as_tensors(dtype, light, view, normal), fresnel=fresnel, ior=1.5)
        assert isinstance(rows, DesignRows)
        assert rows.index_low.dtype == torch.long
        for field in ("diffuse", "weight_low", "weight_high"):
            assert getattr(rows, field).dtype == dtype and getattr(rows, field).shape == (len(light),)
        dense = dense_design(rows, NUM_BINS)
        assert dense.shape == (len(light), NUM_BINS + 1)
        expected = np.stack([reference_row(light[k], view[k], normal[k], fresnel=fresnel) for k in range(len(light))])
        scale = np.maximum(np.abs(expected).max(axis=1, keepdims=True), 1.0)
        np.testing.assert_allclose(dense.double().numpy() / scale, expected / scale,
                                   rtol=0, atol=2e-4 if dtype == torch.float32 else 1e-9, err_msg=name)
        # diffuse weight exactly 1/π or 0; specular weights non-negative
        assert set(np.unique(rows.diffuse.double().numpy()).round(6)) <= {0.0, round(1 / math.pi, 6)}
        assert (rows.weight_low >= 0).all() and (rows.weight_high >= 0).all()


def test_design_rows_fresnel_only_scales_specular():
    light, view, normal = colocated_directions(100, seed=3, theta_d_deg=40.0, max_theta_h_deg=55.0)
    tensors = as_tensors(torch.float64, light, view, normal)
    constant = design_rows(*tensors)
    schlick = design_rows(*tensors, fresnel="schlick", ior=1.5)
    f = schlick_fresnel(half_vector_angles(*tensors).cos_diff, 1.5)
    torch.testing.assert_close(schlick.diffuse, constant.diffuse)
    torch.testing.assert_close(schlick.weight_low, constant.weight_low * f)
    torch.testing.assert_close(schlick.weight_high, constant.weight_high * f)
    assert not torch.allclose(schlick.weight_low, constant.weight_low)
    with pytest.raises(ValueError):
        design_rows(*tensors, fresnel="conductor")


@pytest.mark.parametrize("dtype", DTYPES)
def test_cutoff_rows_are_exactly_zero(dtype):
    """Co-located light/view on the half vector, normal tilted just above / below 60°."""
    rng = np.random.default_rng(4)
    count = 50
    half = unit(rng.normal(size=(count, 3)))
    axis = perpendicular(half, rng)
    for delta, beyond in ((1e-4, True), (2e-3, True), (-1e-4, False), (-2e-3, False)):
        normal = unit(rotate(half, axis, np.full(count, CUTOFF + delta)))
        rows = design_rows(*as_tensors(dtype, half, half, normal))
        if beyond:
            assert (rows.weight_low == 0).all() and (rows.weight_high == 0).all()
            dense = dense_design(rows, NUM_BINS)
            assert (dense[:, 1:] == 0).all()
        else:
            assert ((rows.weight_low + rows.weight_high) > 0).all()
        torch.testing.assert_close(rows.diffuse, torch.full((count,), 1 / math.pi, dtype=dtype))
    # just below the cut-off only nodes up to cutoff_index are touched
    normal = unit(rotate(half, axis, np.full(count, CUTOFF - 1e-4)))
    dense = dense_design(design_rows(*as_tensors(dtype, half, half, normal)), NUM_BINS)
    assert (dense[:, 2 + cutoff_index(NUM_BINS):] == 0).all()


# ---------------------------------------------------------------- applying the rows
@pytest.mark.parametrize("dtype", DTYPES)
def test_apply_design_matches_dense_product(dtype):
    basis = random_basis(5, dtype)
    # an unstructured basis exercises every node, not only smooth tables
    basis = basis + torch.rand(basis.shape, generator=torch.Generator().manual_seed(9), dtype=dtype)
    for light, view, normal in direction_sets().values():
        rows = design_rows(*as_tensors(dtype, light, view, normal))
        values = apply_design(rows, basis)
        assert values.shape == (len(light), 5, 3) and values.dtype == dtype
        dense = dense_design(rows, NUM_BINS)
        expected = torch.einsum("nm,bcm->nbc", dense, basis)
        torch.testing.assert_close(values, expected, rtol=1e-5, atol=1e-5)
    # leading dims are preserved
    light, view, normal = direction_sets()["arbitrary"]
    rows = design_rows(*[t[:100].reshape(10, 10, 3) for t in as_tensors(dtype, light, view, normal)])
    assert apply_design(rows, basis).shape == (10, 10, 5, 3)
    assert dense_design(rows, NUM_BINS).shape == (10, 10, NUM_BINS + 1)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fresnel", ["constant", "schlick"])
def test_evaluate_brdf_matches_loop_reference(dtype, fresnel):
    basis = random_basis(4, dtype, seed=1)
    for name, (light, view, normal) in direction_sets().items():
        weights = random_weights(len(light), 4, seed=2)
        value = evaluate_brdf(basis, torch.tensor(weights, dtype=dtype),
                              *as_tensors(dtype, light, view, normal), fresnel=fresnel)
        assert value.shape == (len(light), 3) and value.dtype == dtype
        expected = reference_brdf(basis.double().numpy(), weights, light, view, normal, fresnel=fresnel)
        scale = max(1.0, float(np.abs(expected).max()))
        np.testing.assert_allclose(value.double().numpy() / scale, expected / scale,
                                   rtol=0, atol=2e-4 if dtype == torch.float32 else 1e-9, err_msg=name)
        # back-facing observations give exactly zero, diffuse included
        cos_light = np.sum(light * normal, -1)
        cos_view = np.sum(view * normal, -1)
        back = (cos_light <= 0) | (cos_view <= 0)
        assert back.any() or name == "colocated5deg"
        assert (value[torch.from_numpy(back)] == 0).all()


def test_evaluate_brdf_equals_rows_times_blended_basis():
    dtype = torch.float64
    basis = random_basis(3, dtype, seed=5)
    light, view, normal = colocated_directions(100, seed=6)
    weights = torch.tensor(random_weights(100, 3, seed=7), dtype=dtype)
    tensors = as_tensors(dtype, light, view, normal)
    dense = dense_design(design_rows(*tensors), NUM_BINS)  # (N, M+1)
    blended = torch.einsum("nb,bcm->ncm", weights, basis)  # per-observation blended coefficients
    expected = torch.einsum("nm,ncm->nc", dense, blended)
    torch.testing.assert_close(evaluate_brdf(basis, weights, *tensors), expected)
    # a single weight vector broadcasts over observations
    torch.testing.assert_close(evaluate_brdf(basis, weights[0], *tensors),
                               evaluate_brdf(basis, weights[0].expand(100, 3), *tensors))


@pytest.mark.parametrize("dtype", DTYPES)
def test_shade(dtype):
    basis = random_basis(2, dtype, seed=8)
    light, view, normal = arbitrary_directions(120, seed=9)
    tensors = as_tensors(dtype, light, view, normal)
    weights = torch.tensor(random_weights(len(light), 2, seed=10), dtype=dtype)
    irradiance = torch.rand(len(light), 3, dtype=dtype) + 0.5
    radiance = shade(basis, weights, *tensors, irradiance)
    brdf = reference_brdf(basis.double().numpy(), weights.double().numpy(), light, view, normal)
    cos_light = np.maximum(np.sum(light * normal, -1), 0.0)[:, None]
    expected = brdf * irradiance.double().numpy() * cos_light
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(radiance.double().numpy() / scale, expected / scale,
                               rtol=0, atol=2e-4 if dtype == torch.float32 else 1e-9)
    grey = shade(basis, weights, *tensors, irradiance[:, :1])
    assert grey.shape == (len(light), 3)


# ---------------------------------------------------------------- robustness and gradients
def degenerate_directions():
    z = [0.0, 0.0, 1.0]
    s = math.sin(math.radians(30.0))
    c = math.cos(math.radians(30.0))
    tiny = 1e-9
    cases = [
        (z, z, z),  # θh = 0 exactly, co-located
        ([s, 0.0, c], [-s, 0.0, c], z),  # θh = 0 exactly, symmetric
        ([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], z),  # grazing co-located (n·i = n·o = 0)
        ([1.0, 0.0, tiny], [1.0, 0.0, tiny], z),  # grazing just inside
        ([1.0, 0.0, tiny], [0.0, 0.0, 1.0], z),  # grazing light only
        ([0.0, 0.0, 1.0], [0.0, 1.0, tiny], z),  # grazing view only
        ([1.0, 0.0, tiny], [-1.0, 0.0, tiny], z),  # near-opposite grazing, θh ≈ 0
        ([1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], z),  # i = -o, h undefined
        ([0.0, 0.0, -1.0], [0.0, 0.0, -1.0], z),  # back-facing
        ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], z),  # i = -o along the normal
        ([s, 0.0, -c], [0.0, 0.0, 1.0], z),  # light behind
    ]
    light, view, normal = (np.array([case[k] for case in cases]) for k in range(3))
    return unit(light), unit(view), unit(normal)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fresnel", ["constant", "schlick"])
def test_no_nan_or_inf_at_degenerate_inputs(dtype, fresnel):
    light, view, normal = as_tensors(dtype, *degenerate_directions())
    basis = random_basis(2, dtype, seed=11)
    weights = torch.full((len(light), 2), 0.5, dtype=dtype)
    normal = normal.clone().requires_grad_(True)
    light = light.clone().requires_grad_(True)
    rows = design_rows(light, view, normal, fresnel=fresnel)
    for field in rows:
        assert torch.isfinite(field.double()).all()
    assert torch.isfinite(dense_design(rows, NUM_BINS)).all()
    value = evaluate_brdf(basis, weights, light, view, normal, fresnel=fresnel)
    radiance = shade(basis, weights, light, view, normal, torch.ones(len(light), 1, dtype=dtype), fresnel=fresnel)
    assert torch.isfinite(value).all() and torch.isfinite(radiance).all()
    (value.sum() + radiance.sum()).backward()
    assert torch.isfinite(normal.grad).all() and torch.isfinite(light.grad).all()
    angles = half_vector_angles(light, view, normal)
    g = vgroove_shadowing(angles.cos_half, angles.cos_view, angles.cos_light, angles.cos_diff)
    assert torch.isfinite(g).all() and (g >= 0).all() and (g <= 1).all()
    # θh = 0 rows hit node 0 with their full weight and are the specular peak
    assert int(rows.index_low[0]) == 0 and float(rows.weight_high[0].detach()) == pytest.approx(0.0, abs=1e-6)
    fresnel_at_normal = 1.0 if fresnel == "constant" else ((1.5 - 1) / (1.5 + 1)) ** 2
    expected_peak = basis[:, :, 0] / math.pi + 0.25 * fresnel_at_normal * basis[:, :, 1]
    torch.testing.assert_close(value[0].detach(), (0.5 * expected_peak).sum(0))
    # back-facing and i = -o observations are exactly zero
    for k in (7, 8, 9, 10):
        assert (value[k] == 0).all()


def test_gradients_flow_through_normal():
    dtype = torch.float64
    basis = random_basis(3, dtype, seed=12)
    light, view, normal = colocated_directions(12, seed=13, max_theta_h_deg=50.0)
    light_t, view_t, normal_t = as_tensors(dtype, light, view, normal)
    weights = torch.tensor(random_weights(12, 3, seed=14), dtype=dtype)

    def brdf_of_normal(n):
        return evaluate_brdf(basis, weights, light_t, view_t, torch.nn.functional.normalize(n, dim=-1))

    parameter = normal_t.clone().requires_grad_(True)
    brdf_of_normal(parameter).sum().backward()
    assert torch.isfinite(parameter.grad).all()
    assert (parameter.grad.norm(dim=-1) > 0).all()
    assert torch.autograd.gradcheck(brdf_of_normal, (normal_t.clone().requires_grad_(True),), eps=1e-7, atol=1e-5)
    # float32 gradients also finite and close to float64 ones
    parameter32 = normal_t.float().requires_grad_(True)
    evaluate_brdf(basis.float(), weights.float(), light_t.float(), view_t.float(),
                  torch.nn.functional.normalize(parameter32, dim=-1)).sum().backward()
    torch.testing.assert_close(parameter32.grad.double(), parameter.grad, rtol=5e-2, atol=5e-2)
