"""``svflash report`` and ``svflash sweep-report``.

    svflash report result=DIR [out=FILE] [capture=DIR] [views=3] [device=cpu]
    svflash sweep-report DIR [out=DIR] [key=brdf.num_basis]      (or dir=DIR)

Both take the common ``progress=true|false`` and ``json=FILE`` (a summary of what was written).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List

from svflash.config import CommandOptions, output_path, parse_options, value_range
from svflash.io.outputs import write_bytes_atomic, write_json_summary, write_text_atomic

__all__ = ["ReportOptions", "SweepReportOptions", "command_report", "command_sweep_report"]


@dataclass
class ReportOptions(CommandOptions):
    result: str = "???"
    out: str = output_path("file")  # default: RESULT/report.html
    capture: str = ""      # default: config.yaml's capture (or RESULT/sfm/capture; stored absolute)
    views: int = value_range(3, 0, 50, help="training and held-out photos shown (each)")
    device: str = "cpu"


@dataclass
class SweepReportOptions(CommandOptions):
    dir: str = "???"
    out: str = output_path("dir")  # default: DIR (writes sweep.csv, sweep.md, sweep.png, sweep.html)
    key: str = ""          # default: the override that varies


def command_report(arguments: List[str]) -> int:
    from svflash.report.run_report import build_run_report

    options = parse_options(ReportOptions, arguments, "report")
    result = Path(options.result)
    page, facts = build_run_report(result, options.capture, options.views, options.device)
    out = Path(options.out) if options.out else result / "report.html"
    write_text_atomic(out, page)
    print(f"wrote {out} ({len(page) / 1e6:.1f} MB, {len(facts['views'])} views re-rendered from {facts['capture']})")
    write_json_summary(options.json, {"out": str(out.resolve()), "bytes": len(page), "capture": facts["capture"],
                                      "views": [dict(zip(("view", "split", "rmse", "pixels"), row))
                                                for row in facts["views"]]})
    return 0


def _with_positional_dir(arguments: List[str]) -> List[str]:
    """``DIR`` as the first argument means ``dir=DIR``."""
    if arguments and "=" not in arguments[0]:
        return [f"dir={arguments[0]}", *arguments[1:]]
    return list(arguments)


def command_sweep_report(arguments: List[str]) -> int:
    from svflash.report.sweep import build_sweep_report

    options = parse_options(SweepReportOptions, _with_positional_dir(arguments), "sweep-report")
    report = build_sweep_report(Path(options.dir), options.key)
    out = Path(options.out) if options.out else Path(options.dir)
    write_text_atomic(out / "sweep.csv", report["csv"])
    write_text_atomic(out / "sweep.md", report["markdown"])
    write_bytes_atomic(out / "sweep.png", report["png"])
    write_text_atomic(out / "sweep.html", report["html"])
    print(report["markdown"], end="")
    failed = sum(job.status != "ok" for job in report["jobs"])
    print(f"\n{len(report['jobs'])} jobs ({failed} without metrics); test RMSE against {report['key']} "
          f"({'numeric' if report['numeric'] else 'categorical'} axis); wrote sweep.csv, sweep.md, sweep.png, "
          f"sweep.html in {out}")
    write_json_summary(options.json, {"key": report["key"], "columns": report["columns"], "rows": report["rows"]})
    return 0
