"""Writing outputs safely: every file is written under a temporary name beside it and then
renamed over the old one (``os.replace``, atomic on one file system), so a reader or a later
run sees the old file or the new one, never half of one; a failed write removes its
temporary file. Output paths are checked before any work, and operating-system errors on
them are said in one line naming the file and what to do.

    with atomic_path(out / "mesh.ply") as temporary:   # same folder, same suffix
        mesh.export(str(temporary))
    write_text_atomic(out / "metrics.json", text)
    write_json_summary(options.json, {"out": str(out)})   # every command's json=FILE ('' = none)
"""
from __future__ import annotations

import errno
import json
import math
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

from svflash.errors import UserError

__all__ = ["OutputError", "atomic_path", "write_text_atomic", "write_bytes_atomic", "check_output_path",
           "describe_os_error", "is_temporary", "json_ready", "write_json_summary", "inputs_held_by",
           "refuse_writing_over_inputs", "capture_folder_around"]

CAPTURE_FOLDERS = ("images", "masks", "sparse")       # a capture's inputs (README: the capture format)

TEMPORARY_MARK = ".partial"


class OutputError(UserError):
    """An output path cannot be written; the message names it and the fix."""


def is_temporary(path: Path) -> bool:
    """Whether ``path`` is a temporary file of :func:`atomic_path` (a hidden ``.NAME.partial...``)."""
    return path.name.startswith(".") and TEMPORARY_MARK in path.name


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` (hidden, same suffix, so writers that choose the format
    by the suffix still work); renamed to ``path`` when the block ends without an error,
    removed when it raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}{TEMPORARY_MARK}{os.getpid()}{path.suffix}")
    try:
        yield temporary
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())


def write_text_atomic(path: str | Path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` through :func:`atomic_path`."""
    write_bytes_atomic(path, text.encode(encoding))


def json_ready(value):
    """``value`` with what JSON cannot hold made plain: dict keys as text, tuples as lists,
    arrays and tensors (anything with ``tolist``) as nested lists, non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return json_ready(value.tolist())
    return value


def write_json_summary(path: str | Path, summary: dict) -> None:
    """A command's ``json=FILE`` summary: ``summary`` as indented JSON (``json_ready``), written
    atomically to ``path``; nothing when ``path`` is empty (``json=`` not given)."""
    if path:
        write_text_atomic(path, json.dumps(json_ready(summary), indent=1))


def _existing_ancestor(path: Path) -> Path:
    for candidate in [path, *path.parents]:
        if candidate.exists():
            return candidate
    return Path.cwd()


def check_output_path(path: str | Path, kind: str, key: str) -> Optional[str]:
    """Why ``path`` cannot be written as an output of ``kind`` ``"file"`` or ``"dir"`` (the
    message names the ``key=`` and the fix), or None when it can. Nothing is created."""
    path = Path(path)
    if kind == "file" and path.is_dir():
        return f"{key}={path}: is a folder; give a file name"
    if kind == "dir" and path.exists() and not path.is_dir():
        return f"{key}={path}: is a file, not a folder; give a folder (it is created if missing)"
    ancestor = _existing_ancestor(path.parent if kind == "file" else path)
    if not ancestor.is_dir():
        return f"{key}={path}: {ancestor} is a file, not a folder; choose another {key}="
    if not os.access(ancestor, os.W_OK | os.X_OK):
        return f"{key}={path}: {ancestor} is not writable (read-only or no permission); choose another {key}="
    return None


def capture_folder_around(folder: str | Path) -> Optional[Path]:
    """The capture input folder (``images/``, ``masks/`` or ``sparse/`` beside a capture's
    ``images/``) that ``folder`` is or lies in, or None."""
    for inner in [Path(folder).resolve(), *Path(folder).resolve().parents]:
        if inner.name in CAPTURE_FOLDERS and (inner.parent / "images").is_dir():
            return inner
    return None


def inputs_held_by(folder: str | Path, results: bool = True) -> Optional[str]:
    """What ``folder`` holds that a command writing into it would replace, in words, or None:
    a capture (it has ``images/``), one of a capture's input folders (``images/``, ``masks/``,
    ``sparse/`` or below: :func:`capture_folder_around`), or, with ``results``, the result of
    ``svflash run`` (``mesh.ply`` with ``basis.json`` or ``metrics.json``). Only names are looked at."""
    folder = Path(folder).resolve()
    if (folder / "images").is_dir():
        return f"a capture (it holds {folder / 'images'})"
    inner = capture_folder_around(folder)
    if inner is not None:
        return f"inside the capture {inner.parent}'s {inner.name}/ folder"
    if results and (folder / "mesh.ply").is_file() and any((folder / name).is_file()
                                                           for name in ("basis.json", "metrics.json")):
        return f"the result of a run (it holds {folder / 'mesh.ply'})"
    return None


def refuse_writing_over_inputs(folder: str | Path, key: str, results: bool = True, or_else: str = "") -> None:
    """Raise ``OutputError`` (one line: the ``key=``, what the folder holds and the fix, with
    ``or_else`` as a second fix) when ``folder`` is a capture, in one of its input folders or
    (``results``) a run's result."""
    held = inputs_held_by(folder, results)
    if held is not None:
        raise OutputError(f"{key}={folder}: is {held}; writing there would replace those files: choose a new "
                          f"folder for {key}={'' if not or_else else ', or ' + or_else} (nothing was written)")


def describe_os_error(error: OSError) -> str:
    """One line for an operating-system error on a file: the file, what went wrong, the fix."""
    name = error.filename or "output"
    reason = error.strerror or str(error)
    if error.errno == errno.ENOSPC or error.errno == errno.EDQUOT:
        return f"{name}: the disk is full ({reason}); free some space or write to another disk"
    if error.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{name}: cannot be written ({reason}); choose a writable folder or fix its permissions"
    if error.errno == errno.ENOTDIR:
        return f"{name}: a part of this path is a file, not a folder ({reason}); choose another path"
    if error.errno == errno.EISDIR:
        return f"{name}: is a folder ({reason}); give a file name"
    if error.errno == errno.ENOENT:
        return f"{name}: no such file or folder ({reason})"
    return f"{name}: {reason}"
