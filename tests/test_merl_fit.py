"""benchmarks/merl_fit.py: the neural-BRDF evaluator, Rusinkiewicz directions, the one-basis fit
and a tiny end-to-end run on two MERL materials."""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MERL = DATA / "brdf" / "merl_nbrdf.zip"
SPEC = importlib.util.spec_from_file_location("merl_fit", REPO / "benchmarks" / "merl_fit.py")
mf = importlib.util.module_from_spec(SPEC)
sys.modules["merl_fit"] = mf
SPEC.loader.exec_module(mf)

needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is absent")


def numpy_neural(layers, theta_h, theta_d, phi_d):
    """The MLP evaluated directly in float64 numpy from the (in, out) kernels."""
    x = np.stack([np.sin(theta_h), np.zeros_like(theta_h), np.cos(theta_h),
                  np.sin(theta_d) * np.cos(phi_d), np.sin(theta_d) * np.sin(phi_d), np.cos(theta_d)], axis=-1)
    (k1, b1), (k2, b2), (k3, b3) = [(k.astype(np.float64), b.astype(np.float64)) for k, b in layers]
    h = np.maximum(x @ k1 + b1, 0.0)
    h = np.maximum(h @ k2 + b2, 0.0)
    return np.maximum(np.exp(h @ k3 + b3) - 1.0, 0.0)


@needs_data
def test_neural_evaluator_matches_numpy():
    names = mf.list_materials(MERL)
    assert len(names) == 100 and "alum-bronze" in names
    rng = np.random.default_rng(1)
    theta_h, theta_d = rng.uniform(0, math.pi / 2, (2, 2000))
    phi_d = rng.uniform(0, 2 * math.pi, 2000)
    for name in ("alum-bronze", "blue-acrylic"):
        expected = numpy_neural(mf.neural_weights(MERL, name), theta_h, theta_d, phi_d)
        for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 2e-5)):
            brdf = mf.load_neural_brdf(MERL, name, dtype=dtype, chunk_size=512)
            got = brdf(torch.as_tensor(theta_h), torch.as_tensor(theta_d), torch.as_tensor(phi_d))
            assert got.shape == (2000, 3) and got.dtype == dtype
            np.testing.assert_allclose(got.double().numpy(), expected, rtol=tol, atol=tol * expected.max())
        assert expected.max() > 0 and (expected >= 0).all()


def test_rusinkiewicz_round_trip():
    generator = torch.Generator().manual_seed(2)
    n = 4000
    theta_h = torch.rand(n, generator=generator, dtype=torch.float64) * 1.55 + 0.01
    theta_d = torch.rand(n, generator=generator, dtype=torch.float64) * 1.55 + 0.01
    phi_d = torch.rand(n, generator=generator, dtype=torch.float64) * 2 * math.pi - math.pi
    light, view, normal = mf.rusinkiewicz_to_vectors(theta_h, theta_d, phi_d)
    for vector in (light, view):
        torch.testing.assert_close(vector.norm(dim=-1), torch.ones(n, dtype=torch.float64))
    half = (light + view) / (light + view).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(torch.acos((half * normal).sum(-1).clamp(-1, 1)), theta_h)
    torch.testing.assert_close(torch.acos((half * light).sum(-1).clamp(-1, 1)), theta_d)
    # the same angles come back, also after an arbitrary rotation of the whole frame
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
    for rotation in (torch.eye(3, dtype=torch.float64), q):
        back = mf.vectors_to_rusinkiewicz(light @ rotation.T, view @ rotation.T, normal @ rotation.T)
        torch.testing.assert_close(back[0], theta_h)
        torch.testing.assert_close(back[1], theta_d)
        wrapped = torch.remainder(back[2] - phi_d + math.pi, 2 * math.pi) - math.pi
        torch.testing.assert_close(wrapped, torch.zeros_like(wrapped), atol=1e-9, rtol=0)
    # the slice: theta_d = 5 degrees, below-horizon samples dropped
    samples = mf.slice_samples(30, 24)
    assert samples.theta_h.shape[0] < 30 * 24
    assert bool((samples.light[:, 2] > 0).all() and (samples.view[:, 2] > 0).all())
    back = mf.vectors_to_rusinkiewicz(samples.light, samples.view, samples.normal)
    torch.testing.assert_close(back[1], torch.full_like(back[1], math.radians(5.0)))


@pytest.mark.parametrize("fresnel", ["constant", "schlick"])
def test_fit_recovers_a_known_basis(fresnel):
    from svflash.brdf import make_basis

    truth = make_basis(torch.tensor([[0.3, 0.5, 0.2]], dtype=torch.float64),
                       torch.tensor([[0.9, 0.7, 0.5]], dtype=torch.float64), torch.tensor([0.15]))
    model = mf.model_on_vectors(truth, fresnel)
    samples = mf.slice_samples(90, 36)
    targets = model(samples.light, samples.view, samples.normal)
    basis = mf.fit_merl_basis(samples, targets, fresnel, weighting="cos")
    assert basis.shape == (1, 3, 91)
    torch.testing.assert_close(basis[..., 0], truth[..., 0], rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(basis, truth, rtol=1e-4, atol=1e-5 * float(truth.max()))
    fit = mf.model_on_vectors(basis, fresnel)
    scenes = mf.make_scenes(32, 32, 0, envmap_path=None, dtype=torch.float64)
    for scene in scenes:
        assert mf.psnr_srgb_p99(mf.render(scene, model), mf.render(scene, fit)) > 50.0


def test_psnr_protocol():
    reference = torch.rand(100, 3, generator=torch.Generator().manual_seed(3))
    assert mf.psnr_srgb_p99(reference, reference) > 150
    assert abs(mf.exposure(reference * 4) - mf.exposure(reference) / 4) < 1e-9
    # a uniform 1/p99-relative error of 0.1 in the clamped range gives about 20 dB before the gamma
    assert 10 < mf.psnr_srgb_p99(reference, reference * 1.25) < 30
    torch.testing.assert_close(mf.srgb(torch.tensor([0.0, 1.0])), torch.tensor([0.0, 1.0]))


@needs_data
def test_main_runs_on_two_materials(tmp_path):
    out, figure = tmp_path / "merl.json", tmp_path / "merl.png"
    mf.main(["--set", "merl", "--materials", "2", "--resolution", "24", "--env-samples", "16",
             "--theta-h-bins", "45", "--phi-d-bins", "24", "--json", str(out), "--plot", str(figure), "--quiet"])
    result = json.loads(out.read_text())
    assert set(result["mean_psnr_db"]) == {"constant_f", "fixed_ior"}
    assert len(result["materials"]) == 2
    for record in result["materials"]:
        assert {"name", "psnr_constant_f", "psnr_fixed_ior"} <= set(record)
        assert all(math.isfinite(record[k]) and record[k] > 10 for k in ("psnr_constant_f", "psnr_fixed_ior"))
    assert [r["name"] for r in result["materials"]] == mf.list_materials(MERL)[:2]
    assert figure.stat().st_size > 1000
