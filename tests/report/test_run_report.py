"""`svflash report`: the page's sections, images, re-rendered errors (against the run's own
metrics), a headless Chromium screenshot, and the errors for unfinished result directories."""
from __future__ import annotations

import base64
import json
import math
import shutil
import subprocess
from pathlib import Path

import pytest
from report_helpers import PageParser, decode_png

from svflash.cli import main
from svflash.report.run_report import SECTION_IDS, final_record

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def report(finished_run, tmp_path_factory):
    """The page (views=20: every photo) and, as ``parser.figures``, what each of its figures
    would leave a reader without (``figure_problems``), checked as figure_png encoded it."""
    from svflash.report import figures

    out = tmp_path_factory.mktemp("page") / "report.html"
    checked = []
    encode = figures.figure_png

    def checking(figure, dpi=figures.DPI):
        checked.append(figure_problems(figure, dpi))
        return encode(figure, dpi)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(figures, "figure_png", checking)
        assert main(["report", f"result={finished_run}", f"out={out}", "views=20"]) == 0
    parser = PageParser()
    parser.feed(out.read_text())
    parser.figures = checked
    return out, parser


def figure_problems(figure, dpi: float) -> list:
    """Axes without a label or unit, text under 10 pt on the page, legends over bars."""
    from report_helpers import axis_problems, legend_overlaps, small_texts

    from svflash.report.html import PAGE_WIDTH_PX

    small = [f"text {text!r} at {size:.1f} pt" for text, size in small_texts(figure, dpi, PAGE_WIDTH_PX)]
    return axis_problems(figure) + small + legend_overlaps(figure)


def test_page_has_every_section_with_decodable_non_constant_images(report):
    _, page = report
    assert list(page.sections) == list(SECTION_IDS)
    assert page.external == []  # self-contained: nothing to fetch
    for section in ("views", "curves", "basis", "weights", "timings"):
        assert page.sections[section], f"section {section} has no image"
        for source in page.sections[section]:
            assert source.startswith("data:image/png;base64,")
            pixels = decode_png(base64.b64decode(source.split(",", 1)[1]))
            assert pixels.std() > 5, f"a constant image in {section}"


def test_views_use_the_runs_split_and_reproduce_its_rmse(report, finished_run):
    """The page re-renders every photo (views=20 > K); pooled per-view RMSE must equal the
    pipeline's train/test RMSE in metrics.json, and the split must be the run's."""
    _, page = report
    metrics = json.loads((finished_run / "metrics.json").read_text())
    assert metrics["final"]["cover_moved"] > 0          # the written mesh is not the last iteration's
    rows = page.tables["view-errors"][1:]
    for split in ("train", "test"):
        chosen = [r for r in rows if r[1] == split]
        assert sorted(r[0] for r in chosen) == sorted(metrics["photos"][split])
        squared = sum(float(r[2]) ** 2 * int(r[3]) for r in chosen)
        pooled = math.sqrt(squared / sum(int(r[3]) for r in chosen))
        # the result as written: after the geometry stage's finish (metrics["final"]), as the report's summary says
        assert pooled == pytest.approx(final_record(metrics)[f"{split}_rmse"], rel=2e-4)


def test_timings_table_matches_metrics(report, finished_run):
    _, page = report
    metrics = json.loads((finished_run / "metrics.json").read_text())
    header, *rows = page.tables["timings-table"]
    assert header[1:] == [f"{name} (s)" for name in ["init", *metrics["iterations"][0]["seconds"], "total"]]
    iteration = dict(zip([name.removesuffix(" (s)") for name in header], rows[1]))
    for stage, seconds in metrics["iterations"][0]["seconds"].items():
        assert float(iteration[stage]) == pytest.approx(seconds, rel=1e-5)
    assert float(iteration["total"]) == pytest.approx(sum(metrics["iterations"][0]["seconds"].values()), rel=1e-5)


def test_headless_chromium_renders_a_non_blank_page(report, tmp_path):
    out, _ = report
    assert CHROMIUM.is_file(), "chromium is missing: run `bash .ci/install.sh` (it installs the apt package)"
    shot = tmp_path / "shot.png"
    command = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1200,2000",
               out.resolve().as_uri()]
    subprocess.run(command, capture_output=True, timeout=120)
    assert shot.is_file(), "chromium wrote no screenshot"
    pixels = decode_png(shot.read_bytes()).astype(float)
    assert pixels.shape[:2] == (2000, 1200)
    assert pixels.std() > 20
    assert (pixels.mean(-1) < 128).mean() > 0.02  # dark photos / text cover part of the page


@pytest.mark.parametrize("missing", ["basis.json", "metrics.json", "config.yaml", "mesh.ply"])
def test_unfinished_result_fails_naming_the_file(finished_run, tmp_path, missing, capsys):
    copy = tmp_path / "partial"
    shutil.copytree(finished_run, copy, ignore=shutil.ignore_patterns("checkpoints"))
    (copy / missing).unlink()
    assert main(["report", f"result={copy}"]) == 2
    error = capsys.readouterr().err
    assert missing in error and "finished `svflash run`" in error and "Traceback" not in error
    assert not (copy / "report.html").exists()


def test_missing_capture_names_config_and_the_fix(finished_run, tmp_path, capsys):
    assert main(["report", f"result={finished_run}", f"capture={tmp_path / 'nowhere'}"]) == 2
    error = capsys.readouterr().err
    assert "nowhere" in error and "capture=DIR" in error
    assert main(["report", f"result={finished_run}", "views=-1"]) == 2
    assert "views" in capsys.readouterr().err


def test_every_figure_has_units_readable_text_and_a_legend_over_no_bar(report):
    _, page = report
    assert len(page.figures) == sum(len(page.sections[s]) for s in ("views", "curves", "basis", "weights",
                                                                    "timings"))
    assert page.figures and all(problems == [] for problems in page.figures), page.figures


def test_every_numeric_table_column_has_its_unit(report, finished_run):
    from report_helpers import UNIT, is_number, unitless_columns

    _, page = report
    metrics = json.loads((finished_run / "metrics.json").read_text())
    assert set(page.tables) == {"summary-table", "view-errors", "iterations", "basis-table", "timings-table"}
    for table, rows in page.tables.items():
        if table != "summary-table":
            assert unitless_columns(rows) == [], table
    facts = dict(page.tables["summary-table"][1:])
    numeric = [label for label, value in facts.items() if is_number(value)]
    assert {"test RMSE (linear radiance)", "test PSNR (dB)", "run time (s)"} <= set(numeric)
    assert all(UNIT.search(label) for label in numeric), numeric
    assert facts["scene units"] == "m"  # svflash synth's capture.yaml: metres, so distances are shown in mm
    header, first = page.tables["iterations"][:2]
    shown = float(dict(zip(header, first))["Hausdorff mean (mm)"])
    assert shown == pytest.approx(1000 * metrics["iterations"][0]["hausdorff_mean"], rel=1e-5)


def test_report_from_another_folder_finds_a_capture_given_relative(synthetic_capture, tmp_path, monkeypatch):
    """`svflash run` stores capture= and output= absolute: a report made from elsewhere finds the
    capture without capture=, and the same run typed with relative or absolute paths resumes."""
    import os
    import sys

    import yaml
    from support import FINISHED_RUN_OVERRIDES

    out = tmp_path / "run"
    relative = [f"capture={synthetic_capture.name}", f"output={os.path.relpath(out, synthetic_capture.parent)}",
                f"json={os.path.relpath(tmp_path / 'run.json', synthetic_capture.parent)}", *FINISHED_RUN_OVERRIDES]

    def run(arguments, folder):
        return subprocess.run([sys.executable, "-m", "svflash.cli", "run", *arguments], cwd=folder,
                              capture_output=True, text=True, timeout=600)

    done = run(relative, synthetic_capture.parent)
    assert done.returncode == 0, done.stderr[-2000:]
    config = yaml.safe_load((out / "config.yaml").read_text())
    for key in ("capture", "output", "json"):
        assert Path(config[key]).is_absolute(), (key, config[key])
    assert Path(config["capture"]).samefile(synthetic_capture) and Path(config["output"]).samefile(out)
    summary = json.loads((tmp_path / "run.json").read_text())  # run's json=: where it wrote and what it kept
    assert Path(summary["output"]).samefile(out) and summary["best_iteration"] == 1 and summary["test_rmse"] > 0
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert main(["report", f"result={out}", "views=1", "progress=false", "json=report.json"]) == 0
    written = json.loads((elsewhere / "report.json").read_text())
    assert Path(written["capture"]).samefile(synthetic_capture) and Path(written["out"]).samefile(out / "report.html")
    absolute = [f"capture={synthetic_capture}", f"output={out}", *FINISHED_RUN_OVERRIDES]
    for arguments, folder in ((relative, synthetic_capture.parent), (absolute, elsewhere)):
        again = run(arguments, folder)  # the fingerprint leaves the paths out: the finished run is found
        assert again.returncode == 0 and "already holds the finished result" in again.stderr, again.stderr[-2000:]
