"""Summaries of a sweep (``svflash run -m ... key=a,b,c``): one row per job, a plot per swept key.

A sweep directory (Hydra multirun) holds one folder per job, ``<n>_<overrides>/``, each with
``.hydra/overrides.yaml`` (the job's command-line overrides) and, once it finished, our
``metrics.json``. A job folder without ``metrics.json`` (or with an unreadable one) is listed
with its status instead of stopping the summary.

    jobs = read_sweep(Path("outputs/sweep"))
    key = choose_key(jobs, "")                 # the one override that varies
    columns, rows = sweep_table(jobs)          # machine keys (CSV, JSON)
    labels = column_labels(columns, rows)      # the same with units (HTML, markdown)
"""
from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from svflash.report.run_report import ReportError, final_record

__all__ = ["Job", "METRIC_COLUMNS", "read_job", "final_metrics", "read_sweep", "run_summary", "varying_keys",
           "choose_key", "is_numeric", "sweep_table", "column_labels", "table_csv", "table_markdown", "plot_series",
           "build_sweep_report"]

HIDDEN_KEYS = ("capture", "output", "json")  # the same for every job (Hydra leaves them out of job names too)
METRIC_COLUMNS = ("best_iteration", "train_rmse", "test_rmse", "test_psnr_db", "hausdorff_mean", "hausdorff_max",
                  "normal_angle_deg", "seconds_total")


@dataclass
class Job:
    """One job of a sweep: its folder, Hydra job number, overrides (key -> value text),
    ``status`` ("ok" or why it has no metrics) and its final metrics (``METRIC_COLUMNS``)."""
    directory: Path
    number: Optional[int]
    overrides: Dict[str, str]
    status: str
    metrics: Dict[str, Optional[float]] = field(default_factory=dict)


def _parse_overrides(lines: Sequence[str]) -> Dict[str, str]:
    overrides = {}
    for line in lines:
        key, _, value = str(line).partition("=")
        key = key.lstrip("+~")
        if key and not key.startswith("hydra") and key not in HIDDEN_KEYS:
            overrides[key] = value
    return overrides


def _last_error(log_file: Path) -> str:
    if not log_file.is_file():
        return ""
    errors = [line for line in log_file.read_text(errors="replace").splitlines() if "[ERROR]" in line]
    return errors[-1].split("] - ", 1)[-1].strip() if errors else ""


def read_job(directory: Path) -> Job:
    """A job folder's overrides, status and final metrics (the kept iteration's record)."""
    import yaml

    match = re.match(r"(\d+)_", directory.name)
    number = int(match.group(1)) if match else (int(directory.name) if directory.name.isdigit() else None)
    overrides = _parse_overrides(yaml.safe_load((directory / ".hydra" / "overrides.yaml").read_text()) or [])
    metrics_file = directory / "metrics.json"
    if not metrics_file.is_file():
        error = _last_error(directory / "svflash.log")
        return Job(directory, number, overrides, f"failed: {error}" if error else "failed (no metrics.json)")
    try:
        metrics = json.loads(metrics_file.read_text())
    except json.JSONDecodeError as problem:
        return Job(directory, number, overrides, f"failed (unreadable metrics.json: {problem})")
    return Job(directory, number, overrides, "ok", final_metrics(metrics))


def final_metrics(metrics: dict) -> Dict[str, Optional[float]]:
    """``METRIC_COLUMNS`` of a run's ``metrics.json``: the kept iteration's record, its number
    and the run's total seconds."""
    record = final_record(metrics)
    values = {key: record.get(key) for key in METRIC_COLUMNS}
    values["best_iteration"] = metrics.get("best_iteration")
    values["seconds_total"] = metrics.get("seconds_total")
    return values


def read_sweep(sweep_dir: Path) -> List[Job]:
    """Every job folder (one with ``.hydra/overrides.yaml``) under ``sweep_dir``, in job-number order."""
    if not sweep_dir.is_dir():
        raise ReportError(f"{sweep_dir}: no such directory; pass the output= directory of `svflash run -m ...`")
    folders = [p for p in sweep_dir.iterdir() if (p / ".hydra" / "overrides.yaml").is_file()]
    if not folders:
        raise ReportError(f"{sweep_dir}: holds no sweep jobs (folders with .hydra/overrides.yaml); pass the "
                          "output= directory of `svflash run -m ...`")
    jobs = [read_job(folder) for folder in folders]
    return sorted(jobs, key=lambda job: (job.number is None, job.number or 0, job.directory.name))


def override_keys(jobs: Sequence[Job]) -> List[str]:
    """Every override key of the jobs, in first-seen order."""
    return list(dict.fromkeys(key for job in jobs for key in job.overrides))


def varying_keys(jobs: Sequence[Job]) -> List[str]:
    """Override keys whose value differs between jobs (missing counts as a value), in first-seen order."""
    return [key for key in override_keys(jobs) if len({job.overrides.get(key) for job in jobs}) > 1]


def choose_key(jobs: Sequence[Job], key: str, varying: Optional[Sequence[str]] = None) -> str:
    """``key`` if some job overrides it, else (``key`` empty) the first override that varies
    (``varying``: ``varying_keys(jobs)`` when already known)."""
    keys = override_keys(jobs)
    if key:
        if key not in keys:
            raise ReportError(f"key={key}: no job of the sweep overrides it; the overrides are "
                              f"{', '.join(keys) or 'none'}")
        return key
    varying = varying_keys(jobs) if varying is None else varying
    if not varying:
        raise ReportError("no override varies between the jobs of this sweep; pass key=NAME "
                          f"(one of: {', '.join(keys) or 'none'})")
    return varying[0]


def is_numeric(values: Sequence[Optional[str]]) -> bool:
    """True when every present value parses as a number."""
    present = [v for v in values if v is not None]
    try:
        [float(v) for v in present]
    except ValueError:
        return False
    return bool(present)


def sweep_table(jobs: Sequence[Job], varying: Optional[Sequence[str]] = None) -> Tuple[List[str], List[list]]:
    """Columns (job, status, override keys with the varying ones first, metrics) and one row per job."""
    varying = list(varying_keys(jobs) if varying is None else varying)
    keys = varying + [k for k in override_keys(jobs) if k not in varying]
    columns = ["job", "status"] + keys + list(METRIC_COLUMNS)
    rows = [[job.directory.name if job.number is None else job.number, job.status]
            + [job.overrides.get(k) for k in keys] + [job.metrics.get(m) for m in METRIC_COLUMNS] for job in jobs]
    return columns, rows


def column_labels(columns: Sequence[str], rows: Sequence[Sequence]) -> List[str]:
    """``sweep_table``'s columns as a person reads them: metrics and numeric overrides with
    their units (``svflash.report.units``; distances in scene units: a sweep may span
    captures), the job number, and text columns (status, option overrides) as they are."""
    from svflash.report.units import NUMBER, key_label, metric_label, with_unit

    labels = []
    for index, column in enumerate(columns):
        if column == "job":
            labels.append(with_unit("job", NUMBER))
        elif column in METRIC_COLUMNS:
            labels.append(metric_label(column))
        elif column == "status":
            labels.append(column)
        else:
            labels.append(key_label(column, is_numeric([None if row[index] is None else str(row[index])
                                                        for row in rows])))
    return labels


def _text(value) -> str:
    if value is None:
        return ""
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def table_csv(columns: Sequence[str], rows: Sequence[Sequence]) -> str:
    """The table as CSV (floats in full precision, missing values empty)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([["" if v is None else repr(v) if isinstance(v, float) else v for v in row] for row in rows])
    return buffer.getvalue()


def table_markdown(columns: Sequence[str], rows: Sequence[Sequence]) -> str:
    """The table as GitHub markdown (floats to 6 significant digits)."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_text(v).replace("|", "\\|") for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def plot_series(jobs: Sequence[Job], key: str,
                varying: Optional[Sequence[str]] = None) -> Dict[str, List[Tuple[str, Optional[float]]]]:
    """Test RMSE against ``key``: one series per combination of the other varying keys
    (``{"test RMSE": [(value of key, rmse), ...]}`` when only ``key`` varies); failed jobs left out."""
    others = [k for k in (varying_keys(jobs) if varying is None else varying) if k != key]
    series: Dict[str, List[Tuple[str, Optional[float]]]] = {}
    for job in jobs:
        if job.status != "ok" or key not in job.overrides:
            continue
        name = ", ".join(f"{k}={job.overrides.get(k)}" for k in others) or "test RMSE"
        series.setdefault(name, []).append((job.overrides[key], job.metrics.get("test_rmse")))
    return series


def build_sweep_report(sweep_dir: str | Path, key: str = "") -> dict:
    """Everything ``svflash sweep-report`` writes: ``columns`` (machine keys, the CSV's and
    the JSON's), ``labels`` (the columns with units, the markdown's and the page's), ``rows``,
    ``key``, ``numeric``, ``csv``, ``markdown``, ``png`` (bytes) and ``html`` (a self-contained page)."""
    from svflash.report.figures import figure_png, sweep_figure
    from svflash.report.html import Section, html_page, image_tag, paragraph, table_html

    sweep_dir = Path(sweep_dir)
    jobs = read_sweep(sweep_dir)
    varying = varying_keys(jobs)
    key = choose_key(jobs, key, varying)
    columns, rows = sweep_table(jobs, varying)
    numeric = is_numeric([job.overrides.get(key) for job in jobs])
    png = figure_png(sweep_figure(plot_series(jobs, key, varying), key, numeric))
    failed = [job for job in jobs if job.status != "ok"]
    notes = paragraph("without metrics: " + "; ".join(f"{job.directory.name}: {job.status}" for job in failed)) \
        if failed else ""
    labels = column_labels(columns, rows)
    sections = [Section("table", "Jobs", table_html(labels, rows, "jobs") + notes),
                Section("plot", f"Test RMSE against {key}", image_tag(png, f"test RMSE against {key}"))]
    summary = f"{len(jobs)} jobs ({len(failed)} without metrics) in {sweep_dir}; swept: " + \
        (", ".join(varying) or "nothing")
    return {"jobs": jobs, "columns": columns, "labels": labels, "rows": rows, "key": key, "numeric": numeric,
            "csv": table_csv(columns, rows), "markdown": table_markdown(labels, rows), "png": png,
            "html": html_page(f"svflash sweep: {sweep_dir.name}", sections, summary)}


def run_summary(output: Path, multirun: bool) -> dict:
    """What ``svflash run json=FILE`` writes: the output folder and the kept iteration's metrics
    (``svflash.report.sweep.final_metrics``) of a single run, or each job's of a sweep."""
    import json

    if multirun:
        return {"output": str(output.resolve()), "jobs": [
            {"directory": str(job.directory.resolve()), "overrides": job.overrides, "status": job.status,
             **job.metrics} for job in read_sweep(output)]}
    metrics = json.loads((output / "metrics.json").read_text())
    return {"output": str(output.resolve()), "capture": metrics.get("capture"), "stopped": metrics.get("stopped"),
            **final_metrics(metrics)}
