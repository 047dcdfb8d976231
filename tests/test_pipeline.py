"""The pipeline: split, the bundled example, outputs and resume."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from svflash.pipeline import split_photos

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "tests" / "data" / "bumpy_sphere"


def test_split_is_seeded_and_nine_to_one():
    train = split_photos(72, 0.1, seed=4)
    assert int((~train).sum()) == 7
    assert torch.equal(train, split_photos(72, 0.1, seed=4))
    assert not torch.equal(train, split_photos(72, 0.1, seed=5))
    assert int((~split_photos(5, 0.1, 0)).sum()) == 1  # at least one held out
    assert bool(split_photos(5, 0.0, 0).all())


def svflash(*arguments):
    return subprocess.run([sys.executable, "-m", "svflash.cli", *arguments], capture_output=True, text=True,
                          timeout=600)


def test_readme_main_command_on_the_bundled_example(tmp_path):
    readme = (REPO / "README.md").read_text()
    assert "svflash run capture=tests/data/bumpy_sphere output=outputs/example" in readme
    result = svflash("run", f"capture={EXAMPLE}", f"output={tmp_path / 'example'}", "progress=false")
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((tmp_path / "example" / "metrics.json").read_text())
    assert metrics["init"]["vertices"] == 2562
    assert metrics["iterations"][0]["stages"]["observe"]["unobserved_vertices"] < 100
    # geometry=nehab's finish: the kept mesh's contour vertices moved out until its silhouettes cover the masks
    from svflash.io.checkpoint import read_checkpoint
    from svflash.io.result import load_mesh

    final = metrics["final"]
    assert final["cover_rounds"] >= 1 and final["cover_uncovered_after"] < 0.5 * final["cover_uncovered_before"]
    state, _, best = read_checkpoint(tmp_path / "example" / "checkpoints")
    kept = best if best is not None else state
    written = load_mesh(tmp_path / "example" / "mesh.ply")["vertices"]
    moved = (abs(written - kept.vertices.numpy()) > 1e-7).any(-1)           # mesh.ply holds float32 positions
    assert int(moved.sum()) == final["cover_moved"] > 0
    assert final["test_psnr_db"] >= metrics["iterations"][kept.iteration - 1]["test_psnr_db"] - 0.05


def test_resume_continues_from_the_last_checkpoint(tmp_path, synthetic_capture):
    out = tmp_path / "run"
    first = svflash("run", f"capture={synthetic_capture}", f"output={out}", "progress=false",
                    "pipeline.max_iterations=1")
    assert first.returncode == 0, first.stderr[-3000:]
    assert sorted(path.name for path in (out / "checkpoints").iterdir()) == ["iteration_1.npz", "latest.json"]
    second = svflash("run", f"capture={synthetic_capture}", f"output={out}", "progress=false",
                     "pipeline.max_iterations=2")
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resuming from" in (second.stdout + second.stderr)
    metrics = json.loads((out / "metrics.json").read_text())
    assert [it["iteration"] for it in metrics["iterations"]] == [1, 2]
    assert sorted(path.name for path in (out / "checkpoints").iterdir()) == ["iteration_2.npz", "latest.json"]


def test_killed_run_resumes_to_the_same_result(tmp_path, synthetic_capture):
    import os
    import signal
    import time

    import numpy as np

    from svflash.io.result import load_mesh

    arguments = [sys.executable, "-m", "svflash.cli", "run", f"capture={synthetic_capture}", "progress=false",
                 "brdf.num_basis=2", "pipeline.max_iterations=3", "pipeline.stop_when_test_rises=false",
                 "normals.iterations=5"]
    reference = subprocess.run(arguments + [f"output={tmp_path / 'whole'}"], capture_output=True, text=True,
                               timeout=600)
    assert reference.returncode == 0, reference.stderr[-2000:]

    out = tmp_path / "interrupted"
    process = subprocess.Popen(arguments + [f"output={out}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = out / "checkpoints" / "latest.json"  # written last: the checkpoint is whole
    deadline = time.time() + 600
    while not checkpoint.exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert checkpoint.exists() and not (out / "metrics.json").exists(), "the run must be killed mid-way"

    resumed = subprocess.run(arguments + [f"output={out}"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming from" in resumed.stdout + resumed.stderr
    whole = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    again = json.loads((out / "metrics.json").read_text())
    assert [it["iteration"] for it in again["iterations"]] == [1, 2, 3]
    for a, b in zip(whole["iterations"], again["iterations"]):
        assert a["test_rmse"] == pytest.approx(b["test_rmse"], rel=1e-6)
    first, second = load_mesh(tmp_path / "whole" / "mesh.ply"), load_mesh(out / "mesh.ply")
    assert np.allclose(first["weights"], second["weights"], atol=1e-6)
    assert np.allclose(first["normals"], second["normals"], atol=1e-6)


def test_patience_counts_iterations_since_the_best():
    from svflash.pipeline import patience_spent

    assert patience_spent(2, 1, 1)            # the paper's rule: stop at the first rise
    assert not patience_spent(2, 1, 2) and patience_spent(3, 1, 2)
    assert not patience_spent(3, 3, 1)        # a new best never stops


def test_keep_last_writes_the_last_iteration(synthetic_capture, tmp_path):
    from svflash.api import run

    metrics = run(synthetic_capture, tmp_path / "out", ["pipeline.max_iterations=2",
                                                        "pipeline.stop_when_test_rises=false",
                                                        "pipeline.keep=last", "geometry=none", "brdf.num_basis=2",
                                                        "normals.iterations=3", "progress=false"])
    assert metrics["best_iteration"] == 2 and metrics["stopped"]["reason"] == "max_iterations"
