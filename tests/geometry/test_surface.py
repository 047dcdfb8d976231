"""Screened Poisson, density trim, closest-point transfer and Hausdorff distances."""
import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from svflash import registry
from svflash.geometry.surface import closest_point_transfer, hausdorff, screened_poisson, trim_low_density
from svflash.testing import check_stage


def sphere(subdivisions=4, radius=0.05):
    mesh = trimesh.creation.icosphere(subdivisions)
    return np.asarray(mesh.vertices) * radius, np.asarray(mesh.faces), np.asarray(mesh.vertex_normals)


def test_poisson_reconstructs_a_sphere_outward():
    points, _, normals = sphere(3)
    vertices, faces, density = screened_poisson(points, normals, depth=6)
    radius = np.linalg.norm(vertices, axis=1)
    assert np.abs(radius - 0.05).max() < 0.01 * 0.05
    assert trimesh.Trimesh(vertices, faces).volume > 0  # outward faces
    assert density.shape == (len(vertices),) and (density > 0).all()


def test_trim_drops_low_density_faces_and_unused_vertices():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    kept_vertices, kept_faces = trim_low_density(vertices, faces, np.array([1.0, 1.0, 1.0, 0.01]), 0.5)
    assert kept_faces.tolist() == [[0, 1, 2]] and len(kept_vertices) == 3
    same_vertices, same_faces = trim_low_density(vertices, faces, np.ones(4), 0.0)
    assert same_faces is faces


def test_closest_point_transfer_is_exact_for_linear_fields():
    points, faces, _ = sphere(3)
    coefficients = np.array([[2.0, -1.0], [0.5, 3.0], [1.0, 1.0]])
    field = points @ coefficients
    targets = sphere(4, radius=0.0501)[0]
    carried = closest_point_transfer(points, faces, {"f": field}, targets)["f"]
    closest, _, _ = trimesh.proximity.closest_point(trimesh.Trimesh(points, faces, process=False), targets)
    assert np.allclose(carried, closest @ coefficients, atol=1e-10)


def test_hausdorff_matches_trimesh_closest_points():
    points, faces, _ = sphere(3)
    other, other_faces, _ = sphere(4, radius=0.052)
    distance = hausdorff(other, other_faces, points, faces)
    _, reference, _ = trimesh.proximity.closest_point(trimesh.Trimesh(points, faces, process=False), other)
    assert distance["mean"] == pytest.approx(reference.mean(), rel=1e-4)
    assert distance["max"] == pytest.approx(reference.max(), rel=1e-4)


def test_poisson_stage_conforms(small_scene):
    cls = registry.get_stage("geometry", "poisson")
    assert set(check_stage(cls, config=cls.Config(depth=7), scene=small_scene).values()) == {"passed"}


def test_run_with_poisson_logs_geometry_metrics_and_plot(tmp_path, synthetic_capture):
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "svflash.cli", "run", f"capture={synthetic_capture}",
                             f"output={out}",
                             "geometry=poisson", "geometry.depth=7", "brdf.num_basis=2", "pipeline.max_iterations=2",
                             "pipeline.stop_when_test_rises=false", "progress=false"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    for record in metrics["iterations"]:
        assert record["hausdorff_mean"] > 0 and record["hausdorff_max"] >= record["hausdorff_mean"]
        assert 0 <= record["normal_angle_deg"] < 30
        assert "geometry" in record["seconds"]
    assert (out / "iterations.png").stat().st_size > 10_000
    from svflash.io.result import load_mesh
    mesh = load_mesh(out / "mesh.ply")
    lobes = mesh["weights"][:, :2]                 # the default brdf=free_diffuse: 2 lobes, then the RGB albedo
    assert mesh["weights"].shape[1] == 2 + 3 and np.allclose(lobes.sum(1), 1, atol=1e-5)
    assert (mesh["weights"][:, 2:] >= 0).all()
