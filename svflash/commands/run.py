"""``svflash run capture=DIR output=DIR [group=option] [key=value ...] [-m for sweeps]``.

The run config is composed and checked (``svflash.config.validate_run_overrides``) for every
sweep value before Hydra starts, so a refused run leaves its output folder as it was; then
Hydra runs ``_run_job`` once (or once per sweep job).
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import List, Optional

from svflash.config import compose_run, hydra_override, validate_run_overrides
from svflash.errors import UserError, report_interrupted, some_of
from svflash.io.outputs import write_json_summary

__all__ = ["command_run"]

log = logging.getLogger("svflash")

def _split_run_arguments(arguments: List[str]):
    flags = [a for a in arguments if a.startswith("-")]
    overrides = [a for a in arguments if not a.startswith("-")]
    return flags, overrides



# Single runs are checked (and their capture loaded) before Hydra starts, so a refused run
# leaves its output folder as it was; the job takes that check's result from here.
_CHECKED_RUNS: dict = {}


SWEEP_FAILURES = "SVFLASH_SWEEP_FAILURES"  # a folder where sweep jobs that fail leave their message



def _is_multirun(flags: List[str], overrides: List[str]) -> bool:
    """Whether `svflash run` sweeps: ``-m``, or a config (an experiment) that sets hydra.mode."""
    if "-m" in flags or "--multirun" in flags:
        return True
    return str(compose_run(overrides, with_hydra=True).hydra.mode) == "MULTIRUN"


def _run_job(cfg) -> Optional[float]:
    """The Hydra task: run one job; returns its best test RMSE (for sweepers). A user error
    stops a single run (exit 2); in a sweep it is reported and the other jobs go on."""
    import os

    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    from svflash.errors import InterruptWatch
    from svflash.io.outputs import describe_os_error
    from svflash.pipeline import run_pipeline

    hydra_cfg = HydraConfig.get()
    output = Path(hydra_cfg.runtime.output_dir)
    checked = _CHECKED_RUNS.pop(str(output.resolve()), None)
    start = checked[1] if checked and checked[0] == OmegaConf.to_container(cfg, resolve=True) else None
    watch = InterruptWatch()
    try:
        with watch:
            metrics = run_pipeline(cfg, output, start)
    except (UserError, OSError) as error:
        if watch.seen:
            _say_interrupted()
        message = str(error) if isinstance(error, UserError) else describe_os_error(error)
        log.error("%s", message)  # into the run's log file
        if hydra_cfg.mode == RunMode.MULTIRUN:
            name = f"job {hydra_cfg.job.num} ({hydra_cfg.job.override_dirname or 'no overrides'})"
            print(f"svflash: error: {name}: {message}", file=sys.stderr)
            failures = os.environ.get(SWEEP_FAILURES)
            if failures:
                Path(failures, f"{hydra_cfg.job.num}.txt").write_text(f"{name}: {message}")
            return None
        print(f"svflash: error: {message}", file=sys.stderr)
        raise SystemExit(2) from None
    except Exception:  # a Ctrl-C inside a C call (OpenGL via ctypes) can arrive as another exception
        if not watch.seen:
            raise
        _say_interrupted()
    except KeyboardInterrupt:
        _say_interrupted()
    values = [it.get("test_rmse") for it in metrics["iterations"] if it.get("test_rmse") is not None]
    return min(values) if values else None


def _say_interrupted() -> None:
    """A run the user interrupted: its one line (log and stderr), exit status 130."""
    from svflash.errors import INTERRUPTED

    log.error("%s", INTERRUPTED)
    raise SystemExit(report_interrupted("run")) from None


def _run_help(overrides: List[str]) -> str:
    """What ``svflash run --help`` adds to Hydra's help: every key of the run config and of the
    stage each group selects (after ``overrides``) with its type, default, allowed values and
    help text ("" when the overrides do not compose: Hydra's help then says why)."""
    from svflash import registry
    from svflash.config import SKIP, RunConfig
    from svflash.fieldhelp import format_field_docs

    try:
        cfg = compose_run([o for o in overrides if not o.lstrip("+~").startswith("hydra")])
    except Exception:  # noqa: BLE001 - Hydra reports a bad override itself
        return ""
    lines = ["== Config keys (svflash) ==", "The run config (key=value):",
             *format_field_docs(RunConfig, skip=registry.KINDS)]
    for kind in registry.KINDS:
        name = cfg[kind].name if cfg[kind] is not None else SKIP
        if name == SKIP:
            lines += ["", f"{kind}={SKIP}: this kind is skipped"]
            continue
        info = registry.find_stage(f"{kind}/{name}")
        lines += ["", f"{kind}={name}: {info.summary} (svflash plugins {kind}/{name})",
                  *(format_field_docs(info.cls.Config, kind) or ["  (no keys)"])]
    return "\n".join(lines)


def command_run(arguments: List[str]) -> int:
    import os
    import tempfile

    import hydra
    from omegaconf import OmegaConf

    from svflash.config import register_configs
    from svflash.pipeline import check_run
    from svflash.report.sweep import run_summary

    arguments = [hydra_override(a) for a in arguments]
    flags, overrides = _split_run_arguments(arguments)
    multirun, summary_file = False, ""
    if "--help" not in flags and "-h" not in flags and "--cfg" not in flags:
        composed = validate_run_overrides(overrides)
        summary_file = str(composed[0].json)
        multirun = _is_multirun(flags, overrides)
        if multirun:
            from svflash.io.capture import plan_capture
            for capture in dict.fromkeys(str(cfg.capture) for cfg in composed):
                plan_capture(capture)  # a capture every job would refuse stops the sweep before any job
        else:
            cfg = composed[0]
            output = Path(cfg.output)
            start = check_run(cfg, output)
            if start.finished is not None:  # nothing to do: Hydra would only rewrite .hydra/ and the log
                from svflash.pipeline import finished_message
                log.info("%s", finished_message(output))
                write_json_summary(summary_file, run_summary(output, False))
                return 0
            _CHECKED_RUNS[str(output.resolve())] = (OmegaConf.to_container(cfg, resolve=True), start)
    else:
        register_configs()
    stage_help = _run_help(overrides) if "--help" in flags or "-h" in flags else ""
    task = hydra.main(version_base=None, config_path="pkg://svflash_configs", config_name="config")(_run_job)
    saved = sys.argv
    sys.argv = ["svflash run"] + arguments
    failures = tempfile.mkdtemp(prefix="svflash_sweep_") if multirun else None
    if failures:
        os.environ[SWEEP_FAILURES] = failures
    try:
        task()
    finally:
        sys.argv = saved
        _CHECKED_RUNS.clear()
        if stage_help:  # after Hydra's help (which ends in SystemExit(0))
            print(stage_help)
        if failures:
            os.environ.pop(SWEEP_FAILURES, None)
    messages = []
    if failures:
        import shutil

        messages = [path.read_text() for path in sorted(Path(failures).iterdir(), key=lambda p: int(p.stem))]
        shutil.rmtree(failures, ignore_errors=True)
    if summary_file:  # after the failures are read and their folder removed: a summary error loses neither
        write_json_summary(summary_file, run_summary(Path(composed[0].output), multirun))
    if messages:
        raise UserError(f"{len(messages)} sweep jobs failed (the others ran): {some_of(messages, 3, '; ')}")
    return 0

