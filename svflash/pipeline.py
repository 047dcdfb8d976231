"""The alternating loop: init, then (observe -> brdf -> weights -> normals -> geometry) repeated.

Photos are split into train and test by a seeded shuffle; stages see only the training
photos. After each iteration the train/test photometric RMSE is measured with the package's
renderer (when the state has a basis and weights), logged, stored in ``metrics.json`` and the
state is checkpointed, so an interrupted run resumes from its last finished iteration. The
loop stops when the test RMSE rises (the best iteration's state is kept) or at
``pipeline.max_iterations``.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional

import torch

from svflash.config import PATH_KEYS
from svflash.errors import UserError, some_of
from svflash.io.checkpoint import LEGACY_FILE, RECORD_FILE, CheckpointError, read_checkpoint, write_checkpoint
from svflash.io.outputs import json_ready
from svflash.photo_store import PhotoStore
from svflash.types import Capture, State

__all__ = ["split_photos", "resolve_device", "run_pipeline", "check_run", "RunStart", "RunError",
           "run_fingerprint", "fingerprint_difference", "stored_config", "CHECKPOINT_DIR", "FINGERPRINT_FILE",
           "RUN_OUTPUTS", "PATH_KEYS"]

log = logging.getLogger("svflash")
CHECKPOINT_DIR = "checkpoints"
FINGERPRINT_FILE = "fingerprint.json"
# What `svflash run` writes into its output (removed when a run starts afresh there); svflash.log
# (appended by every invocation) and Hydra's .hydra/ are not results.
# A fresh start's earlier outputs wait here until the new run has its first mesh.
PREVIOUS_DIR = ".previous_run"
RUN_OUTPUTS = ("metrics.json", "mesh.ply", "basis.json", "init_mesh.ply", "iterations.png", "report.html",
               "config.yaml", FINGERPRINT_FILE, CHECKPOINT_DIR, "sfm")
# Outputs that hold work: an output folder with one of them resumes only a run of the same fingerprint
# (an older svflash's pickled checkpoint too: it is refused, never silently replaced by a fresh start).
PROGRESS_FILES = ("metrics.json", "mesh.ply", "basis.json", f"{CHECKPOINT_DIR}/{RECORD_FILE}",
                  f"{CHECKPOINT_DIR}/{LEGACY_FILE}")
# Config keys that do not change the result (left out of the fingerprint).
# Keys a result does not depend on (left out of the resume fingerprint).
NEUTRAL_KEYS = ("capture", "output", "progress", "json", "pipeline.resume", "pipeline.max_photo_memory_gb",
                "pipeline.cache_dir", "pipeline.check_init_silhouettes")
# Config keys a resume may raise: the run goes on from its checkpoint to the result a fresh run
# with the new value gives (a run is never cut back: more iterations done than allowed is refused).
EXTENDABLE_KEYS = ("pipeline.max_iterations",)


class RunError(UserError):
    """An output folder cannot be used for this run; the message names it and the fix."""


def split_photos(count: int, test_fraction: float, seed: int) -> torch.Tensor:
    """``(K,)`` bool train mask: a seeded shuffle, ``round(test_fraction * K)`` held out
    (at least one when ``test_fraction > 0`` and K > 1)."""
    test_count = int(round(test_fraction * count))
    if test_fraction > 0 and count > 1:
        test_count = max(1, min(test_count, count - 1))
    order = torch.randperm(count, generator=torch.Generator().manual_seed(seed))
    train = torch.ones(count, dtype=torch.bool)
    train[order[:test_count]] = False
    return train


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        from svflash.config import ConfigError
        raise ConfigError("device=cuda but no CUDA device is available; use device=cpu or device=auto")
    return torch.device(name)


def _summarise_info(info: dict) -> dict:
    return {k: v for k, v in info.items() if isinstance(v, (int, float, str, bool))}


def _checkpoint(output: Path, state: State, metrics: dict, best: Optional[State]) -> None:
    """The run after an iteration as data in ``checkpoints/`` (``write_checkpoint``: an NPZ of its
    tensors, then ``latest.json``, each written whole or not at all, so a full disk is an
    ``OSError`` naming the file and leaves no partial checkpoint). Observations are left out:
    the observe stage makes them anew."""
    write_checkpoint(output / CHECKPOINT_DIR, state.replace(observations=None), metrics,
                     None if best is None else best.replace(observations=None))


def _load_checkpoint(output: Path, device, dtype):
    """``(state, metrics, best)`` of ``output``'s checkpoint on ``device`` in ``dtype``, or None
    when it has none. A checkpoint that cannot be resumed (the pickle of an older svflash,
    another format version, damaged files) is a ``RunError`` naming the file and the fix."""
    try:
        loaded = read_checkpoint(output / CHECKPOINT_DIR)
    except CheckpointError as error:
        raise RunError(f"{error}; resume is not possible: rerun with pipeline.resume=false to start again in "
                       f"{output} (or use a new output=)") from None
    if loaded is None:
        return None
    state, metrics, best = loaded
    return state.to(device, dtype), metrics, None if best is None else best.to(device, dtype)


def run_fingerprint(cfg, plan) -> dict:
    """What a result depends on: the resolved config without ``NEUTRAL_KEYS``, and the
    capture's input files (``capture_inputs``) with their sizes and modification times."""
    from omegaconf import OmegaConf

    from svflash.io.capture import capture_inputs

    config = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else dict(cfg)
    for dotted in NEUTRAL_KEYS:
        *parents, last = dotted.split(".")
        node = config
        for parent in parents:
            node = node.get(parent, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(last, None)
    files = {}
    for path in capture_inputs(plan):
        stat = path.stat()
        files[path.relative_to(plan.root).as_posix()] = [stat.st_size, stat.st_mtime_ns]
    return {"format": "svflash-fingerprint", "version": 1, "config": config, "capture": files}


def stored_config(cfg) -> dict:
    """The resolved run config as ``config.yaml`` keeps it: ``PATH_KEYS`` made absolute (against
    the folder the run was started from), so what reads it later (``svflash report``) finds the
    capture from any folder. The fingerprint leaves these keys out (``NEUTRAL_KEYS``), so a
    resume typed with relative paths matches a run stored with absolute ones."""
    import os

    from omegaconf import OmegaConf

    config = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else dict(cfg)
    for key in PATH_KEYS:
        if config.get(key):
            config[key] = os.path.abspath(str(config[key]))
    return config


def _flatten(tree, prefix: str = "") -> dict:
    if not isinstance(tree, dict):
        return {prefix: tree}
    flat = {}
    for key, value in tree.items():
        flat.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return flat


def fingerprint_difference(stored: dict, current: dict, ignore=()) -> Optional[str]:
    """What differs between two fingerprints, in a few words (None when they are equal);
    config keys in ``ignore`` (dotted) are not compared."""
    old, new = _flatten(stored.get("config", {})), _flatten(current.get("config", {}))
    for key in ignore:
        old.pop(key, None)
        new.pop(key, None)
    changed = [f"{key}: {old.get(key, '(unset)')} -> {new.get(key, '(unset)')}" for key in sorted(set(old) | set(new))
               if old.get(key) != new.get(key)]
    if changed:
        return "config " + some_of(changed, 3, "; ")
    old, new = stored.get("capture", {}), current.get("capture", {})
    notes = []
    for label, names in (("changed", [n for n in new if n in old and list(old[n]) != list(new[n])]),
                         ("added", [n for n in new if n not in old]), ("removed", [n for n in old if n not in new])):
        if names:
            notes.append(f"{len(names)} {label} ({', '.join(sorted(names)[:3])}{' ...' if len(names) > 3 else ''})")
    return ("capture files " + ", ".join(notes)) if notes else None


def _read_fingerprint(output: Path) -> dict:
    path = output / FINGERPRINT_FILE
    fix = "use a new output=DIR, or pipeline.resume=false to start again in it"
    if not path.is_file():
        raise RunError(f"{output}: holds a run without {FINGERPRINT_FILE} (the record of its config and capture: "
                       f"an older svflash made it); {fix}")
    try:
        stored = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise RunError(f"{path}: cannot be read ({error}); {fix}") from None
    if not isinstance(stored, dict) or stored.get("format") != "svflash-fingerprint":
        raise RunError(f"{path}: not an svflash fingerprint; {fix}")
    return stored


def resume_decision(output: Path, fingerprint: dict, resume: bool) -> bool:
    """Whether this run continues the one in ``output`` (True) or starts afresh (False). A
    folder holding work (``PROGRESS_FILES``) resumes only a run of the same fingerprint;
    another one is an error telling to use a new output or ``pipeline.resume=false``."""
    if not resume or not any((output / name).exists() for name in PROGRESS_FILES):
        return False
    difference = fingerprint_difference(_read_fingerprint(output), fingerprint, EXTENDABLE_KEYS)
    if difference:
        raise RunError(f"{output}: holds a run of another config or capture ({difference}); use a new output=DIR, "
                       "or pipeline.resume=false to start again in it")
    return True


class _HeldWarnings(logging.Handler):
    """Keeps the ``svflash`` logger's warnings while the checks run (before Hydra sets up the
    run's log file), so that ``run_pipeline`` logs them into it."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())

    def __enter__(self):
        self.propagate = log.propagate
        log.addHandler(self)
        log.propagate = False
        return self

    def __exit__(self, *_):
        log.removeHandler(self)
        log.propagate = self.propagate


@dataclass
class RunStart:
    """What the checks before any work found (``check_run``).

    Attributes:
        stages: kind -> the stage instance (None for ``none``).
        plan: the capture's plan (files, flash, options; no pixels).
        fingerprint: ``run_fingerprint`` of this config and capture.
        resume: whether the output holds this run to continue (else it starts afresh).
        capture: the loaded and checked capture when it has poses (None when the init stage
            must pose it first, e.g. SfM).
        finished: the metrics of the finished result the output holds (when resuming one).
        resumed: the checkpoint to continue from, ``(state, metrics, best)`` (when resuming).
        warnings: what the checks warned about (logged by ``run_pipeline``).
    """
    stages: dict
    plan: object
    fingerprint: dict
    resume: bool
    capture: Optional[Capture] = None
    finished: Optional[dict] = None
    resumed: Optional[tuple] = None
    warnings: list = dataclasses.field(default_factory=list)


def build_stages(cfg) -> dict:
    """kind -> stage instance (None for a skipped kind); init and observe are required."""
    from svflash.config import ConfigError, stage_from_config
    from svflash.registry import KINDS

    stages = {kind: stage_from_config(kind, cfg[kind]) for kind in KINDS}
    for kind in ("init", "observe"):
        if stages[kind] is None:
            raise ConfigError(f"{kind}=none is not allowed: every run needs an {kind} stage")
    return stages


def check_run(cfg, output: Path, load: bool = True) -> RunStart:
    """Every check that can run before any work: the stages' configs, the capture's plan
    (flash.yaml, capture.yaml, photos, tags), the output folder against the resume
    fingerprint and its checkpoint, and, when the capture has poses and ``load``, its photos,
    masks and poses (not for a finished result, which has nothing left to do)."""
    from svflash.io.capture import load_capture, plan_capture
    from svflash.io.colmap import find_model_dir

    output = Path(output)
    stages = build_stages(cfg)
    _check_output_outside_capture(output, Path(cfg.capture))
    device, dtype = resolve_device(cfg.device), getattr(torch, cfg.dtype)
    with _HeldWarnings() as held:
        plan = plan_capture(cfg.capture)
        fingerprint = run_fingerprint(cfg, plan)
        resume = resume_decision(output, fingerprint, bool(cfg.pipeline.resume))
        finished = _finished_metrics(output, cfg.pipeline.max_iterations) if resume else None
        resumed = _load_checkpoint(output, device, dtype) if resume and finished is None else None
        if resumed is not None and resumed[0].iteration > cfg.pipeline.max_iterations:
            raise RunError(_too_many_iterations(output, resumed[0].iteration, cfg.pipeline.max_iterations))
        capture = None
        if load and finished is None and find_model_dir(plan.root) is not None:
            capture = load_capture(plan.root, dtype=dtype, device=device, progress=cfg.progress, plan=plan,
                                   **photo_memory(cfg))
    return RunStart(stages, plan, fingerprint, resume, capture, finished, resumed, held.messages)


def photo_memory(cfg) -> dict:
    """``load_capture``'s ``max_photo_memory_gb`` and ``cache_dir`` from the run config."""
    from svflash.config import ConfigError

    folder = str(cfg.pipeline.cache_dir) or None
    if folder is not None and Path(folder).exists() and not Path(folder).is_dir():
        raise ConfigError(f"pipeline.cache_dir={folder}: is a file; give a folder for the photos' files (or leave it "
                          "empty for the system's temporary folder)")
    return {"max_photo_memory_gb": float(cfg.pipeline.max_photo_memory_gb), "cache_dir": folder}


def _check_output_outside_capture(output: Path, capture: Path) -> None:
    """The outputs (mesh.ply, config.yaml, ...) must not land among the capture's inputs."""
    from svflash.config import ConfigError
    from svflash.io.outputs import capture_folder_around

    inner = capture_folder_around(output)
    if output.resolve() == capture.resolve() or (inner is not None and inner.parent == capture.resolve()):
        raise ConfigError(f"output={output}: is the capture folder {capture} or one of its input folders; a run "
                          "would write over the capture's files: choose another output= (e.g. beside the capture)")


def _clear_run_outputs(output: Path) -> None:
    """Remove an earlier run's outputs (``RUN_OUTPUTS``) so a fresh start leaves none stale."""
    for name in RUN_OUTPUTS:
        _remove(output / name)


def _remove(path: Path) -> None:
    import shutil

    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _set_aside_outputs(output: Path) -> Optional[Path]:
    """Move an earlier run's outputs (``RUN_OUTPUTS``) into ``output/PREVIOUS_DIR`` for a fresh
    start (``pipeline.resume=false``): they come back if the new run fails before its first mesh
    (SfM, the capture's photos, the init stage), and are deleted once it has one. None when
    there were none."""
    present = [name for name in RUN_OUTPUTS if (output / name).exists() or (output / name).is_symlink()]
    aside = output / PREVIOUS_DIR
    _remove(aside)
    if not present:
        return None
    aside.mkdir(parents=True)
    for name in present:
        (output / name).rename(aside / name)
    return aside


def _restore_outputs(output: Path, aside: Optional[Path]) -> None:
    """Undo ``_set_aside_outputs``: the new run's outputs go, the earlier ones come back."""
    if aside is None or not aside.is_dir():
        return
    _clear_run_outputs(output)
    for path in aside.iterdir():
        path.rename(output / path.name)
    aside.rmdir()


def finished_message(output: Path) -> str:
    return (f"{output} already holds the finished result of this config and capture; nothing to do "
            "(pipeline.resume=false starts again)")


def _too_many_iterations(output: Path, done: int, allowed: int) -> str:
    return (f"{output}: holds a run of {done} iterations, more than pipeline.max_iterations={allowed}; use a new "
            "output=DIR, or pipeline.resume=false to start again in it")


def _finished_metrics(output: Path, max_iterations: int) -> Optional[dict]:
    """The metrics of the finished result in ``output`` (metrics.json is written last) when it
    is what a run with ``max_iterations`` gives, else None: not finished, or stopped at a lower
    limit than ``max_iterations`` (then it goes on from its checkpoint)."""
    try:
        metrics = json.loads((output / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(metrics, dict) or not isinstance(metrics.get("stopped"), dict):
        return None
    done = len(metrics.get("iterations") or [])
    if done > max_iterations:
        raise RunError(_too_many_iterations(output, done, max_iterations))
    if metrics["stopped"].get("reason") == "max_iterations" and done < max_iterations:
        return None
    missing = _missing_result_files(output, metrics)
    if missing:
        log.warning("%s: its metrics.json says the run finished, but %s %s missing; running it again",
                    output, " and ".join(missing), "is" if len(missing) == 1 else "are")
        return None
    return metrics


def _missing_result_files(output: Path, metrics: dict) -> list:
    """The result files of a finished run (``mesh.ply``; ``basis.json`` when a brdf stage ran,
    by ``metrics``' per-iteration seconds) that ``output`` lacks."""
    fitted = any("brdf" in (record.get("seconds") or {}) for record in metrics.get("iterations") or []
                 if isinstance(record, dict))
    wanted = ["mesh.ply"] + (["basis.json"] if fitted else [])
    return [name for name in wanted if not (output / name).is_file()]


def mean_normal_angle(state: State) -> float:
    """Mean angle (degrees) between the geometric and the shading normals."""
    cosine = (state.geometric_normals() * state.shading_normals()).sum(-1).clamp(-1.0, 1.0)
    return float(torch.rad2deg(torch.arccos(cosine)).mean())


def mesh_change(previous: tuple, state: State) -> Dict[str, Optional[float]]:
    """Hausdorff distance (mean, max) from the new mesh to the previous one; 0 if unchanged."""
    vertices, faces = previous
    if vertices.shape == state.vertices.shape and faces.shape == state.faces.shape and \
            torch.equal(vertices, state.vertices) and torch.equal(faces, state.faces):
        return {"hausdorff_mean": 0.0, "hausdorff_max": 0.0}
    from svflash.geometry.surface import hausdorff

    distance = hausdorff(state.vertices.cpu().numpy(), state.faces.cpu().numpy(), vertices.cpu().numpy(),
                         faces.cpu().numpy())
    return {"hausdorff_mean": distance["mean"], "hausdorff_max": distance["max"]}


def _photometric(state: State, capture: Capture, progress: bool) -> Dict[str, Optional[float]]:
    from svflash.render.shade import photometric_error

    if state.basis is None or state.weights is None:
        return {"train_rmse": None, "test_rmse": None, "test_psnr_db": None}
    train = photometric_error(state, capture, capture.train, progress=progress)
    result = {"train_rmse": _measured(train["rmse"], "training"), "test_rmse": None, "test_psnr_db": None,
              "train_psnr_db": _measured(train["psnr_db"], None)}
    if capture.test.any():
        test = photometric_error(state, capture, capture.test, progress=progress)
        result.update(test_rmse=_measured(test["rmse"], "held-out"), test_psnr_db=_measured(test["psnr_db"], None))
    return result


def _measured(value: float, which: Optional[str]) -> Optional[float]:
    """A finite metric, or None (NaN: no pixel to compare, said once as a warning for ``which``)."""
    if math.isfinite(value):
        return value
    if which and math.isnan(value):
        log.warning("no %s pixel is both inside a mask and unclipped: no %s RMSE (check the masks and the "
                    "saturation)", which, which)
    return None if math.isnan(value) else value


def patience_spent(iteration: int, best_iteration: int, patience: int) -> bool:
    """Whether to stop: ``patience`` iterations in a row have passed without a new best test RMSE."""
    return iteration - best_iteration >= patience


def run_pipeline(cfg, output: Path, start: Optional[RunStart] = None) -> dict:
    """Run the configured reconstruction and write its outputs into ``output``.

    Nothing in ``output`` is touched before the checks of ``check_run`` pass (``start``: their
    result when the caller ran them already). A fresh start removes an earlier run's outputs;
    a resume continues from the last checkpoint, or returns at once when the result is
    finished. Every file is written atomically; ``config.yaml`` and ``fingerprint.json`` once,
    when a run starts.

    Args:
        cfg: the composed run config (``svflash.config.RunConfig`` layout, DictConfig).
    Returns:
        the metrics dict also written to ``output/metrics.json``.
    """
    from svflash.progress import set_enabled

    output = Path(output)
    set_enabled(cfg.progress)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    dtype = getattr(torch, cfg.dtype)
    start = start if start is not None else check_run(cfg, output)
    for message in start.warnings:
        log.warning("%s", message)
    started = time.perf_counter()
    if start.finished is not None:
        log.info("%s", finished_message(output))
        return start.finished
    aside = None if start.resume else _start_afresh(cfg, output, start)
    with _restored_on_failure(output, aside):
        capture = _run_capture(cfg, output, start, device, dtype).train_first()
    train_capture = capture.subset(capture.train)  # views of the capture's photos (train_first), not a copy
    if isinstance(capture.photos, PhotoStore):
        log.info("the photos take more than pipeline.max_photo_memory_gb=%g GB: they stay in %s, read one at a time",
                 cfg.pipeline.max_photo_memory_gb, capture.photos.path.parent)
    log.info("capture %s: %d photos (%d train, %d test), %dx%d, on %s/%s", cfg.capture, len(capture),
             int(capture.train.sum()), int(capture.test.sum()), capture.cameras.width, capture.cameras.height,
             device, cfg.dtype)
    state, metrics, best = _first_state(cfg, output, start, capture, train_capture, aside)
    if aside is not None:
        _remove(aside)  # the new run has its first mesh: the earlier outputs go (pipeline.resume=false)
    earlier_seconds = float(metrics.get("seconds_total") or 0.0)  # the invocations before this one

    def seconds_total() -> float:
        return earlier_seconds + time.perf_counter() - started

    state, best, stopped = _iterate(cfg, output, start.stages, capture, train_capture, state, metrics, best,
                                    seconds_total)
    return _finish(cfg, output, start, capture, state, metrics, best, stopped, seconds_total)


def _write_run_record(cfg, output: Path, start: RunStart) -> None:
    """``config.yaml`` (the resolved config, ``stored_config``) and ``fingerprint.json``."""
    from omegaconf import OmegaConf

    from svflash.io.outputs import write_text_atomic

    write_text_atomic(output / "config.yaml", OmegaConf.to_yaml(stored_config(cfg)))
    write_text_atomic(output / FINGERPRINT_FILE, json.dumps(start.fingerprint, indent=1))


def _start_afresh(cfg, output: Path, start: RunStart) -> Optional[Path]:
    """A fresh start: an earlier run's outputs set aside (``_set_aside_outputs``; returns where
    they wait, None when there were none), then the new run's ``config.yaml`` and fingerprint."""
    aside = _set_aside_outputs(output)
    _write_run_record(cfg, output, start)
    return aside


@contextmanager
def _restored_on_failure(output: Path, aside: Optional[Path]):
    """The earlier run's outputs come back (``_restore_outputs``) if the block fails, before the
    new run has its first mesh."""
    try:
        yield
    except BaseException:
        _restore_outputs(output, aside)
        raise


def _run_capture(cfg, output: Path, start: RunStart, device, dtype) -> Capture:
    """The capture the init stage's ``prepare`` names (the checked one when it is the same
    folder, else loaded, e.g. after SfM), split into train and test photos."""
    from svflash.io.capture import load_capture

    init = start.stages["init"]
    capture_dir = type(init).prepare(cfg.capture, output, init.cfg, cfg.progress)
    if start.capture is not None and Path(capture_dir) == Path(start.plan.root):
        capture = start.capture
    else:
        capture = load_capture(capture_dir, dtype=dtype, device=device, progress=cfg.progress, **photo_memory(cfg))
    return capture.with_split(split_photos(len(capture), cfg.pipeline.test_fraction, cfg.pipeline.split_seed))


def _first_state(cfg, output: Path, start: RunStart, capture: Capture, train_capture: Capture,
                 aside: Optional[Path]) -> tuple[State, dict, Optional[State]]:
    """``(state, metrics, best)`` to iterate from: the checkpoint's when resuming, else the init
    stage's mesh (written as ``init_mesh.ply``) with fresh metrics."""
    from svflash.io.result import save_mesh

    if start.resumed is not None:
        state, metrics, best = start.resumed
        log.info("resuming from %s after iteration %d", output / CHECKPOINT_DIR, state.iteration)
        return state, metrics, best
    metrics = {"capture": stored_config(cfg)["capture"],  # absolute, as config.yaml's
               "photos": {"train": [n for n, t in zip(capture.names, capture.train) if t],
                          "test": [n for n, t in zip(capture.names, capture.train) if not t]},
               "init": {}, "iterations": [], "stopped": None}
    init = start.stages["init"]
    tick = time.perf_counter()
    with _restored_on_failure(output, aside):
        state = init(train_capture, None)
        seconds = time.perf_counter() - tick
        agreement = _check_start_mesh(cfg, capture, state)
    metrics["init"] = {"seconds": seconds, **_summarise_info(state.info), **agreement}
    save_mesh(output / "init_mesh.ply", state.vertices, state.faces)
    log.info("init=%s: %d vertices, %d faces (%.1f s)", init.name, state.num_vertices, len(state.faces),
             metrics["init"]["seconds"])
    return state, metrics, None


def _check_start_mesh(cfg, capture: Capture, state: State) -> dict:
    """A start mesh from a file (the init stage names it in ``info["init_mesh"]``) against the
    masks of the photos (``svflash.geometry.mask_agreement``), when they are informative and
    ``pipeline.check_init_silhouettes``: a ``CaptureError`` naming the file (another frame) or
    the photos (wrong poses); else ``{"mask_iou": median, "mask_iou_photos": n}`` for
    metrics.json (``{}`` when not checked)."""
    from svflash.geometry.mask_agreement import mask_agreement
    from svflash.io.capture import CaptureError
    from svflash.io.colmap import find_model_dir

    path = state.info.get("init_mesh")
    if not path or not cfg.pipeline.check_init_silhouettes:
        return {}
    tick = time.perf_counter()
    agreement = mask_agreement(state.vertices, state.faces, capture)
    if agreement is None:  # the masks are not informative (none, or all object)
        return {}
    given = cfg.init.get("path")
    model = find_model_dir(Path(capture.source)) if capture.source else None
    problem = agreement.problem(f"init.path={given}" if given else str(path), capture.units,
                                str(model) if model is not None else "sparse/0")
    if problem:
        raise CaptureError(f"{problem} (pipeline.check_init_silhouettes=false skips this check)")
    log.info("init mesh against the masks: median IoU %.3f over %d photos (%.2f s)", agreement.median,
             len(agreement.iou), time.perf_counter() - tick)
    return {"mask_iou": agreement.median, "mask_iou_photos": len(agreement.iou)}


def _iterate(cfg, output: Path, stages: dict, capture: Capture, train_capture: Capture, state: State,
             metrics: dict, best: Optional[State], seconds_total) -> tuple[State, Optional[State], Optional[dict]]:
    """The alternation until the stop rule or ``pipeline.max_iterations``: each iteration's record
    appended to ``metrics``, then a checkpoint. Returns the last state, the best one and why it
    stopped (None: it has not, or at the limit)."""
    best_test = min((it["test_rmse"] for it in metrics["iterations"] if it.get("test_rmse") is not None),
                    default=math.inf)
    stopped = metrics.get("stopped")
    while stopped is None and state.iteration < cfg.pipeline.max_iterations:
        state, record = _iteration(cfg, stages, capture, train_capture, state)
        metrics["iterations"].append(record)
        best, best_test, stopped = _stop_rule(cfg, record, state, best, best_test)
        metrics["stopped"] = stopped
        metrics["seconds_total"] = seconds_total()
        _checkpoint(output, state, metrics, best)
    return state, best, stopped


def _iteration(cfg, stages: dict, capture: Capture, train_capture: Capture, state: State) -> tuple[State, dict]:
    """One iteration: the stages of ``pipeline.stages`` in order on the training photos, then
    what it is measured by (normal angle, mesh change, train/test photometric error)."""
    record: dict = {"iteration": state.iteration + 1, "seconds": {}, "stages": {}}
    previous_mesh = (state.vertices, state.faces)
    for kind in cfg.pipeline.stages:
        stage = stages[kind]
        if stage is None:
            continue
        if kind == "geometry" and state.normals is not None:
            record["normal_angle_deg"] = mean_normal_angle(state)
        state = _run_stage(kind, stage, train_capture, state, record)
    state = state.replace(iteration=state.iteration + 1)
    if "normal_angle_deg" not in record and state.normals is not None:
        record["normal_angle_deg"] = mean_normal_angle(state)
    record.update(mesh_change(previous_mesh, state))
    tick = time.perf_counter()
    record.update(_photometric(state, capture, cfg.progress))
    record["seconds"]["evaluate"] = time.perf_counter() - tick
    return state, record


def _run_stage(kind: str, stage, capture: Capture, state: State, record: dict) -> State:
    """``stage`` on ``state`` (its ``info`` emptied first); its seconds and facts go into ``record``
    and the log."""
    tick = time.perf_counter()
    state = stage(capture, state.replace(info={}))
    seconds = time.perf_counter() - tick
    facts = _summarise_info(state.info)
    record["seconds"][kind] = seconds
    record["stages"][kind] = {"name": stage.name, **facts}
    log.info("iteration %d %s=%s: %.2f s %s", record["iteration"], kind, stage.name, seconds,
             " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in facts.items()))
    return state


def _stop_rule(cfg, record: dict, state: State, best: Optional[State],
               best_test: float) -> tuple[Optional[State], float, Optional[dict]]:
    """After an iteration: ``(best, best_test, stopped)``, the best state so far and its test
    RMSE, and why the run stops (None: it goes on) when the test RMSE rose for
    ``pipeline.patience`` iterations (with ``pipeline.stop_when_test_rises``)."""
    test_rmse = record.get("test_rmse")
    if test_rmse is not None:
        log.info("iteration %d: train RMSE %.5g, test RMSE %.5g (test PSNR %.2f dB)", record["iteration"],
                 record["train_rmse"] if record["train_rmse"] is not None else math.nan, test_rmse,
                 record["test_psnr_db"] if record["test_psnr_db"] is not None else math.nan)
    if test_rmse is None or test_rmse <= best_test or best is None:
        return state, (test_rmse if test_rmse is not None else best_test), None
    if not cfg.pipeline.stop_when_test_rises:
        return best, best_test, None
    if patience_spent(record["iteration"], best.iteration, cfg.pipeline.patience):
        log.info("test RMSE rose at iteration %d; keeping iteration %d", record["iteration"], best.iteration)
        return best, best_test, {"reason": "test RMSE rose", "iteration": record["iteration"],
                                 "best_iteration": best.iteration}
    log.info("test RMSE rose at iteration %d (best: iteration %d); going on (pipeline.patience=%d)",
             record["iteration"], best.iteration, cfg.pipeline.patience)
    return best, best_test, None


def _finished_geometry(cfg, stages: dict, capture: Capture, state: State, metrics: dict) -> State:
    """The kept ``state`` after the geometry stage's ``finish`` (on the training photos); when it
    moved the mesh, ``metrics["final"]`` records what it did and the photometric errors of the
    result as written (the iterations' records are of the mesh before it)."""
    stage = stages.get("geometry")
    if stage is None:
        return state
    tick = time.perf_counter()
    finished = stage.finish(capture.subset(capture.train), state)
    if finished is state or torch.equal(finished.vertices, state.vertices):
        return state
    errors = _photometric(finished, capture, cfg.progress)
    metrics["final"] = {"seconds": time.perf_counter() - tick, **_summarise_info(finished.info), **errors}
    log.info("geometry=%s finish: %s; test PSNR %s dB", stage.name,
             ", ".join(f"{key} {value}" for key, value in _summarise_info(finished.info).items()),
             "n/a" if errors.get("test_psnr_db") is None else f"{errors['test_psnr_db']:.2f}")
    return finished


def _finish(cfg, output: Path, start: RunStart, capture: Capture, state: State, metrics: dict,
            best: Optional[State], stopped: Optional[dict], seconds_total) -> dict:
    """Write the result (the best or the last state, ``pipeline.keep``), the plot, the config and
    fingerprint, and ``metrics.json`` last (it marks the run finished); returns the metrics."""
    from svflash.io.outputs import write_text_atomic
    from svflash.io.result import save_result
    from svflash.plots import plot_iterations

    if stopped is None:
        metrics["stopped"] = {"reason": "max_iterations", "iteration": state.iteration,
                              "best_iteration": (best or state).iteration}
    final = state if cfg.pipeline.keep == "last" or best is None else best
    final = _finished_geometry(cfg, start.stages, capture, final, metrics)
    metrics["best_iteration"] = final.iteration
    metrics["seconds_total"] = seconds_total()
    save_result(output, final)
    plot_iterations(metrics, output / "iterations.png", capture.units)
    _write_run_record(cfg, output, start)  # the config that made this result (a resume may have raised max_iterations)
    write_text_atomic(output / "metrics.json", json.dumps(json_ready(metrics), indent=1))  # last: marks it finished
    log.info("wrote %s (mesh.ply%s, metrics.json, config.yaml) in %.1f s", output,
             ", basis.json" if final.basis is not None else "", metrics["seconds_total"])
    return metrics
