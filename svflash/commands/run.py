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

from svflash.commands import fail, report_interrupted
from svflash.config import PATH_KEYS, compose_run, hydra_override, sweep_variants, validate_run_overrides
from svflash.errors import INTERRUPTED, InterruptWatch, UserError, some_of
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


# A sweep's jobs that fail leave their message in SWEEP_DIR/.svflash_failures/<token>/<job>.txt; the
# token reaches each job through hydra.job.env_set, which every launcher applies where the job runs
# (another process, a Ray worker, a SLURM node), so the failures are seen whichever launcher ran it.
SWEEP_FAILURES = "SVFLASH_SWEEP_FAILURES"
SWEEP_FOLDER = "SVFLASH_SWEEP_FOLDER"  # the folder `svflash run -m` ran in: jobs elsewhere (Ray) go there first
FAILURES_DIR = ".svflash_failures"



def _sweep_hydra(flags: List[str], overrides: List[str]):
    """The first job's ``hydra`` config node when `svflash run` sweeps (``-m``, or a config such
    as an experiment that sets hydra.mode), else None; composed once, for the mode, the sweep folder
    and the launcher. Several values without a sweep, or a ``hydra.*`` override Hydra cannot
    apply, are refused (``UserError``)."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    variants = sweep_variants(overrides)
    try:
        node = compose_run(variants[0], with_hydra=True).hydra
    except (HydraException, OmegaConfBaseException) as error:  # a hydra.* override the run's own check let by
        raise UserError(f"hydra config: {' '.join(str(error).split())[:400]}") from None
    mode = node.mode  # a RunMode (str() of it: "RunMode.MULTIRUN")
    if "-m" in flags or "--multirun" in flags or getattr(mode, "name", str(mode)) == "MULTIRUN":
        return node
    if len(variants) > 1:
        swept = [o for o in overrides if o not in variants[0]]
        raise UserError(f"{swept[0]}: several values sweep; add -m (svflash run -m ...) to run one job per value, "
                        "or quote the value (key='a,b') to mean one string")
    return None


def _run_job(cfg) -> Optional[float]:
    """The Hydra task: run one job; returns its best test RMSE (for sweepers). A user error
    stops a single run (exit 2); in a sweep it is reported and the other jobs go on."""
    import os

    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    from svflash.io.outputs import describe_os_error
    from svflash.pipeline import run_pipeline

    hydra_cfg = HydraConfig.get()
    folder = os.environ.get(SWEEP_FOLDER)
    if folder and os.path.isdir(folder):  # relative paths (init.path=...) mean what they meant where the sweep ran
        os.chdir(folder)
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
            fail(f"{name}: {message}")
            token = os.environ.get(SWEEP_FAILURES)
            if token:
                failures = Path(hydra_cfg.sweep.dir) / FAILURES_DIR / token
                failures.mkdir(parents=True, exist_ok=True)
                (failures / f"{hydra_cfg.job.num}.txt").write_text(f"{name}: {message}")
            return None
        raise SystemExit(fail(message)) from None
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


def absolute_path_override(argument: str) -> str:
    """``capture=``, ``output=`` or ``json=`` with a relative path made absolute (against the
    current folder); sweeps over several values, other keys and ``+``/``~`` forms unchanged."""
    import os

    key, _, value = argument.partition("=")
    if key not in PATH_KEYS or not value:
        return argument
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        parsed = OverridesParser.create().parse_override(argument)
    except HydraException:
        return argument
    if parsed.is_sweep_override() or not isinstance(parsed.value(), str) or os.path.isabs(parsed.value()):
        return argument
    return quoted_override(key, os.path.abspath(str(parsed.value())))


def quoted_override(key: str, text: str) -> str:
    """``key='text'`` (or with double quotes): one string value, though it holds a comma or a space."""
    quote = next((q for q in ("'", '"') if q not in text), "")
    return f"{key}={quote}{text}{quote}"


def _is_ray(launcher) -> bool:
    return str(launcher.get("_target_", "")).endswith("ray_launcher.RayLauncher")


def ray_needs_no_store_size(launcher) -> bool:
    """Whether the sweep's ``launcher`` config (``hydra/launcher=ray``) connects to a running Ray
    cluster (``ray.init.address`` or ``RAY_ADDRESS``) without its own ``object_store_memory``:
    the launcher would then set a size (meant for a Ray it starts itself) that ``ray.init``
    refuses for an existing cluster."""
    import os

    if not _is_ray(launcher):
        return False
    init = launcher.ray.init
    if init.get("object_store_memory") is not None:
        return False
    return init.get("address") is not None or bool(os.environ.get("RAY_ADDRESS"))


def ray_head_problem(launcher) -> Optional[str]:
    """Why the Ray head the sweep's ``launcher`` config names (``ray.init.address`` or
    ``RAY_ADDRESS``, ``host:port``) cannot be reached, or None (no address, ``auto``, or it answers):
    checked before any job, since ``ray.init`` would keep retrying."""
    import os
    import socket

    if not _is_ray(launcher):
        return None
    given = launcher.ray.init.get("address")
    address = str(given if given is not None else os.environ.get("RAY_ADDRESS", ""))
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    if not host or not port.isdigit():
        return None
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as error:
        source = "hydra.launcher.ray.init.address" if given is not None else "RAY_ADDRESS"
        return (f"{source}={address}: no Ray head answers there ({error.strerror or error}); start one "
                f"(`ray start --head --port={port}`) or give the head's address")
    return None


def sweep_arguments(arguments: List[str], token: str, launcher) -> List[str]:
    """The arguments Hydra gets for a sweep: absolute paths (``absolute_path_override``), the
    failures token and this folder in every job's environment, and Ray's store size left to a
    running cluster."""
    import os

    flags, overrides = _split_run_arguments(arguments)
    extra = [f"++hydra.job.env_set.{SWEEP_FAILURES}={token}",
             quoted_override(f"++hydra.job.env_set.{SWEEP_FOLDER}", os.getcwd())]
    if ray_needs_no_store_size(launcher):
        extra.append("++hydra.launcher.ray.init.object_store_memory=null")
    return flags + [absolute_path_override(o) for o in overrides] + extra


def command_run(arguments: List[str]) -> int:
    import contextlib
    import secrets

    import hydra
    from omegaconf import OmegaConf

    from svflash.config import register_configs
    from svflash.pipeline import check_run
    from svflash.report.sweep import run_summary

    arguments = [hydra_override(a) for a in arguments]
    flags, overrides = _split_run_arguments(arguments)
    multirun, summary_file, hydra_node = False, "", None
    if "--help" not in flags and "-h" not in flags and "--cfg" not in flags:
        composed = validate_run_overrides(overrides)
        summary_file = str(composed[0].json)
        hydra_node = _sweep_hydra(flags, overrides)
        multirun = hydra_node is not None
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
    failures = None
    if multirun:
        token = secrets.token_hex(8)
        failures = Path(str(hydra_node.sweep.dir)).resolve() / FAILURES_DIR / token
        launcher = hydra_node.launcher
        problem = ray_head_problem(launcher)
        if problem:
            raise UserError(problem)
        arguments = sweep_arguments(arguments, token, launcher)
    saved = sys.argv
    sys.argv = ["svflash run"] + arguments
    try:
        task()
    finally:
        sys.argv = saved
        _CHECKED_RUNS.clear()
        if stage_help:  # after Hydra's help (which ends in SystemExit(0))
            print(stage_help)
    messages = []
    if failures is not None and failures.is_dir():
        import shutil

        messages = [path.read_text() for path in sorted(failures.iterdir(), key=lambda p: int(p.stem))]
        shutil.rmtree(failures, ignore_errors=True)
        with contextlib.suppress(OSError):
            failures.parent.rmdir()  # only when no other sweep's failures are there
    if summary_file:  # after the failures are read and their folder removed: a summary error loses neither
        write_json_summary(summary_file, run_summary(Path(composed[0].output), multirun))
    if messages:
        raise UserError(f"{len(messages)} sweep jobs failed (the others ran): {some_of(messages, 3, '; ')}")
    return 0

