"""benchmarks/materials.py: the per-material report on a tiny capture and results whose answer is
known (a copper lobe without diffuse, a red diffuse base), in both BRDF models."""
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
SPEC = importlib.util.spec_from_file_location("materials_report", REPO / "benchmarks" / "materials.py")
mr = importlib.util.module_from_spec(SPEC)
sys.modules["materials_report"] = mr
SPEC.loader.exec_module(mr)

CU_F0 = np.array([0.952016, 0.619787, 0.510554])   # Mitsuba 3.9's RGB Cu, (η, k) -> F0
RED = np.array([0.6, 0.05, 0.04])
BSDFS = [{"type": "roughconductor", "distribution": "ggx", "alpha": 0.3, "material": "Cu"},
         {"type": "roughplastic", "distribution": "ggx", "alpha": 0.08, "int_ior": 1.5, "ext_ior": 1.0,
          "nonlinear": False, "diffuse_reflectance": {"type": "rgb", "value": RED.tolist()},
          "specular_reflectance": 1.0}]
MATERIALS = [{"kind": "conductor", "metal": "Cu", "alpha": 0.3},
             {"kind": "plastic", "colour": RED.tolist(), "alpha": 0.08}]


def sphere():
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def true_weights(vertices):
    """``(P, 2)``: copper where x < -1 cm, plastic where x > 1 cm, an even blend between."""
    x = vertices[:, 0]
    copper = np.where(x < -0.01, 1.0, np.where(x > 0.01, 0.0, 0.5))
    return np.stack([copper, 1.0 - copper], axis=-1)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from svflash.io.result import save_mesh

    directory = tmp_path_factory.mktemp("capture")
    truth = directory / "ground_truth"
    vertices, faces = sphere()
    save_mesh(truth / "mesh.ply", torch.as_tensor(vertices), torch.as_tensor(faces))
    np.save(truth / "material_weights.npy", true_weights(vertices).astype(np.float32))
    np.save(truth / "colours.npy", np.zeros_like(vertices, dtype=np.float32))
    (truth / "scene.json").write_text(json.dumps({"spec": {"materials": MATERIALS}, "bsdfs": BSDFS}))
    return directory


def copper_lobe(bins=90):
    from svflash.brdf import make_basis

    return make_basis(torch.zeros(1, 3, dtype=torch.float64), torch.as_tensor(CU_F0)[None],
                      torch.tensor([0.3]), num_bins=bins)


def write_result(directory, basis, weights, model):
    from svflash.io.result import save_result
    from svflash.types import State

    vertices, faces = sphere()
    state = State(vertices=torch.as_tensor(vertices), faces=torch.as_tensor(faces), basis=basis,
                  weights=torch.as_tensor(weights, dtype=torch.float64), brdf_model=model)
    save_result(directory, state)
    return directory


@pytest.fixture(scope="module")
def coupled_result(tmp_path_factory):
    """brdf=basis: basis 0 the copper lobe (ρd = 0), basis 1 a red Lambertian; one-hot weights."""
    red = torch.zeros(1, 3, 91, dtype=torch.float64)
    red[0, :, 0] = torch.as_tensor(RED)
    copper = true_weights(sphere()[0])[:, 0] > 0.5
    weights = np.stack([copper, ~copper], axis=-1).astype(np.float64)
    return write_result(tmp_path_factory.mktemp("basis"), torch.cat([copper_lobe(), red]), weights,
                        {"fresnel": "constant", "ior": 1.5, "cutoff_degrees": 60.0})


def free_diffuse_result(directory, copper_albedo=(0.0, 0.0, 0.0)):
    """brdf=free_diffuse: the copper lobe, a white F0 0.04 lobe, then three unit diffuse bases."""
    from svflash.brdf import make_basis
    from svflash.reflectance import unit_diffuse_bases

    white = make_basis(torch.zeros(1, 3, dtype=torch.float64), torch.full((1, 3), 0.04, dtype=torch.float64),
                       torch.tensor([0.08]))
    basis = torch.cat([copper_lobe(), white, unit_diffuse_bases(3, 90)])
    copper = true_weights(sphere()[0])[:, 0] > 0.5
    weights = np.where(copper[:, None], [1.0, 0.0, *copper_albedo], [0.0, 1.0, *RED])
    return write_result(directory, basis, weights, {"fresnel": "constant", "ior": 1.5, "cutoff_degrees": 60.0,
                                                    "diffuse_bases": 3, "retro": [0.0, 0.0]})


def test_conductor_f0_of_copper():
    assert np.allclose(mr.conductor_f0(*mr.METALS["Cu"]), CU_F0, atol=2e-4)
    assert mr.dielectric_f0(1.5) == pytest.approx(0.04)


def test_albedo_quadrature_against_direct_integrals():
    """A unit Lambertian has albedo 1; the copper lobe's is ρs ∫ D(θ/2) min(1, 2 cos θ) / 4 dω
    (view = normal: n·h = o·h, so G = min(1, 2 n·i)), here with the analytic GGX."""
    from scipy.integrate import quad

    unit = torch.zeros(1, 3, 91, dtype=torch.float64)
    unit[0, :, 0] = 1.0
    diffuse, specular = mr.basis_albedos(unit, {})
    assert np.allclose(diffuse, 1.0, atol=1e-5) and np.allclose(specular, 0.0)
    diffuse, specular = mr.basis_albedos(copper_lobe(), {})
    alpha2 = 0.09

    def integrand(theta):
        cos2 = math.cos(theta / 2) ** 2
        ndf = alpha2 / (math.pi * ((alpha2 - 1.0) * cos2 + 1.0) ** 2)
        return 2 * math.pi * ndf * min(1.0, 2 * math.cos(theta)) / 4 * math.sin(theta)

    expected = quad(integrand, 0.0, math.pi / 2, points=[math.pi / 3], limit=200)[0]
    assert np.allclose(diffuse, 0.0)
    assert np.allclose(specular[0], CU_F0 * expected, rtol=5e-3), (specular[0] / CU_F0, expected)


def test_assignment_leaves_blends_out():
    vertices = sphere()[0]
    label, nearest, distance = mr.assign_materials(vertices + 1e-5, vertices, true_weights(vertices), 0.9)
    assert np.array_equal(nearest, np.arange(len(vertices))) and distance.max() < 2e-5
    x = vertices[:, 0]
    assert np.array_equal(label, np.where(x < -0.01, 0, np.where(x > 0.01, 1, -1)))


def check_copper_and_red(document):
    copper, red = document["materials"]
    assert copper["conductor"] and not red["conductor"]
    assert copper["count"] > 10 and red["count"] > 10
    assert copper["leak"] == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(copper["fit"]["diffuse_rgb"], 0.0, atol=1e-9)
    assert np.allclose(copper["fit"]["specular_chromaticity"], CU_F0 / CU_F0.sum(), atol=1e-6)
    assert np.allclose(copper["truth"]["f0_chromaticity"], CU_F0 / CU_F0.sum(), atol=1e-4)
    ratio = np.asarray(copper["fit"]["specular_albedo_rgb"]) / CU_F0   # one geometric factor for all channels
    assert np.ptp(ratio) < 1e-5 and 0.7 < ratio[0] < 1.0, ratio
    assert np.allclose(red["fit"]["diffuse_rgb"], RED, atol=1e-6)
    assert np.allclose(red["truth"]["diffuse_rgb"], RED)
    assert np.allclose(red["truth"]["f0_rgb"], 0.04)
    return copper, red


def test_coupled_result_has_no_leak_and_the_right_colours(capture, coupled_result):
    document = mr.report(capture, coupled_result)
    assert document["model"] == "basis" and document["unassigned"] > 0
    _, red = check_copper_and_red(document)
    assert red["fit"]["diffuse_share"] == pytest.approx(1.0)
    table = mr.format_table(document)
    assert "conductor Cu a=0.3" in table and "leak 0.000" in table


def test_free_diffuse_result_and_a_known_leak(capture, tmp_path):
    document = mr.report(capture, free_diffuse_result(tmp_path / "clean"))
    assert document["model"] == "free_diffuse"
    _, red = check_copper_and_red(document)
    assert np.allclose(red["fit"]["specular_chromaticity"], 1.0 / 3.0)
    leaky = mr.report(capture, free_diffuse_result(tmp_path / "leaky", copper_albedo=(0.1, 0.1, 0.1)))
    copper = leaky["materials"][0]
    specular = mr.luminance(document["materials"][0]["fit"]["specular_albedo_rgb"])
    assert copper["leak"] == pytest.approx(0.1 / (0.1 + specular), rel=1e-6)
    assert np.allclose(copper["fit"]["diffuse_rgb"], 0.1, atol=1e-6)


def test_cli_writes_json(capture, coupled_result, tmp_path, capsys):
    out = tmp_path / "report.json"
    mr.main(["--capture", str(capture), "--result", str(coupled_result), "--no-mitsuba", "--json", str(out)])
    documents = json.loads(out.read_text())
    assert len(documents) == 1 and documents[0]["materials"][0]["leak"] == pytest.approx(0.0, abs=1e-9)
    assert "leak" in capsys.readouterr().out


def test_mitsuba_albedo_of_a_smooth_conductor_is_its_f0():
    import mitsuba  # noqa: F401  (a dev dependency, setup.cfg)
    values = mr.mitsuba_truth({"type": "roughconductor", "distribution": "ggx", "alpha": 0.01, "material": "Cu"})
    assert np.allclose(values["specular"], CU_F0, atol=2e-3) and np.allclose(values["diffuse"], 0.0)
