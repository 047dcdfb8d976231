"""init=auto chooses the start from what the capture holds."""
from __future__ import annotations

import json

import pytest

from svflash_plugins.init_auto import choose_init


@pytest.mark.parametrize("files, sfm_ran, expected", [
    (["mesh.ply"], False, "mesh"), (["mesh.obj"], True, "mesh"), ([], True, "colmap"), ([], False, "visual_hull")])
def test_choice(tmp_path, files, sfm_ran, expected):
    for name in files:
        (tmp_path / name).write_text("")
    assert choose_init(tmp_path, sfm_ran) == expected


def test_default_run_uses_the_captures_mesh(synthetic_capture, tmp_path):
    from svflash.cli import main

    output = tmp_path / "out"
    assert main(["run", f"capture={synthetic_capture}", f"output={output}", "pipeline.max_iterations=1",
                 "progress=false"]) == 0
    metrics = json.loads((output / "metrics.json").read_text())
    assert metrics["init"]["init_choice"] == "mesh"


def test_posed_capture_without_mesh_uses_the_visual_hull(synthetic_capture, tmp_path):
    from svflash.cli import main

    capture = tmp_path / "posed"
    capture.mkdir()
    for item in synthetic_capture.iterdir():
        if item.name not in ("mesh.ply", "mesh.obj"):
            (capture / item.name).symlink_to(item)
    output = tmp_path / "out"
    assert main(["run", f"capture={capture}", f"output={output}", "pipeline.max_iterations=1", "progress=false",
                 "init.resolution=48", "init.target_vertices=2000", "init.mask_subpixel=0.5"]) == 0
    metrics = json.loads((output / "metrics.json").read_text())
    assert metrics["init"]["init_choice"] == "visual_hull" and metrics["init"]["vertices"] > 1000
    assert metrics["init"]["mask_subpixel"] == 0.5      # init=auto passes the hull's key on
