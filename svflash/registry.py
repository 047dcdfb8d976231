"""The stage registry: ``(kind, name) -> Stage class``, filled from entry points.

Built-in stages and third-party stages register the same way: a distribution declares

    [options.entry_points]
    svflash.plugins =
        my_stages = my_package.stages

and the module ``my_package.stages`` decorates its classes with ``@register(kind, name)``.
Discovery runs once, lazily, the first time a stage is looked up or listed; a plugin module
that fails to import is recorded (name, distribution, error) and the others still load. Two
different sources registering the same ``(kind, name)`` make that name an error that names
both sources; other names keep working.
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import traceback
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Dict, List, Optional, Tuple

from svflash.errors import UserError

ENTRY_POINT_GROUP = "svflash.plugins"
KINDS = ("init", "observe", "brdf", "weights", "normals", "geometry")

__all__ = ["ENTRY_POINT_GROUP", "KINDS", "register", "get_stage", "find_stage", "list_stages", "failed_plugins",
           "RegistryError", "StageInfo", "PluginFailure", "discover", "reset"]


class RegistryError(UserError, LookupError):
    """A stage is unknown, ambiguous, or its plugin failed to load."""


@dataclass(frozen=True)
class StageInfo:
    kind: str
    name: str
    cls: type
    source: str  # "distribution (module)" that registered it

    @property
    def distribution(self) -> str:
        return self.source.split(" (")[0]

    @property
    def summary(self) -> str:
        doc = (self.cls.__doc__ or "").strip().splitlines()
        return doc[0] if doc else ""


@dataclass(frozen=True)
class PluginFailure:
    entry_point: str
    distribution: str
    error: str
    details: str


_stages: Dict[Tuple[str, str], StageInfo] = {}
_conflicts: Dict[Tuple[str, str], List[str]] = {}
_failures: List[PluginFailure] = []
_discovered = False
_loading_source: contextvars.ContextVar[Optional[str]] = contextvars.ContextVar("svflash_source", default=None)


def _source_of(cls: type) -> str:
    loading = _loading_source.get()
    return loading if loading is not None else f"runtime ({cls.__module__})"


def register(kind: str, name: str):
    """Class decorator: register a ``Stage`` subclass under ``(kind, name)``.

    The class must define ``Config``, a dataclass whose fields are the stage's config keys.
    """
    if kind not in KINDS:
        raise RegistryError(f"unknown stage kind {kind!r}; kinds are {', '.join(KINDS)}")
    if not name.isidentifier():
        raise RegistryError(f"stage name {name!r} must be a Python identifier (letters, digits, _)")

    def decorate(cls: Any) -> Any:
        config = getattr(cls, "Config", None)
        if config is None or not dataclasses.is_dataclass(config):
            raise RegistryError(f"stage {kind}={name} ({cls.__module__}.{cls.__qualname__}) "
                                "needs a dataclass attribute `Config`")
        cls.kind, cls.name = kind, name
        info = StageInfo(kind, name, cls, _source_of(cls))
        key = (kind, name)
        previous = _stages.get(key)
        if previous is not None and previous.cls is not cls and \
                f"{previous.cls.__module__}.{previous.cls.__qualname__}" != f"{cls.__module__}.{cls.__qualname__}":
            _conflicts.setdefault(key, [previous.source]).append(info.source)
        else:
            _stages[key] = info
        return cls

    return decorate


@contextlib.contextmanager
def _loading(source: str):
    token = _loading_source.set(source)
    try:
        yield
    finally:
        _loading_source.reset(token)


def _entry_points():
    return metadata.entry_points(group=ENTRY_POINT_GROUP)


def discover(force: bool = False) -> None:
    """Import every ``svflash.plugins`` entry point once (lazily)."""
    global _discovered
    if _discovered and not force:
        return
    _discovered = True
    seen = set()
    for entry_point in _entry_points():
        dist = entry_point.dist.name if entry_point.dist is not None else "unknown distribution"
        if (dist, entry_point.name, entry_point.value) in seen:
            continue  # the same distribution seen twice on sys.path (editable + site)
        seen.add((dist, entry_point.name, entry_point.value))
        with _loading(f"{dist} ({entry_point.value})"):
            try:
                entry_point.load()
            except Exception as error:  # a broken plugin must not break the others
                _failures.append(PluginFailure(entry_point.name, dist, f"{type(error).__name__}: {error}",
                                               traceback.format_exc()))
                continue
        _claim_runtime_stages(entry_point.module, f"{dist} ({entry_point.value})")


def _claim_runtime_stages(module: str, source: str) -> None:
    """Stages that ``module`` registered when it was imported directly, before its entry point
    was loaded (a script or another stage importing it), belong to the entry point's
    distribution: loading it again registers nothing, so their source is corrected here."""
    for key, info in _stages.items():
        if info.source.startswith("runtime (") and info.cls.__module__ == module:
            _stages[key] = dataclasses.replace(info, source=source)


def reset() -> None:
    """Forget everything (for tests); the next lookup discovers again."""
    global _discovered
    _stages.clear()
    _conflicts.clear()
    _failures.clear()
    _discovered = False


def failed_plugins() -> List[PluginFailure]:
    discover()
    return list(_failures)


def conflicts() -> Dict[Tuple[str, str], List[str]]:
    discover()
    return {key: list(sources) for key, sources in _conflicts.items()}


def list_stages(kind: Optional[str] = None) -> List[StageInfo]:
    """Registered stages (sorted by kind order, then name), optionally of one kind."""
    discover()
    infos = [info for key, info in _stages.items() if kind is None or key[0] == kind]
    return sorted(infos, key=lambda info: (KINDS.index(info.kind), info.name))


def failure_hint() -> str:
    """Lines naming the plugins that failed to import ('' if none)."""
    if not _failures:
        return ""
    lines = [f"  plugin {f.entry_point!r} from {f.distribution} failed to import: {f.error}" for f in _failures]
    return "\n" + "\n".join(lines)


def get_stage(kind: str, name: str) -> type:
    """The stage class registered as ``kind=name``; a clear error otherwise."""
    discover()
    key = (kind, name)
    if key in _conflicts:
        raise RegistryError(f"{kind}={name} is registered twice, by {' and by '.join(_conflicts[key])}; "
                            "uninstall one of them or rename its stage")
    if key not in _stages:
        available = ", ".join(info.name for info in list_stages(kind)) or "none"
        raise RegistryError(f"no stage {kind}={name}; available for {kind}: {available}{failure_hint()}")
    return _stages[key].cls


def find_stage(text: str) -> StageInfo:
    """The stage named ``KIND/NAME`` (or ``KIND=NAME``), or ``NAME`` alone when only one kind
    has a stage of that name; a ``RegistryError`` saying what to type otherwise."""
    for separator in ("/", "="):
        if separator in text:
            kind, name = text.split(separator, 1)
            if kind not in KINDS:
                raise RegistryError(f"{text}: unknown stage kind {kind!r}; kinds are {', '.join(KINDS)}")
            get_stage(kind, name)  # the error naming what is available
            return _stages[(kind, name)]
    matches = [info for info in list_stages() if info.name == text]
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise RegistryError(f"{text} is a stage of several kinds; give one of "
                            f"{', '.join(f'{info.kind}/{info.name}' for info in matches)}")
    known = ", ".join(f"{info.kind}/{info.name}" for info in list_stages()) or "none"
    raise RegistryError(f"no stage named {text!r}; stages: {known}{failure_hint()}")
