"""Structured configs, the Hydra ConfigStore, and checks that run before any work.

The run config has one group per stage kind (``init``, ``observe``, ``brdf``, ``weights``,
``normals``, ``geometry``). Each registered stage becomes the group option of its name; its
node is the stage's ``Config`` dataclass plus a ``name`` key, so plugins need no YAML and
unknown keys and wrong types are refused by OmegaConf. Ranges and choices come from field
metadata (``field(default=1.0, metadata={"range": (0.1, 4.0)})``) and are checked by
``validate_fields``. ``none`` is the option that skips a kind.

Also here: ``parse_options`` (a command's ``key=value`` arguments into its options dataclass)
and the run config's composition and checks (``compose_run``, ``validate_run_overrides``),
which the commands (``svflash.commands``) and the library (``svflash.api``) share.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

from svflash.errors import UserError
from svflash.registry import KINDS

__all__ = ["ConfigError", "PipelineConfig", "RunConfig", "CommandOptions", "COMMON_KEYS", "SKIP",
           "validate_fields", "register_configs", "stage_config", "choices", "value_range", "output_path", "switch",
           "allowed_range", "parse_options", "omegaconf_message", "compose_run", "sweep_variants",
           "validate_run_overrides", "hydra_override"]

SKIP = "none"
OPTIONAL_KINDS = ("brdf", "weights", "normals", "geometry")
LOOP_KINDS = KINDS[1:]  # the kinds an iteration may run (init runs once, before the loop)


class ConfigError(UserError, ValueError):
    """A config key has a wrong value; the message names the key and what is allowed."""


def choices(*allowed, default=None, help: str = ""):
    """A dataclass field restricted to ``allowed`` values."""
    return field(default=allowed[0] if default is None else default,
                 metadata={"choices": tuple(allowed), "help": help})


def value_range(default, low=None, high=None, help: str = "", below=None):
    """A numeric dataclass field restricted to ``[low, high]`` (None = unbounded), and to
    values ``< below`` when given (an open upper end)."""
    metadata = {"range": (low, high), "help": help}
    if below is not None:
        metadata["below"] = below
    return field(default=default, metadata=metadata)


def switch(default: bool, help: str = ""):
    """A true/false dataclass field with its ``help`` text (shown by ``svflash plugins KIND/NAME``)."""
    return field(default=bool(default), metadata={"help": help})


def output_path(kind: str = "file", default: str = "", help: str = ""):
    """A path field naming an output ``kind`` ``"file"`` or ``"dir"``, checked to be writable
    before any work (``""``: not given)."""
    return field(default=default, metadata={"output": kind, "help": help})


def _describe_range(low, high, below=None) -> str:
    if below is not None:
        return " and ".join(([f">= {low}"] if low is not None else []) + [f"< {below}"])
    if low is not None and high is not None:
        return f"between {low} and {high}"
    return f">= {low}" if low is not None else f"<= {high}"


def validate_fields(cfg: Any, prefix: str = "") -> None:
    """Check ranges, choices, types and output paths of a config dataclass instance (recursively).

    Field metadata: ``choices``; ``item_choices`` (the values a list's elements may take);
    ``range`` ``(low, high)`` inclusive, None = unbounded (a list's every element); ``below``
    (an exclusive upper bound, with ``range``); ``positive``
    (> 0, a list's every element); ``length``, ``min_length`` (of a list);
    ``output`` ``"file"`` or ``"dir"``: a path that must be writable (checked before any work,
    nothing is created; ``""`` means not given)."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        key = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            validate_fields(value, key)
            continue
        allowed = f.metadata.get("choices")
        if allowed is not None and value not in allowed:
            raise ConfigError(f"{key}={value!r} is not allowed; choose one of: {', '.join(map(str, allowed))}")
        each = f.metadata.get("item_choices")
        unknown = [item for item in (value or []) if item not in each] if each is not None else []
        if unknown:
            raise ConfigError(f"{key}: {unknown[0]!r} is not allowed; use some of: {', '.join(map(str, each or ()))}")
        _check_type(key, value, hints.get(f.name), f.metadata)
        _check_values(key, value, f.metadata)
        kind = f.metadata.get("output")
        if kind and value:
            from svflash.io.outputs import check_output_path
            problem = check_output_path(value, kind, key)
            if problem:
                raise ConfigError(problem)


def allowed_range(metadata) -> str:
    """The field's ``range`` / ``below`` in words (``">= 0.0 and < 0.5"``), or "" without bounds."""
    low, high = metadata.get("range") or (None, None)
    below = metadata.get("below")
    if low is None and high is None and below is None:
        return ""
    return _describe_range(low, high, below)


def _check_values(key: str, value, metadata) -> None:
    """``range``, ``positive`` and ``length`` of a number or of every number of a list."""
    items = list(value) if isinstance(value, (list, tuple)) else [value]
    length = metadata.get("length")
    if length is not None and len(items) != length:
        raise ConfigError(f"{key}={value!r} must be a list of {length} numbers")
    if len(items) < metadata.get("min_length", 0):
        raise ConfigError(f"{key}={value!r} must hold at least {metadata['min_length']} value")
    bounds = metadata.get("range")
    positive = metadata.get("positive")
    subject = "every value" if isinstance(value, (list, tuple)) else "it"
    for item in items:
        if item is None or (bounds is None and not positive):
            continue
        if isinstance(item, bool) or not isinstance(item, (int, float)):
            raise ConfigError(f"{key}={value!r} must hold numbers")
        if not math.isfinite(item):
            raise ConfigError(f"{key}={value!r} must be finite")
        if positive and not item > 0:
            raise ConfigError(f"{key}={value!r} is out of range; {subject} must be > 0")
        if bounds is not None:
            low, high = bounds
            below = metadata.get("below")
            if (low is not None and item < low) or (high is not None and item > high) \
                    or (below is not None and not item < below):
                raise ConfigError(f"{key}={value!r} is out of range; {subject} must be "
                                  f"{_describe_range(low, high, below)}")


def _check_type(key: str, value, hint, metadata=None) -> None:
    if hint is None or value is None:
        return
    origin = typing.get_origin(hint)
    if origin is typing.Union:
        return
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        if hint is float and isinstance(value, int) and not isinstance(value, bool):
            return
        allowed = allowed_range(metadata or {})
        raise ConfigError(f"{key}={value!r} must be of type {hint.__name__}" + (f", {allowed}" if allowed else ""))


PROGRESS_HELP = "progress bars on (true) or off (false)"
JSON_HELP = "write a JSON summary of what the command did to FILE (atomically)"
COMMON_KEYS = ("progress", "json")  # what every command takes, with the same meaning


@dataclass
class CommandOptions:
    """The options every command takes (``COMMON_KEYS``): the base of the commands' option
    dataclasses. ``progress`` switches every progress bar on or off (``parse_options``
    applies it); ``json`` names a file the command writes its summary to (``""``: none)."""
    progress: bool = field(default=True, metadata={"help": PROGRESS_HELP})
    json: str = output_path("file", help=JSON_HELP)


@dataclass
class PipelineConfig:
    """How the stages are run."""
    stages: List[str] = field(default_factory=lambda: ["observe", "brdf", "weights", "normals", "geometry"],
                              metadata={"item_choices": LOOP_KINDS,
                                        "help": "the stage kinds of one iteration, in order"})
    max_iterations: int = value_range(3, 1, 1000, help="alternation iterations at most")
    test_fraction: float = value_range(0.1, 0.0, 0.9, help="fraction of photos held out")
    split_seed: int = 0
    stop_when_test_rises: bool = True
    patience: int = value_range(1, 1, 100, help="stop after this many iterations in a row without a new best "
                                                "test RMSE (1: at the first rise, METHOD.md's rule)")
    keep: str = choices("best", "last", help="the result written: the iteration of lowest test RMSE, or the last")
    resume: bool = True
    check_init_silhouettes: bool = switch(True, help="refuse a start mesh from a file (init=mesh, or init=auto with "
                                                     "the capture's mesh) whose silhouettes do not match the masks: "
                                                     "a mesh in another frame, or photos with wrong poses")
    max_photo_memory_gb: float = value_range(1.0, 0.0, None, help="photos (with their confidences) larger than "
                                             "this stay in files under cache_dir, read one at a time; 0: always")
    cache_dir: str = field(default="", metadata={"help": "where those files go (empty: the system's temporary "
                                                          "folder, TMPDIR); removed when the run ends"})


# Root config keys that name a file or folder: config.yaml stores them absolute (svflash.pipeline's
# stored_config), and a sweep passes them to its jobs absolute (they may run in another folder).
PATH_KEYS = ("capture", "output", "json")


@dataclass
class RunConfig:
    """The root config of ``svflash run``."""
    capture: str = "???"
    output: str = field(default="???", metadata={"output": "dir"})
    device: str = choices("auto", "cpu", "cuda")
    dtype: str = choices("float32", "float64")
    seed: int = 0
    progress: bool = field(default=True, metadata={"help": PROGRESS_HELP})
    json: str = output_path("file", help=JSON_HELP)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    init: Any = None
    observe: Any = None
    brdf: Any = None
    weights: Any = None
    normals: Any = None
    geometry: Any = None


@dataclass
class Disabled:
    """Skip this kind of stage."""
    name: str = SKIP


def stage_config(stage_cls: Any) -> type:
    """The group-option dataclass of a stage class (a ``svflash.stage.Stage`` subclass): its
    ``Config`` plus ``name``."""
    base = stage_cls.Config
    if "name" in {f.name for f in dataclasses.fields(base)}:
        raise ConfigError(f"{base.__qualname__} must not define a field called 'name'")
    return dataclasses.make_dataclass(
        f"{base.__name__}Option", [("name", str, field(default=stage_cls.name))], bases=(base,))


def register_configs() -> None:
    """Fill Hydra's ConfigStore with the schema and one option per registered stage."""
    from hydra.core.config_store import ConfigStore

    from svflash import registry

    store = ConfigStore.instance()
    store.store(name="svflash_schema", node=RunConfig)
    for kind in OPTIONAL_KINDS:
        store.store(group=kind, name=SKIP, node=Disabled)
    for info in registry.list_stages():
        store.store(group=info.kind, name=info.name, node=stage_config(info.cls))


def stage_from_config(kind: str, node) -> Optional[object]:
    """Instantiate the stage selected by a composed group node (None for ``none``)."""
    from omegaconf import OmegaConf

    from svflash import registry

    if node is None:
        raise ConfigError(f"no {kind} stage selected; add {kind}=NAME")
    container = OmegaConf.to_container(node, resolve=True) if not isinstance(node, dict) else node
    if not isinstance(container, dict):
        raise ConfigError(f"{kind}: expected a group of keys (name plus the stage's config), got {container!r}")
    values: Dict[str, Any] = {str(key): value for key, value in container.items()}
    name = values.pop("name", None)
    if name == SKIP:
        return None
    cls: Any = registry.get_stage(kind, name)
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls.Config)})
    if unknown:
        allowed = ", ".join([f.name for f in dataclasses.fields(cls.Config)] + ["name"])
        raise ConfigError(f"unknown config key '{kind}.{unknown[0]}'; allowed keys there: {allowed}")
    config = cls.Config(**values)
    validate_fields(config, kind)
    return cls(config)


# ------------------------------------------------------------------ option parsing

def parse_options(schema: type, arguments: List[str], command: str):
    """Parse ``key=value`` arguments into a ``schema`` dataclass, strictly. A schema with
    ``progress`` (``svflash.config.CommandOptions``: every command's) has it applied here:
    ``progress=false`` switches every progress bar off for the command."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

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
        options: Any = OmegaConf.to_object(merged)
    except OmegaConfBaseException as error:
        raise ConfigError(omegaconf_message(error)) from None
    validate_fields(options)
    if "progress" in keys:
        set_enabled(options.progress)
    return options


def omegaconf_message(error) -> str:
    key = getattr(error, "full_key", None)
    text = str(error).splitlines()[0]
    return f"{key}: {text}" if key else text


# ------------------------------------------------------- composing the run config

def _allowed_keys(cfg, dotted: str) -> str:
    from omegaconf import OmegaConf

    parent = ".".join(dotted.split(".")[:-1])
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if node is None or not OmegaConf.is_dict(node):
        return ""
    return ", ".join(str(k) for k in node.keys())


def compose_run(overrides: List[str], with_hydra: bool = False):
    """The run config for ``overrides`` (with its ``hydra`` node when ``with_hydra``)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="svflash_configs", version_base=None):
        return compose(config_name="config", overrides=overrides, return_hydra_config=with_hydra)


def sweep_variants(overrides: List[str]) -> List[List[str]]:
    """Override lists that together try every value of every sweep once."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(overrides)
    first: List[str] = []
    sweeps = []
    for override in parsed:
        if override.is_sweep_override():
            values = [str(v) for v in override.sweep_string_iterator()]
            first.append(f"{override.get_key_element()}={values[0]}")
            sweeps.append((len(first) - 1, override.get_key_element(), values))
        else:
            first.append(str(override.input_line))
    variants = [first]
    for position, key, values in sweeps:
        for value in values[1:]:
            variant = list(first)
            variant[position] = f"{key}={value}"
            variants.append(variant)
    return variants


OUTPUT_FOLDER_KEYS = ("hydra.run.dir", "hydra.sweep.dir")   # both are ${output} (configs/config.yaml)


def validate_run_overrides(overrides: List[str]) -> list:
    """Compose and check the run config for every sweep value, before any work; the composed
    configs, one per variant (the first is the single run's)."""
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException


    register_configs()
    for override in overrides:
        key = override.lstrip("+~").split("=", 1)[0].strip()
        if key in OUTPUT_FOLDER_KEYS:
            raise ConfigError(f"{key}: svflash writes a run into output= (and a sweep's jobs into folders under it), "
                              f"and checks that folder before any work; set output= instead of {key}")
    plain = [o for o in overrides if not o.lstrip("+~").startswith("hydra")]
    try:
        variants = sweep_variants(plain)
    except HydraException as error:
        raise ConfigError(f"cannot parse the overrides: {error}") from None
    composed = []
    for variant in variants:
        try:
            cfg = compose_run(variant)
        except (HydraException, OmegaConfBaseException) as error:
            raise ConfigError(_explain_compose_error(error, variant)) from None
        for key in ("capture", "output"):
            if OmegaConf.is_missing(cfg, key):
                raise ConfigError(f"{key}=DIR is required (e.g. `svflash run capture=CAPTURE_DIR output=OUT_DIR`)")
            if cfg[key] is None or not str(cfg[key]).strip():   # Path("") would be the current folder
                raise ConfigError(f"{key}= has no value; give a folder (e.g. `svflash run capture=CAPTURE_DIR "
                                  "output=OUT_DIR`)")
        if not Path(cfg.capture).is_dir():
            raise ConfigError(f"capture={cfg.capture}: no such directory")
        root: Any = OmegaConf.to_container(cfg, resolve=True)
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
        allowed = _allowed_keys(compose_run(kept), key)
    except Exception:
        allowed = ""
    hint = f"; allowed keys there: {allowed}" if allowed else ""
    return f"unknown config key {key!r}{hint}"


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

