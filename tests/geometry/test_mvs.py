"""init=colmap's dense MVS path (svflash.geometry.mvs).

pycolmap's patch_match_stereo needs a CUDA build and a GPU, which CI lacks; here COLMAP's three
dense steps are replaced by fakes that check their inputs the way COLMAP reads them (a model
whose image names are files of the image folder) and write what stereo_fusion writes (an
oriented point cloud, here sampled from the true surface). Everything around them is real:
photo conversion, model renaming, reading fused.ply, Poisson depth 7, remeshing, the stage's
choice between MVS and the visual hull.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

import svflash_plugins.init_colmap as plugin
from svflash.geometry.surface import hausdorff
from svflash.io.capture import load_capture
from svflash.io.result import load_mesh


def fake_dense_steps(monkeypatch, truth: dict, calls: list, fail: bool = False):
    def undistort_images(output_path, input_path, image_path, **_):
        reconstruction = pycolmap.Reconstruction(str(input_path))
        missing = [i.name for i in reconstruction.images.values() if not (Path(image_path) / i.name).is_file()]
        assert not missing, f"COLMAP would not find {missing} in {image_path}"
        Path(output_path).mkdir(parents=True, exist_ok=True)
        calls.append(("undistort", len(reconstruction.images)))

    def patch_match_stereo(workspace_path, **_):
        if fail:
            raise RuntimeError("Dense stereo reconstruction requires CUDA")
        calls.append(("patch_match", str(workspace_path)))

    def stereo_fusion(output_path, workspace_path, **_):
        import pymeshlab
        import trimesh

        mesh = trimesh.Trimesh(truth["vertices"], truth["faces"], process=False)
        points, face = trimesh.sample.sample_surface(mesh, 30000, seed=0)
        normals = mesh.face_normals[face]
        mesh_set = pymeshlab.MeshSet()
        mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=points, v_normals_matrix=normals))
        mesh_set.save_current_mesh(str(output_path), save_vertex_normal=True)  # COLMAP writes nx ny nz too
        calls.append(("fusion", str(output_path)))

    monkeypatch.setattr(pycolmap, "undistort_images", undistort_images)
    monkeypatch.setattr(pycolmap, "patch_match_stereo", patch_match_stereo)
    monkeypatch.setattr(pycolmap, "stereo_fusion", stereo_fusion)
    monkeypatch.setattr(plugin, "cuda_mvs_available", lambda: True)


def test_dense_mvs_start_mesh(synthetic_capture, monkeypatch):
    truth = load_mesh(synthetic_capture / "ground_truth" / "mesh.ply")
    calls = []
    fake_dense_steps(monkeypatch, truth, calls)
    capture = load_capture(synthetic_capture, dtype=torch.float64)
    state = plugin.ColmapInit({"target_vertices": 3000})(capture, None)
    assert [c[0] for c in calls] == ["undistort", "patch_match", "fusion"]
    assert calls[0][1] == len(capture)
    assert state.info["mvs"] is True and state.info["mvs_points"] == 30000
    assert 2000 < len(state.vertices) < 4500
    distance = hausdorff(state.vertices.numpy(), state.faces.numpy(), truth["vertices"], truth["faces"])
    radius = float(np.linalg.norm(truth["vertices"], axis=1).mean())
    assert distance["mean"] < 0.005 * radius, distance
    # outward: the normals point away from the centre
    assert float((state.normals * state.vertices).sum(-1).gt(0).double().mean()) > 0.99


def test_dense_mvs_failure_falls_back_to_the_visual_hull(synthetic_capture, monkeypatch):
    truth = load_mesh(synthetic_capture / "ground_truth" / "mesh.ply")
    calls = []
    fake_dense_steps(monkeypatch, truth, calls, fail=True)
    capture = load_capture(synthetic_capture, dtype=torch.float64)
    state = plugin.ColmapInit({"target_vertices": 2000, "resolution": 48})(capture, None)
    assert state.info["mvs"] is False
    assert "dense MVS failed" in state.info["init_fallback"] and "CUDA" in state.info["init_fallback"]
    assert len(state.faces) > 100


def test_mvs_switched_off_uses_the_hull_without_probing(synthetic_capture, monkeypatch):
    monkeypatch.setattr(plugin, "cuda_mvs_available", lambda: pytest.fail("probed although init.mvs=false"))
    capture = load_capture(synthetic_capture, dtype=torch.float64)
    state = plugin.ColmapInit({"mvs": False, "target_vertices": 2000, "resolution": 48})(capture, None)
    assert state.info["mvs"] is False and "init.mvs=false" in state.info["init_fallback"]
