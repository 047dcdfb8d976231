"""A conformance suite for stage plugins, for svflash's own stages and third parties' alike.

    from svflash.testing import check_stage
    def test_my_stage():
        check_stage(MyStage)            # raises AssertionError naming the failed check

Checks: the class is a registered-style ``Stage`` with a dataclass ``Config`` that
round-trips through OmegaConf; calling it returns a ``State``; it leaves its inputs
untouched; it changes only the ``State`` fields it declares in ``outputs``; it keeps the
device and dtype (float32 and float64); it is deterministic under a fixed seed.
"""
from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Callable, Dict, List, Optional

import torch

from svflash.stage import STATE_FIELDS, Stage
from svflash.types import Capture, Observations, State

__all__ = ["check_stage", "small_scene", "CHECKS"]


def small_scene(dtype=torch.float64, num_photos: int = 6, resolution: int = 48, num_basis: int = 2,
                directory: Optional[Path] = None) -> tuple[Capture, State]:
    """A tiny synthetic capture (rendered with the package's model) and its true state with
    observations. ``capture.source`` is a directory holding ``mesh.ply`` (for init stages)."""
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
    directory = Path(tempfile.mkdtemp(prefix="svflash_check_")) if directory is None else directory
    save_mesh(directory / "mesh.ply", truth.vertices, truth.faces)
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


def _tensors(value) -> List[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        return [value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [t for f in dataclasses.fields(value) for t in _tensors(getattr(value, f.name))]
    return []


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


def _run(stage_cls, config, capture, state, seed: int = 0) -> State:
    torch.manual_seed(seed)
    stage = stage_cls(config)
    return stage(capture, None if stage_cls.kind == "init" else state)


def check_config_round_trip(stage_cls, config, capture, state) -> None:
    from omegaconf import OmegaConf

    assert dataclasses.is_dataclass(stage_cls.Config), "Config must be a dataclass"
    default = stage_cls.Config()
    structured = OmegaConf.to_object(OmegaConf.structured(default))
    assert structured == default, f"Config does not round-trip through OmegaConf: {structured} != {default}"
    assert stage_cls.Config(**dataclasses.asdict(default)) == default, "Config(**asdict(cfg)) != cfg"
    yaml_text = OmegaConf.to_yaml(OmegaConf.structured(default))
    reloaded = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(stage_cls.Config), OmegaConf.create(yaml_text)))
    assert reloaded == default, "Config does not round-trip through YAML"


def check_interface(stage_cls, config, capture, state) -> None:
    from svflash.registry import KINDS

    assert issubclass(stage_cls, Stage), f"{stage_cls.__name__} must subclass svflash.stage.Stage"
    assert stage_cls.kind in KINDS, f"{stage_cls.__name__}.kind is {stage_cls.kind!r}; register it with @register"
    unknown = set(stage_cls.outputs) - set(STATE_FIELDS)
    assert not unknown, f"outputs names fields State does not have: {sorted(unknown)}"


def check_inputs_untouched(stage_cls, config, capture, state) -> None:
    before = _snapshot(capture, state)
    result = _run(stage_cls, config, capture, state)
    assert isinstance(result, State), f"__call__ must return a State, got {type(result).__name__}"
    after = _tensors(capture) + _tensors(state)
    assert len(before) == len(after)
    for index, (old, new) in enumerate(zip(before, after)):
        assert torch.equal(old, new), f"the stage modified one of its input tensors in place (tensor #{index})"


def check_declared_outputs(stage_cls, config, capture, state) -> None:
    if stage_cls.kind == "init":
        return
    result = _run(stage_cls, config, capture, state)
    changed = [f for f in STATE_FIELDS if not _same(getattr(state, f), getattr(result, f))]
    undeclared = set(changed) - set(stage_cls.outputs) - {"info"}
    assert not undeclared, f"the stage changed State fields it does not declare in `outputs`: {sorted(undeclared)}"


def check_device_and_dtype(stage_cls, config, capture, state) -> None:
    for dtype in (torch.float32, torch.float64):
        cast_capture, cast_state = capture.to(dtype=dtype), state.to(dtype=dtype)
        result = _run(stage_cls, config, cast_capture, cast_state)
        for tensor in _tensors(result):
            assert tensor.device == cast_capture.device, f"output on {tensor.device}, input on {cast_capture.device}"
            if tensor.is_floating_point():
                assert tensor.dtype == dtype, f"a {dtype} input gave a {tensor.dtype} output"


def check_deterministic(stage_cls, config, capture, state) -> None:
    first = _run(stage_cls, config, capture, state, seed=0)
    second = _run(stage_cls, config, capture, state, seed=0)
    for name in STATE_FIELDS:
        assert _same(getattr(first, name), getattr(second, name)), f"two runs with seed 0 differ in State.{name}"


CHECKS: Dict[str, Callable] = {
    "interface": check_interface,
    "config_round_trip": check_config_round_trip,
    "inputs_untouched": check_inputs_untouched,
    "declared_outputs": check_declared_outputs,
    "device_and_dtype": check_device_and_dtype,
    "deterministic": check_deterministic,
}


def check_stage(stage_cls: type, config=None, scene: Optional[tuple] = None, skip: tuple = ()) -> Dict[str, str]:
    """Run every conformance check on ``stage_cls``; raises AssertionError on the first failure.

    Args:
        config: a ``stage_cls.Config`` instance (default config if None).
        scene: ``(capture, state)`` to run on (default: ``small_scene()``, the true state
            with observations; for an init stage, ``capture.source`` must hold its input).
        skip: names of checks not to run (see ``CHECKS``).
    Returns:
        check name -> "passed" / "skipped".
    """
    capture, state = small_scene() if scene is None else scene
    config = stage_cls.Config() if config is None else config
    report = {}
    for name, check in CHECKS.items():
        if name in skip:
            report[name] = "skipped"
            continue
        try:
            check(stage_cls, config, capture, state)
        except AssertionError as error:
            raise AssertionError(f"{stage_cls.__name__} failed check {name!r}: {error}") from error
        report[name] = "passed"
    return report
