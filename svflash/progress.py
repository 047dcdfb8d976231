"""Progress bars for the loops a user waits for, switched off in one place.

``svflash run progress=false`` (or ``set_enabled(False)``) silences every bar; a bar is
also off when a caller passes ``enabled=False``.
"""
from __future__ import annotations

from typing import Iterable, Optional

__all__ = ["progress_bar", "set_enabled", "is_enabled"]

_enabled = True


def set_enabled(enabled: bool) -> None:
    global _enabled
    _enabled = bool(enabled)


def is_enabled() -> bool:
    return _enabled


def progress_bar(iterable: Iterable, desc: str, enabled: bool = True, total: Optional[int] = None,
                 leave: bool = False):
    """``tqdm(iterable)`` unless progress is off globally or for this call."""
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=leave, disable=not (enabled and _enabled))
