"""The ``svflash`` command. Every subcommand takes Hydra-style ``key=value`` arguments.

    svflash run capture=DIR output=DIR [group=option] [key=value ...] [-m for sweeps]
    svflash render result=DIR (cameras=COLMAP_MODEL_DIR | turntable=N) [lights=JSON] [envmap=EXR] out=DIR [json=FILE]
    svflash synth out=DIR [mesh=bumpy_sphere|sphere|torus|twisted_box|FILE] [num_photos=24 ...]
    svflash plugins [KIND/NAME] [json=FILE]
    svflash export result=DIR format=exr|gltf|ply|all out=DIR
    svflash report result=DIR [out=FILE]
    svflash sweep-report DIR
    svflash check capture=DIR [json=FILE]
    svflash calibrate checkerboard=DIR balls=DIR ball_radius_mm=R [board=DIR] out=flash.yaml

Every command also takes ``progress=true|false`` (progress bars on or off) and ``json=FILE`` (a
JSON summary of what it did, written atomically): ``svflash.config.COMMON_KEYS``.

User mistakes (bad keys, values, files, paths that cannot be written) print one error naming
the key or file and exit 2; Ctrl-C prints one line and exits 130.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

from svflash.config import CommandOptions, output_path
from svflash.errors import some_of
from svflash.io.outputs import write_json_summary
from svflash.render import DEFAULT_SUPERSAMPLE

__all__ = ["main"]

COMMANDS = {
    "run": "run the configured reconstruction on a capture",
    "render": "render a result for COLMAP cameras or a turntable: flash, point, directional or env-map lights",
    "synth": "write a synthetic capture (with ground truth) in the capture format",
    "plugins": "list the registered stages, their distributions, and plugins that failed to load; "
               "plugins KIND/NAME: one stage's config keys (type, default, range, help) and its contract",
    "export": "export a result as textures (EXR), glTF 2.0 (.glb) and per-vertex PLY",
    "report": "write a self-contained HTML report of a finished run",
    "sweep-report": "tabulate and plot the jobs of a sweep (svflash run -m ...)",
    "check": "check a capture: photos, poses, exposures, saturation, flash SNR, specular coverage",
    "calibrate": "calibrate intrinsics and the flash position from checkerboard and chrome-ball photos",
}
# Commands implemented in their own modules: (module, function), imported only when used.
LAZY_HANDLERS = {
    "export": ("svflash.export.command", "command_export"),
    "report": ("svflash.report.command", "command_report"),
    "sweep-report": ("svflash.report.command", "command_sweep_report"),
    "check": ("svflash.check", "command_check"),
    "calibrate": ("svflash.calibrate.command", "command_calibrate"),
}
log = logging.getLogger("svflash")


def _fail(message: str) -> int:
    print(f"svflash: error: {message}", file=sys.stderr)
    return 2


def _usage() -> str:
    lines = ["usage: svflash COMMAND [key=value ...]", "", "commands:"]
    lines += [f"  {name:<13} {text}" for name, text in COMMANDS.items()]
    lines += ["", "`svflash run --help` shows the run config and its groups."]
    return "\n".join(lines)


def parse_options(schema: type, arguments: List[str], command: str):
    """Parse ``key=value`` arguments into a ``schema`` dataclass, strictly. A schema with
    ``progress`` (``svflash.config.CommandOptions``: every command's) has it applied here:
    ``progress=false`` switches every progress bar off for the command."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from svflash.config import COMMON_KEYS, ConfigError, validate_fields
    from svflash.progress import set_enabled

    keys = [f.name for f in dataclasses.fields(schema)]
    shown = ", ".join([k for k in keys if k not in COMMON_KEYS] + [k for k in COMMON_KEYS if k in keys])
    for argument in arguments:
        if "=" not in argument:
            raise ConfigError(f"`svflash {command}` takes key=value arguments, got {argument!r}; keys: {shown}")
        key = argument.split("=", 1)[0].lstrip("+")
        if key.split(".")[0] not in keys:
            raise ConfigError(f"unknown key {key!r} for `svflash {command}`; allowed keys: {shown}")
    base = OmegaConf.structured(schema)
    try:
        merged = OmegaConf.merge(base, OmegaConf.from_dotlist([a.lstrip("+") for a in arguments]))
        missing = [k for k in keys if OmegaConf.is_missing(merged, k)]
        if missing:
            raise ConfigError(f"`svflash {command}` needs {', '.join(f'{k}=...' for k in missing)}")
        options = OmegaConf.to_object(merged)
    except OmegaConfBaseException as error:
        raise ConfigError(_omegaconf_message(error)) from None
    validate_fields(options)
    if "progress" in keys:
        set_enabled(options.progress)
    return options


def _omegaconf_message(error) -> str:
    key = getattr(error, "full_key", None)
    text = str(error).splitlines()[0]
    return f"{key}: {text}" if key else text


# ----------------------------------------------------------------------------- run

def _split_run_arguments(arguments: List[str]):
    flags = [a for a in arguments if a.startswith("-")]
    overrides = [a for a in arguments if not a.startswith("-")]
    return flags, overrides


def _allowed_keys(cfg, dotted: str) -> str:
    from omegaconf import OmegaConf

    parent = ".".join(dotted.split(".")[:-1])
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if node is None or not OmegaConf.is_dict(node):
        return ""
    return ", ".join(str(k) for k in node.keys())


def _compose(overrides: List[str], with_hydra: bool = False):
    """The run config for ``overrides`` (with its ``hydra`` node when ``with_hydra``)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="svflash_configs", version_base=None):
        return compose(config_name="config", overrides=overrides, return_hydra_config=with_hydra)


def _sweep_variants(overrides: List[str]) -> List[List[str]]:
    """Override lists that together try every value of every sweep once."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(overrides)
    first = []
    sweeps = []
    for override in parsed:
        if override.is_sweep_override():
            values = [str(v) for v in override.sweep_string_iterator()]
            first.append(f"{override.get_key_element()}={values[0]}")
            sweeps.append((len(first) - 1, override.get_key_element(), values))
        else:
            first.append(override.input_line)
    variants = [first]
    for position, key, values in sweeps:
        for value in values[1:]:
            variant = list(first)
            variant[position] = f"{key}={value}"
            variants.append(variant)
    return variants


def validate_run_overrides(overrides: List[str]) -> list:
    """Compose and check the run config for every sweep value, before any work; the composed
    configs, one per variant (the first is the single run's)."""
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from svflash.config import ConfigError, RunConfig, register_configs, stage_from_config, validate_fields
    from svflash.registry import KINDS

    register_configs()
    plain = [o for o in overrides if not o.lstrip("+~").startswith("hydra")]
    try:
        variants = _sweep_variants(plain)
    except HydraException as error:
        raise ConfigError(f"cannot parse the overrides: {error}") from None
    composed = []
    for variant in variants:
        try:
            cfg = _compose(variant)
        except (HydraException, OmegaConfBaseException) as error:
            raise ConfigError(_explain_compose_error(error, variant)) from None
        for key in ("capture", "output"):
            if OmegaConf.is_missing(cfg, key):
                raise ConfigError(f"{key}=DIR is required (e.g. `svflash run capture=CAPTURE_DIR output=OUT_DIR`)")
        if not Path(cfg.capture).is_dir():
            raise ConfigError(f"capture={cfg.capture}: no such directory")
        root = OmegaConf.to_container(cfg, resolve=True)
        groups = {kind: root.pop(kind) for kind in KINDS}
        try:
            options = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(RunConfig), root))
        except OmegaConfBaseException as error:
            raise ConfigError(_explain_compose_error(error, variant)) from None
        validate_fields(options)
        for kind in KINDS:
            stage_from_config(kind, groups[kind])
        composed.append(cfg)
    return composed


def _explain_compose_error(error, overrides: List[str]) -> str:
    """One line naming the key or group and what is allowed there."""
    import re

    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    unknown_key = (ConfigKeyError, ConfigAttributeError)
    text = str(error)
    cause = error
    while cause.__cause__ is not None and not isinstance(cause, unknown_key):
        cause = cause.__cause__
    missing_option = re.search(r"Could not find '([^'/]+)/([^']+)'", text)
    if missing_option:
        group, option = missing_option.groups()
        from svflash import registry
        from svflash.config import SKIP
        available = ([SKIP] if group not in ("init", "observe") else []) + \
            [info.name for info in registry.list_stages(group)]
        return f"{group}={option}: no such option; available for {group}: {', '.join(available)}" + \
            registry.failure_hint()
    key = getattr(cause, "full_key", None)
    if isinstance(cause, unknown_key) and key:
        return _unknown_key_message(key, overrides)
    message = str(cause).splitlines()[0] if str(cause) else text.splitlines()[0]
    return f"{key}: {message}" if key else " ".join(text.split())


def _unknown_key_message(key: str, overrides: List[str]) -> str:
    kept = [o for o in overrides if o.lstrip("+~").split("=")[0] != key]
    try:
        allowed = _allowed_keys(_compose(kept), key)
    except Exception:
        allowed = ""
    hint = f"; allowed keys there: {allowed}" if allowed else ""
    return f"unknown config key {key!r}{hint}"


# Single runs are checked (and their capture loaded) before Hydra starts, so a refused run
# leaves its output folder as it was; the job takes that check's result from here.
_CHECKED_RUNS: dict = {}
SWEEP_FAILURES = "SVFLASH_SWEEP_FAILURES"  # a folder where sweep jobs that fail leave their message


def hydra_override(argument: str) -> str:
    """``key=value`` in Hydra's override grammar: a value it cannot read unquoted (a path with
    a space or a non-ASCII letter) is quoted, so `run` takes the paths `render` and `check` take."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    if argument.startswith("-") or "=" not in argument:
        return argument
    parser = OverridesParser.create()
    key, value = argument.split("=", 1)
    for candidate in [argument] + [f"{key}={quote}{value}{quote}" for quote in ("'", '"') if quote not in value]:
        try:
            parser.parse_override(candidate)
            return candidate
        except HydraException:
            continue
    return argument


def _is_multirun(flags: List[str], overrides: List[str]) -> bool:
    """Whether `svflash run` sweeps: ``-m``, or a config (an experiment) that sets hydra.mode."""
    return "-m" in flags or "--multirun" in flags or str(_compose(overrides, with_hydra=True).hydra.mode) == "MULTIRUN"


def _run_job(cfg) -> Optional[float]:
    """The Hydra task: run one job; returns its best test RMSE (for sweepers). A user error
    stops a single run (exit 2); in a sweep it is reported and the other jobs go on."""
    import os

    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    from svflash.errors import InterruptWatch, UserError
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
    raise SystemExit(_interrupted("run")) from None


def _run_help(overrides: List[str]) -> str:
    """What ``svflash run --help`` adds to Hydra's help: every key of the run config and of the
    stage each group selects (after ``overrides``) with its type, default, allowed values and
    help text ("" when the overrides do not compose: Hydra's help then says why)."""
    from svflash import registry
    from svflash.config import SKIP, RunConfig
    from svflash.fieldhelp import format_field_docs

    try:
        cfg = _compose([o for o in overrides if not o.lstrip("+~").startswith("hydra")])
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
        return _fail(f"{len(messages)} sweep jobs failed (the others ran): {some_of(messages, 3, '; ')}")
    return 0


# -------------------------------------------------------------------------- render

@dataclass
class RenderOptions(CommandOptions):
    result: str = "???"
    cameras: str = ""
    out: str = output_path("dir", "???")
    lights: str = ""
    flash: str = ""
    envmap: str = ""
    envmap_scale: float = dataclasses.field(default=1.0, metadata={"range": (0.0, None)})
    envmap_rotation_deg: float = 0.0
    up: List[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 1.0],
                                        metadata={"length": 3, "range": (None, None)})
    samples: int = dataclasses.field(default=64, metadata={"range": (1, 1 << 16)})
    supersample: int = dataclasses.field(default=DEFAULT_SUPERSAMPLE, metadata={"range": (1, 8)})
    sampling: str = dataclasses.field(default="envmap", metadata={"choices": ("envmap", "mis")})
    shadows: bool = True
    background: bool = False
    seed: int = 0
    turntable: int = dataclasses.field(default=0, metadata={"range": (0, 10000)})
    elevation_deg: float = dataclasses.field(default=20.0, metadata={"range": (-89.0, 89.0)})
    fov_deg: float = dataclasses.field(default=30.0, metadata={"range": (1.0, 170.0)})
    resolution: int = dataclasses.field(default=256, metadata={"range": (8, 8192)})
    gif: bool = True
    fps: float = dataclasses.field(default=12.0, metadata={"range": (0.1, 100.0)})
    device: str = "auto"
    dtype: str = "float32"
    png: bool = True
    exposure: float = dataclasses.field(default=1.0, metadata={"range": (0.0, None)})


def _read_lights(path: str, dtype, device) -> tuple[dict, list]:
    """A lights file: per-image point lights ``{name: {position, intensity}}`` (returned
    first, as name -> PointLight) or a scene ``{"lights": [...]}`` for every view (returned
    second, the raw entries). Every entry is checked here, before any view is rendered."""
    from svflash.config import ConfigError
    from svflash.render.relight import point_lights_from_json

    file = Path(path)
    try:
        data = json.loads(file.read_text())
    except FileNotFoundError:
        raise ConfigError(f"lights={path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"lights={path}: not valid JSON ({error})") from None
    if isinstance(data, dict) and isinstance(data.get("lights"), list):
        return {}, data["lights"]
    if not isinstance(data, dict):
        raise ConfigError(f"lights={path}: must map image names to {{\"position\": [x,y,z], \"intensity\": [r,g,b]}} "
                          "or be a scene file {\"lights\": [{\"type\": \"point\"|\"directional\"|\"envmap\", ...}]}")
    return point_lights_from_json(data, path, dtype, device), []


def _light_keys(name: str) -> tuple:
    """The lights-file names that mean image ``name``: itself, ``<stem>.exr`` and ``<stem>``."""
    stem = Path(name).stem
    return name, f"{stem}.exr", stem


def _light_for(lights: dict, name: str):
    return next((lights[key] for key in _light_keys(name) if key in lights), None)


def _unmatched_lights(lights: dict, names: List[str]) -> List[str]:
    """Names of a per-image lights file that match no view (a typo lights nothing)."""
    known = {key for name in names for key in _light_keys(name)}
    return [name for name in lights if name not in known]


def command_render(arguments: List[str]) -> int:
    import torch

    from svflash.config import ConfigError
    from svflash.io.capture import read_flash
    from svflash.io.colmap import read_model
    from svflash.io.images import write_exr, write_png
    from svflash.io.result import load_result
    from svflash.pipeline import resolve_device
    from svflash.progress import progress_bar
    from svflash.render.rasterize import Rasterizer
    from svflash.render.relight import ShadowCaster, headlight, lights_from_json, load_envmap, render_relit
    from svflash.render.shade import PointLight, render_view
    from svflash.render.turntable import turntable_views, write_gif

    options = parse_options(RenderOptions, arguments, "render")
    if len(options.up) != 3 or not any(options.up):
        raise ConfigError(f"up={options.up}: give a non-zero axis [x, y, z]")
    if bool(options.cameras) == bool(options.turntable):
        raise ConfigError("`svflash render` needs cameras=COLMAP_MODEL_DIR or turntable=N (frames orbiting the "
                          "object), one of the two")
    device = resolve_device(options.device)
    dtype = getattr(torch, options.dtype)
    state, _ = load_result(options.result, dtype=dtype, device=device)
    if state.basis is None:
        raise ConfigError(f"result={options.result}: has no basis.json and no weights; `svflash render` needs a "
                          "result with reflectance (a run with the brdf and weights stages)")
    if options.turntable:
        views, model_dir = turntable_views(state.vertices, options.turntable, options.resolution,
                                           options.elevation_deg, options.fov_deg, options.up, dtype, device), None
    else:
        model_dir = Path(options.cameras)
        views = [(name, torch.as_tensor(pose.intrinsics, dtype=dtype, device=device),
                  torch.as_tensor(pose.world_to_camera, dtype=dtype, device=device), pose.width, pose.height)
                 for name, pose in sorted(read_model(model_dir).items())]
    per_image, scene = _read_lights(options.lights, dtype, device) if options.lights else ({}, [])
    unmatched = _unmatched_lights(per_image, [name for name, *_ in views])
    if unmatched:
        log.warning("lights=%s: %s match no camera's image name; those lights are not used", options.lights,
                    some_of(unmatched))
    scene_lights = lights_from_json(scene, options.lights, dtype, device, options.up) if scene else []
    if options.envmap:
        scene_lights.append(load_envmap(options.envmap, options.envmap_scale, options.envmap_rotation_deg,
                                        options.up, dtype, device))
    flash = None
    if not scene_lights and model_dir is not None and len(per_image) < len(views):
        flash_file = Path(options.flash) if options.flash else _find_flash_yaml(model_dir)
        if flash_file is None:
            raise ConfigError(f"no lights given and no flash.yaml found above {model_dir}; pass flash=FILE, "
                              "lights=JSON or envmap=FILE")
        flash = read_flash(flash_file)
    relit = bool(scene_lights) or model_dir is None
    caster = ShadowCaster(state.vertices, state.faces) if options.shadows else False  # every light's shadows
    samplers = {}
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    written, previews = [], []
    sizes = {(width, height) for _, _, _, width, height in views}
    rasterizers = {}
    try:
        for index, (name, intrinsics, world_to_camera, width, height) in enumerate(progress_bar(views, "rendering")):
            size = (width * options.supersample, height * options.supersample)
            if size not in rasterizers:
                rasterizers[size] = Rasterizer(state.vertices, state.faces, *size)
            if relit:
                lights = scene_lights or [headlight(world_to_camera, state.vertices, state.basis.shape[1])]
                image, _ = render_relit(state, intrinsics, world_to_camera, width, height, lights, options.samples,
                                        caster, options.seed + index, rasterizers[size], options.background,
                                        samplers=samplers, sampling=options.sampling,
                                        progress=len(views) == 1, supersample=options.supersample)
            else:
                light = _light_for(per_image, name)
                if light is None:
                    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
                    local = torch.as_tensor(flash["position"], dtype=dtype, device=device)
                    position = rotation.T @ (local - translation)
                    light = PointLight(position, torch.as_tensor(flash["intensity"], dtype=dtype, device=device))
                image, _ = render_view(state, intrinsics, world_to_camera, width, height, light,
                                       rasterizer=rasterizers[size], supersample=options.supersample,
                                       shadows=caster or None)
            array = image.permute(1, 2, 0).cpu().numpy()
            stem = Path(name).stem
            write_exr(out / f"{stem}.exr", array)
            if options.png or (model_dir is None and options.gif):
                write_png(out / "preview" / f"{stem}.png", array, exposure=options.exposure)
                previews.append(out / "preview" / f"{stem}.png")
            written.append(f"{stem}.exr")
    finally:
        for raster in rasterizers.values():
            raster.close()
    summary = {"out": str(out), "images": written, "sizes": sorted(sizes)}
    if model_dir is None and options.gif:
        write_gif(out / "turntable.gif", previews, options.fps)
        summary["gif"] = str(out / "turntable.gif")
    print(f"rendered {len(written)} views into {out}")
    write_json_summary(options.json, summary)
    return 0


def _find_flash_yaml(model_dir: Path) -> Optional[Path]:
    for parent in [model_dir, *model_dir.resolve().parents][:4]:
        if (parent / "flash.yaml").is_file():
            return parent / "flash.yaml"
    return None


# --------------------------------------------------------------------------- synth

def command_synth(arguments: List[str]) -> int:
    from svflash.synth import SynthOptions, make_capture

    options = parse_options(SynthOptions, arguments, "synth")
    summary = make_capture(options, progress=options.progress)
    print(f"wrote a synthetic capture of {summary['photos']} photos ({summary['vertices']} vertices) "
          f"to {summary['out']}; ground truth in {summary['out']}/ground_truth")
    write_json_summary(options.json, summary)
    return 0


# ------------------------------------------------------------------------- plugins

@dataclass
class PluginsOptions(CommandOptions):
    """Options of ``svflash plugins [KIND/NAME]``: only the common ones (json=FILE: the table, or
    the one stage's description, as JSON). ``KIND/NAME`` (or ``KIND=NAME``, or ``NAME`` when one
    kind has it) describes one stage: its config keys and its kind's contract."""


def _stage_selection(arguments: List[str]) -> tuple:
    """``(stage names, the other arguments)``: a word without ``=``, or ``KIND=NAME`` with a
    stage kind as key, names a stage; the rest are ``PluginsOptions`` keys."""
    from svflash.registry import KINDS

    names = [a for a in arguments if "=" not in a or a.split("=", 1)[0] in KINDS]
    return names, [a for a in arguments if a not in names]


def stage_description(info) -> tuple:
    """``(lines, summary)`` of ``svflash plugins KIND/NAME``: the stage's doc, config keys (type,
    default, allowed values, help) and its kind's contract; the summary is for json=FILE."""
    import inspect

    from svflash.contracts import CONTRACTS, describe_contract, kind_rules
    from svflash.fieldhelp import field_docs, format_field_docs

    contract = CONTRACTS[info.kind]
    lines = [f"{info.kind}/{info.name}  (from {info.source})"]
    lines += [f"  {line}".rstrip() for line in inspect.cleandoc(info.cls.__doc__ or "").splitlines()]
    lines += ["", f"select it: svflash run {info.kind}={info.name} [{info.kind}.KEY=VALUE ...]",
              f"outputs (the State fields it may change): {', '.join(info.cls.outputs) or 'none'}"]
    keys = format_field_docs(info.cls.Config, info.kind)
    lines += ["", "config keys:", *(keys or ["  (none)"]), "", f"contract of a {info.kind} stage "
              "(README, Stage contracts; checked by svflash.testing.check_stage):", *describe_contract(info.kind)]
    summary = {"kind": info.kind, "name": info.name, "distribution": info.distribution, "source": info.source,
               "summary": info.summary, "outputs": list(info.cls.outputs),
               "config": [dataclasses.asdict(doc) for doc in field_docs(info.cls.Config, info.kind)],
               "contract": {"needs": list(contract.needs), "produces": list(contract.produces),
                            "rules": [{"field": r.field, "text": r.text} for r in kind_rules(info.kind)],
                            "note": contract.note}}
    return lines, summary


def command_plugins(arguments: List[str]) -> int:
    from svflash import registry
    from svflash.config import ConfigError

    names, arguments = _stage_selection(arguments)
    options = parse_options(PluginsOptions, arguments, "plugins")
    if len(names) > 1:
        raise ConfigError(f"`svflash plugins` describes one stage at a time, got {', '.join(names)}; "
                          "e.g. `svflash plugins geometry/nehab`")
    if names:
        lines, summary = stage_description(registry.find_stage(names[0]))
        print("\n".join(lines))
        write_json_summary(options.json, summary)
        return 0
    stages = registry.list_stages()
    failures = registry.failed_plugins()
    conflicts = registry.conflicts()
    rows = [("KIND", "NAME", "DISTRIBUTION", "DESCRIPTION")]
    rows += [(s.kind, s.name, s.distribution, s.summary) for s in stages]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for row in rows:
        print("  ".join(value.ljust(width) for value, width in zip(row[:3], widths)) + "  " + row[3])
    for (kind, name), sources in conflicts.items():
        print(f"\nconflict: {kind}={name} is registered by {' and by '.join(sources)}")
    for failure in failures:
        print(f"\nplugin {failure.entry_point!r} from {failure.distribution} failed to load: {failure.error}")
    write_json_summary(options.json, {
        "stages": [{"kind": s.kind, "name": s.name, "distribution": s.distribution, "source": s.source,
                    "summary": s.summary} for s in stages],
        "failed": [{"entry_point": f.entry_point, "distribution": f.distribution, "error": f.error}
                   for f in failures],
        "conflicts": [{"kind": k, "name": n, "sources": s} for (k, n), s in conflicts.items()]})
    return 0


def _lazy_handler(module: str, function: str):
    def handler(arguments: List[str]) -> int:
        import importlib

        return getattr(importlib.import_module(module), function)(arguments)
    return handler


HANDLERS = {"run": command_run, "render": command_render, "synth": command_synth, "plugins": command_plugins,
            **{name: _lazy_handler(*target) for name, target in LAZY_HANDLERS.items()}}


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    command, arguments = argv[0], argv[1:]
    if command not in HANDLERS:
        return _fail(f"unknown command {command!r}; commands: {', '.join(COMMANDS)}")
    if command != "run" and any(a in ("-h", "--help") for a in arguments):
        print(f"svflash {command}: {COMMANDS[command]}\n{__doc__}")
        return 0
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s] %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    from svflash.errors import InterruptWatch, UserError
    from svflash.io.outputs import describe_os_error
    from svflash.progress import kept_setting

    watch = InterruptWatch()  # every command: a Ctrl-C inside a C call (OpenGL via ctypes) is another exception
    try:
        with watch, kept_setting():  # progress=false holds for this command only
            return HANDLERS[command](arguments)
    except KeyboardInterrupt:
        return _interrupted(command)
    except UserError as error:
        return _interrupted(command) if watch.seen else _fail(str(error))
    except OSError as error:  # a path that cannot be written or read (full disk, read-only, ...)
        return _interrupted(command) if watch.seen else _fail(describe_os_error(error))
    except SystemExit as stop:  # a run's job has said its one line already (exit 2 or 130)
        if isinstance(stop.code, int) and not isinstance(stop.code, bool):
            return stop.code
        raise
    except Exception:
        if not watch.seen:
            raise
        return _interrupted(command)


def _interrupted(command: str) -> int:
    """A command the user interrupted: its one line on stderr, exit status 130."""
    from svflash.errors import INTERRUPTED

    print(f"svflash: {INTERRUPTED if command == 'run' else 'interrupted'}", file=sys.stderr)
    return 130


if __name__ == "__main__":
    sys.exit(main())
