"""The `geometry=nehab` stage (plugins/geometry_nehab.py, a built-in stage): closed-form checks
of the solve, a dense reference, the conformance suite, and a run selected by config."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from svflash.testing import check_stage
from svflash_plugins.geometry_nehab import NehabGeometry, mesh_edges, nehab_positions, nehab_solve, vertex_normals


def icosphere(subdivisions: int):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def mean_edge(vertices, faces):
    edges = mesh_edges(faces)
    return float(np.linalg.norm(vertices[edges[:, 1]] - vertices[edges[:, 0]], axis=1).mean())


def grid(n: int):
    """An n x n vertex grid over [-1, 1]^2 at z = 0, two triangles per cell (counter-clockwise)."""
    t = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(t, t, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def noisy_sphere(subdivisions: int, relative_noise: float = 0.3, seed: int = 0):
    """A unit icosphere with its vertices moved along the true normals by N(0, (noise h)^2)."""
    vertices, faces = icosphere(subdivisions)
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    h = mean_edge(vertices, faces)
    noise = np.random.default_rng(seed).normal(scale=relative_noise * h, size=(len(vertices), 1))
    return vertices + noise * normals, faces, normals


def sphere_error(points):
    return float(np.abs(np.linalg.norm(points, axis=1) - 1.0).mean())


# (a) a noisy sphere with the true normals as targets ---------------------------------------------

@pytest.mark.parametrize("motion", ["free", "normal"])
def test_noisy_sphere_is_pulled_back_onto_the_sphere(motion):
    noisy, faces, normals = noisy_sphere(3)
    result, info = nehab_solve(noisy, faces, normals, position_weight=0.1, iterations=2, motion=motion)
    before, after = sphere_error(noisy), sphere_error(result)
    factor = before / after
    print(f"sphere 642 vertices, motion={motion}: mean distance {before:.5f} -> {after:.5f} ({factor:.2f}x); "
          f"edge cosine RMS {info['edge_cosine_rms_before']:.4f} -> {info['edge_cosine_rms_after']:.4f}")
    assert factor > 3.0
    assert info["edge_cosine_rms_after"] < 0.2 * info["edge_cosine_rms_before"]
    assert info["linear_solves"] == 2 and info["clamped"] == 0


def test_the_true_sphere_is_a_fixed_point_and_the_solve_is_scale_free():
    vertices, faces = icosphere(3)
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    # each chord of a sphere is perpendicular to the bisector of its end normals: zero residual
    assert np.abs(nehab_positions(vertices, faces, normals) - vertices).max() < 1e-12
    noisy, faces, normals = noisy_sphere(3, seed=1)
    unit = nehab_positions(noisy, faces, normals, 0.1, 2)
    scaled = nehab_positions(0.05 * noisy + np.array([0.3, -0.1, 0.2]), faces, normals, 0.1, 2)
    assert np.abs((scaled - np.array([0.3, -0.1, 0.2])) / 0.05 - unit).max() < 1e-9


def test_the_weight_means_the_same_at_another_resolution():
    factors = []
    for subdivisions in (3, 4):
        noisy, faces, normals = noisy_sphere(subdivisions)
        factors.append(sphere_error(noisy) / sphere_error(nehab_positions(noisy, faces, normals, 0.1, 2)))
    print(f"denoising factor at 642 / 2562 vertices: {factors[0]:.2f}x / {factors[1]:.2f}x")
    assert min(factors) > 3.0 and abs(factors[0] - factors[1]) < 0.2 * max(factors)


def test_max_displacement_clamps_every_vertex():
    noisy, faces, normals = noisy_sphere(3)
    h = mean_edge(noisy, faces)
    result, info = nehab_solve(noisy, faces, normals, 0.1, 2, max_displacement=0.05)
    assert np.linalg.norm(result - noisy, axis=1).max() <= 0.05 * h * (1 + 1e-12)
    assert info["clamped"] > 0
    assert np.array_equal(nehab_positions(noisy, faces, normals, 0.1, 1, max_displacement=0.0), noisy)


# (b) a flat grid with the normals of a tilted plane or of a bump ---------------------------------

@pytest.mark.parametrize("motion", ["free", "normal"])
def test_flat_grid_with_tilted_plane_normals_becomes_that_plane(motion):
    vertices, faces = grid(31)
    slope = np.array([0.3, -0.2])
    normal = np.array([-slope[0], -slope[1], 1.0]) / np.linalg.norm([-slope[0], -slope[1], 1.0])
    result = nehab_positions(vertices, faces, np.tile(normal, (len(vertices), 1)), position_weight=1e-6,
                             iterations=2, motion=motion)
    offsets = result @ normal              # signed distances along the plane's normal
    deviation = np.abs(offsets - offsets.mean()).max()
    tilt = np.ptp(vertices[:, :2] @ slope)  # 1.0: how far the start is from the plane
    print(f"tilted plane, motion={motion}: max distance to the plane {deviation:.2e} (start {tilt:.2f})")
    assert deviation < 1e-3 * tilt
    assert abs(offsets.mean()) < 1e-3      # the anchor: the plane passes through the start's centre
    if motion == "normal":                 # height-field motion: x and y stay
        assert np.abs(result[:, :2] - vertices[:, :2]).max() < 1e-12


def bump(x, y, amplitude=0.3, width=0.4):
    return amplitude * np.exp(-(x ** 2 + y ** 2) / width ** 2)


def bump_normals(x, y, amplitude=0.3, width=0.4):
    g = -2.0 / width ** 2 * bump(x, y, amplitude, width)
    normals = np.stack([-g * x, -g * y, np.ones_like(x)], axis=1)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_flat_grid_with_bump_normals_becomes_the_bump():
    vertices, faces = grid(41)
    normals = bump_normals(vertices[:, 0], vertices[:, 1])
    start = vertices[:, 2] - bump(vertices[:, 0], vertices[:, 1])
    start_error = np.abs(start - start.mean()).max()
    # the paper's depth-only unknowns: the surface is the bump up to a constant (the anchor)
    result = nehab_positions(vertices, faces, normals, position_weight=1e-6, iterations=2, motion="normal")
    height = result[:, 2] - bump(result[:, 0], result[:, 1])
    error = np.abs(height - height.mean()).max()
    # free motion follows the normals too, but the vertices (and the normals they carry) drift sideways
    free = nehab_positions(vertices, faces, normals, position_weight=1e-6, iterations=2, motion="free")
    free_height = free[:, 2] - bump(free[:, 0], free[:, 1])
    free_error = np.abs(free_height - free_height.mean()).max()
    print(f"bump of 0.3 on a 41x41 grid: max height error {start_error:.4f} -> {error:.4f} (normal), "
          f"{free_error:.4f} (free)")
    assert error < 0.01 and error < start_error / 25
    assert free_error < start_error / 3


# (c) the sparse solve against a dense numpy least squares --------------------------------------

def dense_reference(anchor, faces, targets, position_weight, iterations, motion):
    """The objective written out row by row and minimised with numpy.linalg.lstsq."""
    count = len(anchor)
    edges = sorted({tuple(sorted((int(f[a]), int(f[b])))) for f in faces for a, b in ((0, 1), (1, 2), (2, 0))})
    unit = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    h = np.mean([np.linalg.norm(anchor[j] - anchor[i]) for i, j in edges])
    if motion == "normal":
        directions = np.zeros_like(anchor)
        for f in faces:
            directions[f] += np.cross(anchor[f[1]] - anchor[f[0]], anchor[f[2]] - anchor[f[0]])
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        basis = np.zeros((3 * count, count))
        for p in range(count):
            basis[3 * p:3 * p + 3, p] = directions[p]
    else:
        basis = np.eye(3 * count)
    current = anchor.copy()
    for _ in range(iterations):
        rows, rhs = [], []
        for p in range(count):
            for a in range(3):
                row = np.zeros(3 * count)
                row[3 * p + a] = np.sqrt(position_weight / count) / h
                rows.append(row)
                rhs.append(np.sqrt(position_weight / count) / h * anchor[p, a])
        for i, j in edges:
            n = (unit[i] + unit[j]) / np.linalg.norm(unit[i] + unit[j])
            length = max(np.linalg.norm(current[j] - current[i]), 0.1 * h)
            w = np.sqrt((1 - position_weight) / len(edges)) / length
            row = np.zeros(3 * count)
            row[3 * j:3 * j + 3] = w * n
            row[3 * i:3 * i + 3] = -w * n
            rows.append(row)
            rhs.append(0.0)
        matrix, rhs = np.array(rows), np.array(rhs)
        # X = P + U t: solve for t
        t, *_ = np.linalg.lstsq(matrix @ basis, rhs - matrix @ anchor.ravel(), rcond=None)
        current = anchor + (basis @ t).reshape(-1, 3)
        objective = float(np.sum((matrix @ current.ravel() - rhs) ** 2))
    return current, objective


@pytest.mark.parametrize("motion,iterations", [("free", 1), ("free", 3), ("normal", 2)])
def test_sparse_solve_matches_a_dense_lstsq(motion, iterations):
    rng = np.random.default_rng(7)
    vertices, faces = icosphere(1)                       # 42 vertices, 120 edges
    anchor = vertices * (1 + 0.05 * rng.normal(size=(len(vertices), 1))) + 0.02 * rng.normal(size=vertices.shape)
    targets = vertices + 0.3 * rng.normal(size=vertices.shape)
    expected, objective = dense_reference(anchor, faces, targets, 0.2, iterations, motion)
    result, info = nehab_solve(anchor, faces, targets, 0.2, iterations, motion=motion)
    print(f"dense vs sparse ({motion}, {iterations} solves): {np.abs(result - expected).max():.2e}")
    assert np.abs(result - expected).max() < 1e-8
    assert info["objective"] == pytest.approx(objective, rel=1e-8)
    assert np.abs(result - anchor).max() > 1e-3      # it did move
    cg = nehab_positions(anchor, faces, targets, 0.2, iterations, solver="cg", motion=motion)
    assert np.abs(cg - expected).max() < 1e-7


def test_vertex_normals_match_svflash():
    from svflash.geometry.mesh import vertex_normals as reference

    noisy, faces, _ = noisy_sphere(2)
    expected = reference(torch.as_tensor(noisy), torch.as_tensor(faces)).numpy()
    assert np.abs(vertex_normals(noisy, faces) - expected).max() < 1e-12


# (d) the conformance suite and the stage's fields ----------------------------------------------

def test_stage_passes_the_conformance_suite(small_scene):
    from svflash.testing import check_stage

    assert set(check_stage(NehabGeometry, scene=small_scene).values()) == {"passed"}
    config = NehabGeometry.Config(motion="normal", solver="cg", iterations=1)
    assert set(check_stage(NehabGeometry, config=config, scene=small_scene).values()) == {"passed"}


def test_stage_moves_vertices_keeps_fields_and_drops_observations(small_scene):
    capture, state = small_scene
    generator = torch.Generator().manual_seed(0)
    noisy = state.vertices + 0.002 * torch.randn(state.vertices.shape, generator=generator, dtype=state.dtype)
    result = NehabGeometry()(capture, state.replace(vertices=noisy))
    assert result.faces is state.faces and result.normals is state.normals and result.weights is state.weights
    assert result.basis is state.basis and result.observations is None
    assert result.vertices.shape == state.vertices.shape and result.vertices.dtype == state.dtype
    truth_error = (noisy - state.vertices).norm(dim=1).mean()
    assert (result.vertices - state.vertices).norm(dim=1).mean() < truth_error   # the true normals help
    info = result.info
    assert info["nehab_mean_displacement"] > 0 and info["nehab_max_displacement"] >= info["nehab_mean_displacement"]
    assert (info["nehab_linear_solves"] == 2
            and info["nehab_edge_cosine_rms_after"] < info["nehab_edge_cosine_rms_before"])


def test_config_ranges_are_checked():
    from svflash.config import ConfigError

    for bad in ({"position_weight": 0.0}, {"position_weight": 1.5}, {"iterations": 0}, {"max_displacement": -1.0},
                {"solver": "qr"}, {"motion": "sideways"}):
        with pytest.raises(ConfigError):
            NehabGeometry(bad)


# (e) a built-in stage, chosen by config ---------------------------------------------------------

def test_nehab_geometry_conforms():
    assert set(check_stage(NehabGeometry).values()) == {"passed"}


def test_plugin_is_listed_and_selected_by_config(tmp_path, synthetic_capture):
    from svflash.io.result import load_mesh

    listing = subprocess.run([sys.executable, "-m", "svflash.cli", "plugins", f"json={tmp_path / 'p.json'}"],
                             check=False, capture_output=True, text=True, timeout=120)
    assert listing.returncode == 0, listing.stderr
    stages = json.loads((tmp_path / "p.json").read_text())["stages"]
    nehab = [s for s in stages if (s["kind"], s["name"]) == ("geometry", "nehab")]
    assert nehab and nehab[0]["distribution"] == "svflash", stages
    assert "Nehab" in nehab[0]["summary"]

    out = tmp_path / "run"
    run = subprocess.run([sys.executable, "-m", "svflash.cli", "run", f"capture={synthetic_capture}",
                          f"output={out}", "geometry=nehab", "pipeline.max_iterations=1", "brdf.num_basis=2",
                          "progress=false"],
                         check=False, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    geometry = metrics["iterations"][0]["stages"]["geometry"]
    assert geometry["name"] == "nehab" and geometry["nehab_mean_displacement"] > 0
    print("svflash run geometry=nehab:", {k: v for k, v in geometry.items() if k.startswith("nehab_")})
    start, mesh = load_mesh(Path(synthetic_capture) / "mesh.ply"), load_mesh(out / "mesh.ply")
    assert len(mesh["faces"]) == len(start["faces"]) and np.array_equal(mesh["faces"], start["faces"])
    assert mesh["vertices"].shape == start["vertices"].shape
    assert np.abs(mesh["vertices"] - start["vertices"]).max() > 1e-6
