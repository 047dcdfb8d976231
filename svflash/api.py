"""The Python entry points behind ``svflash run``, for notebooks and benchmarks.

    from svflash.api import run
    metrics = run("tests/data/bumpy_sphere", "outputs/example", ["brdf.num_basis=3"])
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence

__all__ = ["compose", "run"]


def compose(overrides: Sequence[str] = ()):
    """The run config for ``overrides`` (checked like the CLI: errors name the key)."""
    from svflash.config import compose_run, validate_run_overrides

    overrides = list(overrides)
    validate_run_overrides(overrides)
    return compose_run(overrides)


def run(capture: str | Path, output: str | Path, overrides: Optional[List[str]] = None) -> dict:
    """Run the pipeline on ``capture`` into ``output``; returns the metrics dict. With ``json=FILE``
    among the overrides, writes the same summary as ``svflash run json=FILE``."""
    from svflash.io.outputs import write_json_summary
    from svflash.pipeline import run_pipeline
    from svflash.progress import kept_setting
    from svflash.report.sweep import run_summary

    cfg = compose([f"capture={capture}", f"output={output}", *(overrides or [])])
    with kept_setting():  # progress=false holds for this run only
        metrics = run_pipeline(cfg, Path(output))
    write_json_summary(cfg.json, run_summary(Path(output), multirun=False))
    return metrics
