"""`svflash sweep-report` on fake Hydra multirun directories: the table equals the metrics
files, failed jobs are listed, numeric and categorical keys, key choice and its errors."""
from __future__ import annotations

import base64
import csv
import json
from pathlib import Path

import pytest
import yaml
from report_helpers import decode_png

from svflash.cli import main
from svflash.report.sweep import build_sweep_report, plot_series, read_sweep


def write_job(sweep: Path, number: int, overrides: dict, test_rmse=None, log_error: str = "") -> Path:
    """A job folder like Hydra's: .hydra/overrides.yaml (+ capture/output), and metrics.json
    with three iterations of which the second is kept (``best_iteration`` 2)."""
    name = f"{number}_" + ",".join(f"{k}={v}" for k, v in overrides.items())
    job = sweep / name
    (job / ".hydra").mkdir(parents=True)
    lines = ["capture=/data/capture", f"output={sweep}"] + [f"{k}={v}" for k, v in overrides.items()]
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(lines))
    if test_rmse is not None:
        iterations = [{"iteration": i, "train_rmse": test_rmse * 0.9 + i * 1e-4, "test_rmse": test_rmse + shift,
                       "test_psnr_db": 30.0 - i - number, "hausdorff_mean": 1e-3 * i, "hausdorff_max": 2e-3 * i,
                       "normal_angle_deg": 1.0 + number, "seconds": {"observe": 1.0}}
                      for i, shift in ((1, 0.01), (2, 0.0), (3, 0.005))]
        metrics = {"iterations": iterations, "best_iteration": 2, "seconds_total": 10.0 + number,
                   "stopped": {"reason": "test RMSE rose", "iteration": 3, "best_iteration": 2}}
        (job / "metrics.json").write_text(json.dumps(metrics))
    if log_error:
        (job / "svflash.log").write_text(f"[2026-12-13 07:00:00,000][svflash][INFO] - capture ...\n"
                                         f"[2026-12-13 07:00:01,000][svflash][ERROR] - {log_error}\n")
    return job


@pytest.fixture
def numeric_sweep(tmp_path):
    sweep = tmp_path / "sweep"
    values = {1: 0.05, 3: 0.02, 13: 0.03}
    for number, (count, rmse) in enumerate(values.items()):
        write_job(sweep, number, {"brdf.num_basis": count, "progress": "False"}, rmse)
    write_job(sweep, 3, {"brdf.num_basis": 5, "progress": "False"}, None, log_error="capture=/x: boom")
    write_job(sweep, 4, {"brdf.num_basis": 7, "progress": "False"}, None)
    (sweep / "not_a_job").mkdir()
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    return sweep


def kept(job: Path) -> dict:
    metrics = json.loads((job / "metrics.json").read_text())
    return next(r for r in metrics["iterations"] if r["iteration"] == metrics["best_iteration"]) | {
        "seconds_total": metrics["seconds_total"], "best_iteration": metrics["best_iteration"]}


def test_table_equals_the_metrics_files_and_lists_failed_jobs(numeric_sweep, capsys):
    assert main(["sweep-report", str(numeric_sweep)]) == 0
    printed = capsys.readouterr().out
    assert "5 jobs (2 without metrics)" in printed and "numeric axis" in printed
    with open(numeric_sweep / "sweep.csv") as file:
        rows = {row["job"]: row for row in csv.DictReader(file)}
    assert list(rows) == ["0", "1", "2", "3", "4"]
    assert "capture" not in next(iter(rows.values())) and "output" not in next(iter(rows.values()))
    for job in sorted(p for p in numeric_sweep.iterdir() if (p / "metrics.json").is_file()):
        row = rows[job.name.split("_")[0]]
        assert row["status"] == "ok"
        assert row["brdf.num_basis"] == yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text())[2] \
            .split("=")[1]
        for key, value in kept(job).items():
            if key in row:
                assert float(row[key]) == value, key
    assert rows["3"]["status"] == "failed: capture=/x: boom" and rows["3"]["test_rmse"] == ""
    assert rows["4"]["status"] == "failed (no metrics.json)"
    markdown = (numeric_sweep / "sweep.md").read_text().splitlines()
    assert len(markdown) == 2 + 5 and "| 0.02 |" in markdown[3]
    pixels = decode_png((numeric_sweep / "sweep.png").read_bytes())
    assert pixels.std() > 5
    page = (numeric_sweep / "sweep.html").read_text()
    assert page.count("<tr>") == 6 and 'id="plot"' in page
    embedded = page.split('src="data:image/png;base64,')[1].split('"')[0]
    assert base64.b64decode(embedded) == (numeric_sweep / "sweep.png").read_bytes()


def test_plotted_points_are_the_jobs_test_rmse_on_a_numeric_axis(numeric_sweep):
    report = build_sweep_report(numeric_sweep)
    assert report["key"] == "brdf.num_basis" and report["numeric"]
    assert plot_series(report["jobs"], report["key"]) == {"test RMSE": [("1", 0.05), ("3", 0.02), ("13", 0.03)]}


def test_categorical_key_two_varying_keys_and_the_key_option(tmp_path, capsys):
    sweep = tmp_path / "grid"
    number = 0
    for fresnel in ("constant", "schlick"):
        for count in (2, 4):
            write_job(sweep, number, {"brdf.fresnel": fresnel, "brdf.num_basis": count}, 0.01 * (number + 1))
            number += 1
    out = tmp_path / "out"
    assert main(["sweep-report", f"dir={sweep}", f"out={out}", "key=brdf.fresnel"]) == 0
    assert "categorical axis" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} == {"sweep.csv", "sweep.md", "sweep.png", "sweep.html"}
    jobs = read_sweep(sweep)
    assert plot_series(jobs, "brdf.fresnel") == {
        "brdf.num_basis=2": [("constant", 0.01), ("schlick", 0.03)],
        "brdf.num_basis=4": [("constant", 0.02), ("schlick", 0.04)]}
    assert build_sweep_report(sweep)["key"] == "brdf.fresnel"  # the first varying key by default
    assert main(["sweep-report", str(sweep), "key=brdf.ior"]) == 2
    error = capsys.readouterr().err
    assert "key=brdf.ior" in error and "brdf.fresnel, brdf.num_basis" in error


def test_not_a_sweep_and_nothing_varying_fail_with_the_fix(tmp_path, capsys):
    assert main(["sweep-report", str(tmp_path / "missing")]) == 2
    assert "svflash run -m" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["sweep-report", f"dir={tmp_path / 'empty'}"]) == 2
    assert ".hydra/overrides.yaml" in capsys.readouterr().err
    write_job(tmp_path / "one", 0, {"brdf.num_basis": 3}, 0.01)
    assert main(["sweep-report", str(tmp_path / "one")]) == 2
    assert "pass key=NAME" in capsys.readouterr().err
    assert main(["sweep-report", str(tmp_path / "one"), "key=brdf.num_basis"]) == 0


def test_page_and_markdown_columns_carry_units_the_csv_keeps_its_keys(numeric_sweep, tmp_path):
    from report_helpers import PageParser, axis_problems, unitless_columns

    from svflash.report.figures import sweep_figure

    summary = tmp_path / "sweep.json"
    assert main(["sweep-report", str(numeric_sweep), f"json={summary}", "progress=false"]) == 0
    page = PageParser()
    page.feed((numeric_sweep / "sweep.html").read_text())
    header = page.tables["jobs"][0]
    assert unitless_columns(page.tables["jobs"]) == []
    assert {"job (number)", "brdf.num_basis (count)", "test RMSE (linear radiance)", "test PSNR (dB)",
            "Hausdorff mean (scene units)", "normal angle (degrees)", "run time (s)"} <= set(header)
    assert (numeric_sweep / "sweep.md").read_text().splitlines()[0] == "| " + " | ".join(header) + " |"
    with open(numeric_sweep / "sweep.csv") as file:
        assert next(csv.reader(file)) == json.loads(summary.read_text())["columns"]  # machine keys
    report = build_sweep_report(numeric_sweep)
    figure = sweep_figure({"test RMSE": [("1", 0.05), ("3", 0.02)]}, report["key"], report["numeric"])
    assert axis_problems(figure) == [] and figure.axes[0].get_xlabel() == "brdf.num_basis (count)"
