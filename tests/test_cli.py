"""`svflash run` config checks (before any work), outputs, and multirun sweeps."""
import json
import subprocess
import sys

import pytest

from svflash.cli import main


def run_cli(*arguments):
    return subprocess.run([sys.executable, "-m", "svflash.cli", *arguments], capture_output=True, text=True,
                          timeout=600)


@pytest.mark.parametrize("override, expected", [
    ("observe.foo=1", "unknown config key 'observe.foo'; allowed keys there: platform, edge_factor"),
    ("pipeline.max_iterations=abc", "pipeline.max_iterations"),
    ("observe.edge_factor=-1", "observe.edge_factor=-1.0 is out of range; it must be between 0.0 and 10.0"),
    ("observe.platform=vulkan", "choose one of: auto, egl, osmesa"),
    ("geometry=no_such_stage", "geometry=no_such_stage: no such option; available for geometry: none"),
    ("brdf.num_basis=0", "brdf.num_basis=0 is out of range; it must be between 1 and 64"),
    ("brdf.fresnel=fixed", "brdf.fresnel='fixed' is not allowed; choose one of: constant, schlick"),
    ("dtype=float16", "dtype='float16' is not allowed; choose one of: float32, float64"),
    ("foo=1", "unknown config key 'foo'; allowed keys there: capture, output"),
    ("+bar=1", "unknown config key 'bar'"),
])
def test_bad_config_fails_before_work_without_traceback(tmp_path, synthetic_capture, override, expected, capsys):
    out = tmp_path / "out"
    code = main(["run", f"capture={synthetic_capture}", f"output={out}", override])
    error = capsys.readouterr().err
    assert code == 2
    assert expected in error, error
    assert "Traceback" not in error
    assert not out.exists()  # nothing was started


def test_missing_capture_and_required_keys(tmp_path, capsys):
    assert main(["run", f"output={tmp_path}"]) == 2
    assert "capture=DIR is required" in capsys.readouterr().err
    assert main(["run", f"capture={tmp_path / 'nope'}", f"output={tmp_path}"]) == 2
    assert "no such directory" in capsys.readouterr().err


def test_other_commands_refuse_unknown_keys(capsys):
    assert main(["render", "result=a", "cameras=b", "out=c", "colour=1"]) == 2
    assert "unknown key 'colour' for `svflash render`; allowed keys: result, cameras, out" in capsys.readouterr().err
    assert main(["synth"]) == 2
    assert "needs out=..." in capsys.readouterr().err


def test_run_writes_outputs(tmp_path, synthetic_capture):
    out = tmp_path / "out"
    result = run_cli("run", f"capture={synthetic_capture}", f"output={out}", "progress=false",
                     "pipeline.max_iterations=1")
    assert result.returncode == 0, result.stderr[-3000:]
    for name in ("mesh.ply", "metrics.json", "config.yaml"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    first = metrics["iterations"][0]
    assert "observe" in first["seconds"] and first["stages"]["observe"]["observations"] > 1000
    assert len(metrics["photos"]["test"]) == 1 and len(metrics["photos"]["train"]) == 9
    assert "capture:" in (out / "config.yaml").read_text()


def test_user_error_during_run_is_one_line(tmp_path, synthetic_capture):
    out = tmp_path / "out"
    result = run_cli("run", f"capture={synthetic_capture}", f"output={out}", "init.path=missing.ply")
    assert result.returncode == 2
    assert "init.path=missing.ply: mesh file not found" in result.stderr + result.stdout
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_multirun_sweep(tmp_path, synthetic_capture, launcher):
    out = tmp_path / "sweep"
    result = run_cli("run", "-m", f"capture={synthetic_capture}", f"output={out}", "progress=false",
                     "brdf.num_basis=1,2", "pipeline.max_iterations=1", f"hydra/launcher={launcher}")
    assert result.returncode == 0, result.stderr[-3000:]
    jobs = sorted(p for p in out.iterdir() if p.is_dir() and (p / "metrics.json").is_file())
    assert len(jobs) == 2, list(out.iterdir())
    import yaml
    counts = sorted(yaml.safe_load((job / "config.yaml").read_text())["brdf"]["num_basis"] for job in jobs)
    assert counts == [1, 2]
    for job in jobs:
        basis = json.loads((job / "basis.json").read_text())
        lobes = yaml.safe_load((job / "config.yaml").read_text())["brdf"]["num_basis"]
        assert basis["num_basis"] == lobes + basis.get("diffuse_bases", 0)   # free_diffuse: + 3 albedo bases
