"""Structured configs, the Hydra ConfigStore, and checks that run before any work.

The run config has one group per stage kind (``init``, ``observe``, ``brdf``, ``weights``,
``normals``, ``geometry``). Each registered stage becomes the group option of its name; its
node is the stage's ``Config`` dataclass plus a ``name`` key, so plugins need no YAML and
unknown keys and wrong types are refused by OmegaConf. Ranges and choices come from field
metadata (``field(default=1.0, metadata={"range": (0.1, 4.0)})``) and are checked by
``validate_fields``. ``none`` is the option that skips a kind.
"""
from __future__ import annotations

from svflash.errors import UserError

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, List, Optional

__all__ = ["ConfigError", "PipelineConfig", "RunConfig", "SKIP", "validate_fields", "register_configs",
           "stage_config", "choices", "value_range"]

SKIP = "none"
OPTIONAL_KINDS = ("brdf", "weights", "normals", "geometry")


class ConfigError(UserError, ValueError):
    """A config key has a wrong value; the message names the key and what is allowed."""


def choices(*allowed, default=None, help: str = ""):
    """A dataclass field restricted to ``allowed`` values."""
    return field(default=allowed[0] if default is None else default,
                 metadata={"choices": tuple(allowed), "help": help})


def value_range(default, low=None, high=None, help: str = ""):
    """A numeric dataclass field restricted to ``[low, high]`` (None = unbounded)."""
    return field(default=default, metadata={"range": (low, high), "help": help})


def _describe_range(low, high) -> str:
    if low is not None and high is not None:
        return f"between {low} and {high}"
    return f">= {low}" if low is not None else f"<= {high}"


def validate_fields(cfg: Any, prefix: str = "") -> None:
    """Check ranges, choices and types of a config dataclass instance (recursively)."""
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
        bounds = f.metadata.get("range")
        if bounds is not None and value is not None:
            low, high = bounds
            if (low is not None and value < low) or (high is not None and value > high):
                raise ConfigError(f"{key}={value!r} is out of range; it must be {_describe_range(low, high)}")
        _check_type(key, value, hints.get(f.name))


def _check_type(key: str, value, hint) -> None:
    if hint is None or value is None:
        return
    origin = typing.get_origin(hint)
    if origin is typing.Union:
        return
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        if hint is float and isinstance(value, int) and not isinstance(value, bool):
            return
        raise ConfigError(f"{key}={value!r} must be of type {hint.__name__}")


@dataclass
class PipelineConfig:
    """How the stages are run."""
    stages: List[str] = field(default_factory=lambda: ["observe", "brdf", "weights", "normals", "geometry"])
    max_iterations: int = value_range(3, 1, 1000, help="alternation iterations at most")
    test_fraction: float = value_range(0.1, 0.0, 0.9, help="fraction of photos held out")
    split_seed: int = 0
    stop_when_test_rises: bool = True
    patience: int = value_range(1, 1, 100, help="stop after this many iterations in a row without a new best "
                                                "test RMSE (1: at the first rise, METHOD.md's rule)")
    keep: str = choices("best", "last", help="the result written: the iteration of lowest test RMSE, or the last")
    resume: bool = True


@dataclass
class RunConfig:
    """The root config of ``svflash run``."""
    capture: str = "???"
    output: str = "???"
    device: str = choices("auto", "cpu", "cuda")
    dtype: str = choices("float32", "float64")
    seed: int = 0
    progress: bool = True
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


def stage_config(stage_cls: type) -> type:
    """The group-option dataclass of a stage: its ``Config`` plus ``name``."""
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
    values = OmegaConf.to_container(node, resolve=True) if not isinstance(node, dict) else dict(node)
    name = values.pop("name", None)
    if name == SKIP:
        return None
    cls = registry.get_stage(kind, name)
    config = cls.Config(**values)
    validate_fields(config, kind)
    return cls(config)

