"""Progress bars for the loops a user waits for, switched off in one place.

``progress=false`` on any command (or ``set_enabled(False)``) silences every bar; a bar is
also off when a caller passes ``enabled=False``. ``svflash.cli.main`` and ``svflash.api.run``
run inside ``kept_setting()``, so a command's ``progress=`` holds for that command only.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterable, Iterator, Optional

__all__ = ["progress_bar", "set_enabled", "is_enabled", "kept_setting"]

_enabled = True


def set_enabled(enabled: bool) -> None:
    global _enabled
    _enabled = bool(enabled)


def is_enabled() -> bool:
    return _enabled


@contextmanager
def kept_setting() -> Iterator[None]:
    """Undo, when the block ends, what ``set_enabled`` did inside it."""
    before = _enabled
    try:
        yield
    finally:
        set_enabled(before)


def progress_bar(iterable: Iterable, desc: str, enabled: bool = True, total: Optional[int] = None,
                 leave: bool = False):
    """``tqdm(iterable)`` unless progress is off globally or for this call."""
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=leave, disable=not (enabled and _enabled))
