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


def _posed_copy(synthetic_capture, target, leave_out=("mesh.ply", "mesh.obj", "masks")):
    """``target``: links to the capture's entries except ``leave_out``."""
    target.mkdir()
    for item in synthetic_capture.iterdir():
        if item.name not in leave_out:
            (target / item.name).symlink_to(item)
    return target


def _mask_iou(made_dir, true_dir):
    import numpy as np

    from svflash.io.images import read_mask

    scores = []
    for true_file in sorted(true_dir.glob("*.png")):
        made, true = read_mask(made_dir / true_file.name), read_mask(true_file)
        scores.append(np.logical_and(made, true).sum() / np.logical_or(made, true).sum())
    assert scores, f"no masks in {true_dir}"
    return float(np.mean(scores))


def test_capture_without_masks_gets_masks_made_first(synthetic_capture, tmp_path):
    """No masks/ and no mesh: init=auto makes the masks (svflash masks) into output/masks, reads
    the capture through links, writes nothing into the capture, and says so in metrics.json."""
    from svflash.cli import main

    capture = _posed_copy(synthetic_capture, tmp_path / "nomasks")
    before = sorted(p.name for p in capture.iterdir())
    output = tmp_path / "out"
    args = ["run", f"capture={capture}", f"output={output}", "pipeline.max_iterations=1", "progress=false",
            "init.resolution=48", "init.target_vertices=2000"]
    assert main(args) == 0
    assert sorted(p.name for p in capture.iterdir()) == before          # the user's folder is untouched
    metrics = json.loads((output / "metrics.json").read_text())
    assert metrics["init"]["init_choice"] == "visual_hull" and metrics["init"]["auto_masks_photos"] == 10
    assert metrics["init"]["auto_masks"] == str((output / "masks").resolve())
    assert metrics["init"]["auto_masks_flagged"] == 0
    assert _mask_iou(output / "masks", synthetic_capture / "masks") > 0.95   # measured 0.99 on this capture
    assert metrics["init"]["vertices"] > 1000
    from svflash.report.run_report import resolve_capture_dir  # the report scores inside the same masks

    assert resolve_capture_dir(output, {"capture": str(capture)}) == output / "masked_capture"
    # a second run over the same output reuses the masks it made (same files, same bytes)
    stamp = {p.name: p.stat().st_mtime_ns for p in (output / "masks").iterdir()}
    assert main(args + ["pipeline.resume=false"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (output / "masks").iterdir()} == stamp


def test_make_masks_false_leaves_the_capture_as_it_is(synthetic_capture, tmp_path):
    from svflash.cli import main

    capture = _posed_copy(synthetic_capture, tmp_path / "nomasks")
    output = tmp_path / "out"
    code = main(["run", f"capture={capture}", f"output={output}", "pipeline.max_iterations=1", "progress=false",
                 "init.resolution=48", "init.make_masks=false"])
    assert code != 0                  # the hull refuses all-object masks (init=visual_hull's one line)
    assert not (output / "masks").exists()


def test_capture_with_a_mesh_makes_no_masks(synthetic_capture, tmp_path):
    from svflash.cli import main

    capture = _posed_copy(synthetic_capture, tmp_path / "meshonly", leave_out=("masks",))
    output = tmp_path / "out"
    assert main(["run", f"capture={capture}", f"output={output}", "pipeline.max_iterations=1",
                 "progress=false"]) == 0
    metrics = json.loads((output / "metrics.json").read_text())
    assert metrics["init"]["init_choice"] == "mesh" and "auto_masks" not in metrics["init"]
    assert not (output / "masks").exists()


def test_check_says_masks_will_be_made(synthetic_capture, tmp_path):
    from svflash.check import CheckOptions, check_capture

    capture = _posed_copy(synthetic_capture, tmp_path / "nomasks")
    report, _ = check_capture(CheckOptions(capture=str(capture)))
    assert [w for w in report["warnings"] if "masks: none" in w and "svflash masks" in w]
    with_masks, _ = check_capture(CheckOptions(capture=str(synthetic_capture), out=str(tmp_path / "check")))
    assert not [w for w in with_masks["warnings"] if "masks: none" in w]
