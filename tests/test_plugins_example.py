"""The example third-party plugin, registered as its own distribution and chosen by config."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "plugins" / "svflash_example"


def register_example(root: Path) -> dict:
    """The example plugin as a distribution on PYTHONPATH (see conftest)."""
    from support import register_plugin_distribution

    return register_plugin_distribution(EXAMPLE, root)


def test_example_plugin_is_listed_and_used_by_config(tmp_path, synthetic_capture):
    env = register_example(tmp_path / "site")
    listing = subprocess.run([sys.executable, "-m", "svflash.cli", "plugins", f"json={tmp_path / 'p.json'}"],
                             capture_output=True, text=True, env=env, timeout=120)
    assert listing.returncode == 0, listing.stderr
    stages = json.loads((tmp_path / "p.json").read_text())["stages"]
    example = [s for s in stages if (s["kind"], s["name"]) == ("normals", "smooth")]
    assert example and example[0]["distribution"] == "svflash-example"
    assert "one-ring" in example[0]["summary"]

    out = tmp_path / "run"
    run = subprocess.run([sys.executable, "-m", "svflash.cli", "run", f"capture={synthetic_capture}",
                          f"output={out}", "normals=smooth", "normals.iterations=3", "progress=false",
                          "pipeline.max_iterations=1"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    normals_stage = metrics["iterations"][0]["stages"]["normals"]
    assert normals_stage["name"] == "smooth" and normals_stage["smoothing_iterations"] == 3
    from svflash.io.result import load_mesh
    mesh = load_mesh(out / "mesh.ply")
    assert "normals" in mesh  # the plugin's shading normals were written


def test_example_plugin_passes_the_conformance_suite():
    sys.path.insert(0, str(EXAMPLE))
    try:
        from svflash_example import SmoothNormals

        from svflash.testing import check_stage
        assert set(check_stage(SmoothNormals).values()) == {"passed"}
    finally:
        sys.path.remove(str(EXAMPLE))
