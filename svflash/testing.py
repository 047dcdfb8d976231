"""A conformance suite for stage plugins, for svflash's own stages and third parties' alike.

    from svflash.testing import check_stage
    def test_my_stage():
        check_stage(MyStage)            # raises StageContractError naming the failed check

Checks (``CHECKS``, in order): the class is a registered-style ``Stage`` with a dataclass
``Config`` that round-trips through OmegaConf and declares in ``outputs`` what its kind must
set; ``prepare()`` called as the pipeline calls it (init stages; the others must not override
it); calling it returns a ``State``; it leaves its inputs untouched; it changes only the
``State`` fields it declares in ``outputs``; it keeps the device and dtype (float32 and
float64); it is deterministic with python's, numpy's and torch's generators seeded (``info``
timings, keys ending in ``seconds``, are not compared); its output keeps its kind's contract
(``svflash.contracts``: the README's "Stage contracts"). Failures raise
``StageContractError``, an ``AssertionError`` that ``python -O`` keeps.
"""
from __future__ import annotations

import atexit
import contextlib
import dataclasses
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
import torch

from svflash.stage import STATE_FIELDS, Stage
from svflash.types import Capture, Observations, State

__all__ = ["check_stage", "small_scene", "seed_everything", "CHECKS", "StageContractError"]


class StageContractError(AssertionError):
    """A stage broke the stage interface or its kind's contract (``svflash.contracts``).

    The message names the stage, the check and the ``State`` field and says what was wrong;
    ``stage``, ``check`` and ``field`` hold them ("" where unknown). A real exception, not an
    ``assert``: it is raised under ``python -O`` too.
    """

    def __init__(self, message: str, stage: str = "", check: str = "", field: str = ""):
        super().__init__(message)
        self.stage, self.check, self.field = stage, check, field


def _require(condition, message: str, field: str = "") -> None:
    """Raise ``StageContractError(message)`` unless ``condition``."""
    if not condition:
        raise StageContractError(message, field=field)


def small_scene(dtype=torch.float64, num_photos: int = 6, resolution: int = 48, num_basis: int = 2,
                directory: Optional[Path] = None) -> tuple[Capture, State]:
    """A tiny synthetic capture (rendered with the package's model) and its true state with
    observations. ``capture.source`` is ``directory``, which receives ``mesh.ply`` and the
    cameras as a COLMAP model (``sparse/0``), so init stages find their input and their
    ``prepare()`` finds poses (no photos are written). Without ``directory``, a temporary
    folder removed when the interpreter exits."""
    from svflash.io.result import save_mesh
    from svflash.render.observe import observe
    from svflash.render.shade import flash_light, render_view
    from svflash.synth import ground_truth_state, load_synth_mesh, orbit_cameras
    from svflash.types import Flash

    vertices, faces = load_synth_mesh("bumpy_sphere", 0.1, 3)
    truth = ground_truth_state(vertices, faces, num_basis, seed=0, dtype=torch.float64)
    cameras = orbit_cameras(num_photos, 0.35, resolution, 30.0, seed=0)
    flash = Flash(torch.tensor([[0.02, 0.0, 0.0]], dtype=torch.float64).expand(num_photos, 3).clone(),
                  torch.full((num_photos, 3), 0.06, dtype=torch.float64))
    blank = torch.zeros(num_photos, 3, resolution, resolution, dtype=torch.float64)
    directory = _folder_until_exit() if directory is None else Path(directory)
    save_mesh(directory / "mesh.ply", truth.vertices, truth.faces)
    _write_cameras(directory, num_photos, cameras)
    capture = Capture(names=tuple(f"view_{k:03d}.exr" for k in range(num_photos)), photos=blank,
                      masks=torch.ones(num_photos, resolution, resolution, dtype=torch.bool), cameras=cameras,
                      flash=flash, train=torch.ones(num_photos, dtype=torch.bool), units="m",
                      source=str(directory))
    photos, masks = [], []
    for k in range(num_photos):
        image, covered = render_view(truth, cameras.intrinsics[k], cameras.world_to_camera[k], resolution,
                                     resolution, flash_light(capture, k))
        photos.append(image)
        masks.append(covered)
    capture = dataclasses.replace(capture, photos=torch.stack(photos), masks=torch.stack(masks))
    truth = truth.replace(observations=observe(capture, truth.vertices, truth.faces))
    return capture.to(dtype=dtype), truth.to(dtype=dtype)


def _folder_until_exit() -> Path:
    """A new temporary folder, removed when the interpreter exits."""
    folder = tempfile.mkdtemp(prefix="svflash_check_")
    atexit.register(shutil.rmtree, folder, True)
    return Path(folder)


def _write_cameras(directory: Path, count: int, cameras) -> None:
    """``directory/sparse/0``: the ``count`` cameras as a COLMAP model (``view_000.exr``, ...)."""
    from svflash.io.colmap import write_model

    write_model(directory / "sparse" / "0", [f"view_{k:03d}.exr" for k in range(count)],
                cameras.intrinsics.cpu().numpy(), cameras.world_to_camera.cpu().numpy(), cameras.width,
                cameras.height)


def _tensors(value) -> List[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        return [value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [t for f in dataclasses.fields(value) for t in _tensors(getattr(value, f.name))]
    return []


def _cloned(value):
    """``value`` with every tensor in it (a tensor, or a dataclass's fields, nested) cloned, so
    that a stage under test cannot change the caller's scene, even in place."""
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: _cloned(getattr(value, f.name))
                                             for f in dataclasses.fields(value) if f.init})
    return value


def _snapshot(*objects) -> List[torch.Tensor]:
    return [t.detach().clone() for obj in objects for t in _tensors(obj)]


def _same(a, b) -> bool:
    if a is b:
        return True
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return a.shape == b.shape and a.dtype == b.dtype and bool(torch.equal(a, b))
    if isinstance(a, Observations) and isinstance(b, Observations):
        return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return a == b


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global generator and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _run(stage_cls, config, capture, state, seed: int = 0) -> State:
    seed_everything(seed)
    stage = stage_cls(config)
    return stage(capture, None if stage_cls.kind == "init" else state)


def check_config_round_trip(stage_cls, config, capture, state) -> None:
    from omegaconf import OmegaConf

    _require(dataclasses.is_dataclass(stage_cls.Config), "Config must be a dataclass")
    default = stage_cls.Config()
    structured = OmegaConf.to_object(OmegaConf.structured(default))
    _require(structured == default, f"Config does not round-trip through OmegaConf: {structured} != {default}")
    _require(stage_cls.Config(**dataclasses.asdict(default)) == default, "Config(**asdict(cfg)) != cfg")
    yaml_text = OmegaConf.to_yaml(OmegaConf.structured(default))
    reloaded = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(stage_cls.Config), OmegaConf.create(yaml_text)))
    _require(reloaded == default, "Config does not round-trip through YAML")


def check_interface(stage_cls, config, capture, state) -> None:
    from svflash.contracts import CONTRACTS
    from svflash.registry import KINDS

    _require(isinstance(stage_cls, type) and issubclass(stage_cls, Stage),
             f"{getattr(stage_cls, '__name__', stage_cls)} must subclass svflash.stage.Stage")
    _require(stage_cls.kind in KINDS, f"{stage_cls.__name__}.kind is {stage_cls.kind!r}; register it with @register")
    unknown = set(stage_cls.outputs) - set(STATE_FIELDS)
    _require(not unknown, f"outputs names fields State does not have: {sorted(unknown)}", "outputs")
    if stage_cls.kind != "init":
        missing = [name for name in CONTRACTS[stage_cls.kind].must_declare if name not in stage_cls.outputs]
        _require(not missing, f"outputs must name {', '.join(missing)}: a {stage_cls.kind} stage sets or changes "
                              f"{'them' if len(missing) > 1 else 'it'} (README, Stage contracts)", "outputs")


def _listing(folder: Path) -> Dict[str, tuple]:
    """Every file under ``folder`` -> (size, modification time in ns)."""
    return {str(path.relative_to(folder)): (path.stat().st_size, path.stat().st_mtime_ns)
            for path in sorted(folder.rglob("*")) if path.is_file()}


def check_prepare(stage_cls, config, capture, state) -> None:
    """An init stage's ``prepare(capture_dir, output_dir, cfg, progress)``, called as the pipeline
    calls it, returns an existing directory and writes nothing into the capture; the other
    kinds must not override ``prepare`` (the pipeline calls it for the init stage only)."""
    if stage_cls.kind != "init":
        _require(getattr(stage_cls.prepare, "__func__", None) is getattr(Stage.prepare, "__func__", None),
                 f"a {stage_cls.kind} stage must not override prepare(): the pipeline calls it only for the init "
                 "stage", "prepare")
        return
    source = Path(capture.source) if capture.source else None
    if source is None or not source.is_dir():
        raise ValueError(f"scene: capture.source={capture.source!r} must be the capture directory an init stage "
                         "reads (small_scene() makes one)")
    before = _listing(source)
    with tempfile.TemporaryDirectory(prefix="svflash_check_output_") as output:
        loaded = stage_cls.prepare(str(source), Path(output), stage_cls(config).cfg, False)
        _require(isinstance(loaded, (str, os.PathLike)) and Path(loaded).is_dir(),
                 f"prepare() must return the capture directory to load, got {loaded!r}", "prepare")
    _require(_listing(source) == before, f"prepare() changed files in the capture directory {source}; write "
                                         "under output_dir instead", "prepare")


def check_inputs_untouched(stage_cls, config, capture, state) -> None:
    before = _snapshot(capture, state)
    result = _run(stage_cls, config, capture, state)
    _require(isinstance(result, State), f"__call__ must return a State, got {type(result).__name__}")
    after = _tensors(capture) + _tensors(state)
    _require(len(before) == len(after), "the stage replaced tensors of its inputs")
    for index, (old, new) in enumerate(zip(before, after)):
        _require(torch.equal(old, new), f"the stage modified one of its input tensors in place (tensor #{index})")


def check_declared_outputs(stage_cls, config, capture, state) -> None:
    if stage_cls.kind == "init":
        return
    result = _run(stage_cls, config, capture, state)
    changed = [f for f in STATE_FIELDS if not _same(getattr(state, f), getattr(result, f))]
    undeclared = set(changed) - set(stage_cls.outputs) - {"info"}
    _require(not undeclared, f"the stage changed State fields it does not declare in `outputs`: {sorted(undeclared)}",
             ", ".join(sorted(undeclared)))


def check_device_and_dtype(stage_cls, config, capture, state) -> None:
    for dtype in (torch.float32, torch.float64):
        cast_capture, cast_state = capture.to(dtype=dtype), state.to(dtype=dtype)
        result = _run(stage_cls, config, cast_capture, cast_state)
        for name in STATE_FIELDS:
            for tensor in _tensors(getattr(result, name)):
                _require(tensor.device == cast_capture.device,
                         f"State.{name} on {tensor.device}, input on {cast_capture.device}", name)
                _require(not tensor.is_floating_point() or tensor.dtype == dtype,
                         f"a {dtype} input gave a {tensor.dtype} State.{name}", name)


def _without_timings(info: dict) -> dict:
    """``info`` without its timings (keys ending in ``seconds``), which no seed fixes."""
    return {key: value for key, value in info.items() if not str(key).endswith("seconds")}


def check_deterministic(stage_cls, config, capture, state) -> None:
    first = _run(stage_cls, config, capture, state, seed=0)
    second = _run(stage_cls, config, capture, state, seed=0)
    for name in STATE_FIELDS:
        a, b = getattr(first, name), getattr(second, name)
        if name == "info":
            a, b = _without_timings(a), _without_timings(b)
        _require(_same(a, b), f"two runs with seed 0 differ in State.{name}", name)


def check_contract(stage_cls, config, capture, state) -> None:
    """The output keeps the contract of the stage's kind (``svflash.contracts.contract_problems``)."""
    from svflash.contracts import contract_problems

    before = None if stage_cls.kind == "init" else state
    result = _run(stage_cls, config, capture, state)
    problems = contract_problems(stage_cls.kind, before, result, capture)
    if problems:
        text = "; ".join(f"State.{name} {what}" for name, what in problems)
        raise StageContractError(f"{text} (the {stage_cls.kind} contract: README, Stage contracts)",
                                 field=problems[0][0])


def check_finish(stage_cls, config, capture, state) -> None:
    """A geometry stage's ``finish`` on its own output returns a State that differs from it in
    ``vertices`` (finite, same count) and ``info`` only; the other kinds must not override it."""
    if stage_cls.kind != "geometry":
        _require(getattr(stage_cls, "finish", None) is Stage.finish,
                 f"a {stage_cls.kind} stage must not override finish(): the pipeline calls it only for the "
                 "geometry stage", "finish")
        return
    result = _run(stage_cls, config, capture, state)
    finished = stage_cls(config).finish(capture, result)
    _require(isinstance(finished, State), f"finish() must return a State, got {type(finished).__name__}", "finish")
    changed = [f for f in STATE_FIELDS if f not in ("vertices", "info")
               and not _same(getattr(result, f), getattr(finished, f))]
    _require(not changed, f"finish() changed {sorted(changed)}; it may move vertices only", ", ".join(changed))
    _require(finished.vertices.shape == result.vertices.shape and bool(torch.isfinite(finished.vertices).all()),
             "finish() must keep the vertex count and finite positions", "vertices")


CHECKS: Dict[str, Callable] = {
    "interface": check_interface,
    "config_round_trip": check_config_round_trip,
    "prepare": check_prepare,
    "inputs_untouched": check_inputs_untouched,
    "declared_outputs": check_declared_outputs,
    "device_and_dtype": check_device_and_dtype,
    "deterministic": check_deterministic,
    "contract": check_contract,
    "finish": check_finish,
}


def _label(stage_cls) -> str:
    name = getattr(stage_cls, "__name__", repr(stage_cls))
    kind, registered = getattr(stage_cls, "kind", ""), getattr(stage_cls, "name", "")
    return f"{name} ({kind}={registered})" if kind and registered else name


def check_stage(stage_cls: type, config=None, scene: Optional[tuple] = None, skip: tuple = ()) -> Dict[str, str]:
    """Run every conformance check on ``stage_cls``; raises ``StageContractError`` (an
    ``AssertionError``) on the first failure, naming the stage, the check, the field and what
    was wrong.

    Args:
        config: a ``stage_cls.Config`` instance (default config if None).
        scene: ``(capture, state)`` to run on (default: ``small_scene()`` in a temporary folder,
            removed before returning: the true state with observations; for an init stage,
            ``capture.source`` must be the capture directory it reads).
        skip: names of checks not to run (see ``CHECKS``).
    Returns:
        check name -> "passed" / "skipped".
    """
    unknown = sorted(set(skip) - set(CHECKS))
    if unknown:
        raise ValueError(f"skip={unknown}: no such check; checks: {', '.join(CHECKS)}")
    with contextlib.ExitStack() as stack:
        if scene is None:
            scene = small_scene(directory=Path(stack.enter_context(tempfile.TemporaryDirectory(
                prefix="svflash_check_"))))
        return _run_checks(stage_cls, config, scene, skip)


def _run_checks(stage_cls, config, scene: tuple, skip: tuple) -> Dict[str, str]:
    capture, state = scene
    config = stage_cls.Config() if config is None else config
    report = {}
    for name, check in CHECKS.items():
        if name in skip:
            report[name] = "skipped"
            continue
        try:                                        # each check on its own copy: the caller's scene stays as it was
            check(stage_cls, config, _cloned(capture), _cloned(state))
        except AssertionError as error:
            label = _label(stage_cls)
            raise StageContractError(f"{label} failed check {name!r}: {error}", label, name,
                                     getattr(error, "field", "")) from error
        report[name] = "passed"
    return report
