"""The one interface every pipeline stage implements."""
from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from typing import ClassVar, Optional, Tuple

from svflash.types import Capture, State

__all__ = ["Stage", "STATE_FIELDS"]

STATE_FIELDS = tuple(f.name for f in dataclasses.fields(State))


class Stage(ABC):
    """A step of the reconstruction: ``State -> State`` given the (training) capture.

    Subclasses define:
        Config: a dataclass whose fields are the stage's YAML keys. A field's
            ``metadata`` may hold ``range=(low, high)`` or ``choices=(...)``; they are
            checked before any work starts.
        outputs: the ``State`` fields the stage may change (checked by
            ``svflash.testing.check_stage``).
    and implement ``__call__``, which must not modify its inputs and must return a new
    ``State`` (``state.replace(...)``) on the same device and dtype. What a stage of each kind
    is given, must set and must keep true is ``svflash.contracts.CONTRACTS`` (the README's
    "Stage contracts"), which ``check_stage`` enforces.

    ``kind`` and ``name`` are set by ``svflash.registry.register``.
    """
    Config: ClassVar[type]
    outputs: ClassVar[Tuple[str, ...]] = ()
    kind: ClassVar[str] = ""
    name: ClassVar[str] = ""

    def __init__(self, cfg: Optional[object] = None):
        if cfg is None:
            cfg = self.Config()
        elif isinstance(cfg, dict):
            cfg = self.Config(**cfg)
        if not isinstance(cfg, self.Config):
            raise TypeError(f"{type(self).__name__} expects a {self.Config.__name__}, got {type(cfg).__name__}")
        from svflash.config import validate_fields
        validate_fields(cfg, prefix=self.kind or type(self).__name__)
        self.cfg = cfg

    @classmethod
    def prepare(cls, capture_dir, output_dir, cfg=None, progress: bool = True):
        """Before the capture is loaded, an ``init`` stage may make the capture directory
        loadable (e.g. run SfM when it has no poses) and return the directory to load.
        The default returns ``capture_dir`` unchanged."""
        return capture_dir

    @abstractmethod
    def __call__(self, capture: Capture, state: Optional[State]) -> State:
        """Return the next state (``state`` is None only for ``init`` stages)."""

    def finish(self, capture: Capture, state: State) -> State:
        """A ``geometry`` stage's last word on the result: called once by the pipeline on the
        kept state (the best or the last iteration's), with the training capture, before the
        result is written. It may move vertices (same faces, nothing else changed but
        ``info``). The default returns ``state``; the other kinds must not override it."""
        return state

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.cfg})"
