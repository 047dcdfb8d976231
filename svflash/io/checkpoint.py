"""Checkpoints as data: a run's state saved without pickle, so resuming reads arrays and JSON only.

A checkpoint in ``OUT/checkpoints/`` is two files:

    iteration_3.npz   every tensor, written by ``numpy.savez`` and read with ``allow_pickle=False``
    latest.json       {"format": "svflash-checkpoint", "version": 1, "arrays": "iteration_3.npz",
                       "sha256": "...", "iteration": 3, "state": ..., "best": ..., "metrics": ...}

The NPZ is written first and the JSON last, each atomically (``atomic_path``). The JSON is the
commit: it names its NPZ and the NPZ's SHA-256, so a pair left half written (an interrupted or
failed write) or an NPZ changed since is never read as a checkpoint. Once the JSON is in place
the NPZ files of earlier iterations are removed.

The JSON holds every value but the tensors: plain JSON, with tagged objects for what JSON lacks:

    {"$tensor": "t0", "dtype": "float32", "shape": [P, 3]}   a torch tensor: array "t0" of the NPZ
    {"$ndarray": "t1", "dtype": "<f8", "shape": [4]}         a numpy array: array "t1" of the NPZ
    {"$float": "nan"}  ("inf", "-inf")                       a non-finite float
    {"$tuple": [...]}                                        a tuple
    {"$dict": [[key, value], ...]}                           a dict whose keys a JSON object cannot hold
    {"$dataclass": "State", "fields": {...}}                 a ``State`` or ``Observations`` (None fields absent)

numpy scalars come back as Python numbers; any other object (only a plugin's ``state.info``, which
is for logs, could hold one) is kept as its ``repr`` text. A tensor keeps its dtype and shape; one of
a dtype numpy lacks (bfloat16) is stored as the integers of its bits.

Reading never unpickles. What cannot be resumed raises :class:`CheckpointError` naming the file:
the pickled ``latest.pt`` of an older svflash, a JSON of another format or version, a missing,
truncated or changed NPZ, or contents that do not make a ``State``. ``FORMAT_VERSION`` goes up
whenever what a checkpoint holds changes meaning (a ``State`` field renamed or redefined), so an
older checkpoint is refused instead of read wrong.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import re
from pathlib import Path
from typing import Mapping, Optional

import numpy as np
import torch

from svflash.errors import UserError
from svflash.io.outputs import write_bytes_atomic, write_text_atomic
from svflash.types import Observations, State

__all__ = ["CheckpointError", "FORMAT", "FORMAT_VERSION", "RECORD_FILE", "LEGACY_FILE", "encode", "decode",
           "pack", "unpack", "write_checkpoint", "read_checkpoint"]

FORMAT = "svflash-checkpoint"
FORMAT_VERSION = 1
RECORD_FILE = "latest.json"   # the commit: names the NPZ of the last finished iteration
LEGACY_FILE = "latest.pt"     # what svflash wrote before checkpoints were data: a pickle, never loaded
ARRAYS_NAME = re.compile(r"iteration_\d+\.npz")
DATACLASSES = {"State": State, "Observations": Observations}
INTEGER_OF_SIZE = {1: torch.int8, 2: torch.int16, 4: torch.int32, 8: torch.int64}


class CheckpointError(UserError):
    """A checkpoint that cannot be resumed; the message starts with its file and says why."""


def _storage_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype a tensor of ``dtype`` is stored as in the NPZ: itself when numpy has it, else
    the signed integer of the same size (bfloat16 -> int16; the bits are kept)."""
    try:
        torch.empty(0, dtype=dtype).numpy()
        return dtype
    except TypeError:
        return INTEGER_OF_SIZE[torch.empty(0, dtype=dtype).element_size()]


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _tensor_array(tensor: torch.Tensor) -> np.ndarray:
    """The numpy array (same shape, on the CPU) that stores ``tensor`` bit for bit."""
    tensor = tensor.detach().cpu().contiguous()
    return tensor.view(_storage_dtype(tensor.dtype)).numpy()


def _float_tag(value: float):
    return value if math.isfinite(value) else {"$float": "nan" if math.isnan(value) else
                                               ("inf" if value > 0 else "-inf")}


def encode(value, arrays: dict):
    """``value`` as a JSON value (tags in the module's docstring); its tensors and arrays go into
    ``arrays`` (key -> ``np.ndarray``, keys ``t0``, ``t1``, ...) for the NPZ."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return _float_tag(float(value))
    if isinstance(value, np.generic):
        return encode(value.item(), arrays)
    if isinstance(value, (torch.Tensor, np.ndarray)):
        key = f"t{len(arrays)}"
        array = _tensor_array(value) if isinstance(value, torch.Tensor) else np.ascontiguousarray(value)
        if array.dtype.hasobject:
            return repr(value)
        arrays[key] = array
        tag = "$tensor" if isinstance(value, torch.Tensor) else "$ndarray"
        dtype = _dtype_name(value.dtype) if isinstance(value, torch.Tensor) else array.dtype.str
        return {tag: key, "dtype": dtype, "shape": list(array.shape)}
    if isinstance(value, tuple):
        return {"$tuple": [encode(item, arrays) for item in value]}
    if isinstance(value, list):
        return [encode(item, arrays) for item in value]
    if isinstance(value, dict):
        if all(isinstance(key, str) and not key.startswith("$") for key in value):
            return {key: encode(item, arrays) for key, item in value.items()}
        return {"$dict": [[encode(key, arrays), encode(item, arrays)] for key, item in value.items()]}
    name = type(value).__name__
    if DATACLASSES.get(name) is type(value):
        fields = {field: getattr(value, field) for field in value.__dataclass_fields__}
        return {"$dataclass": name, "fields": {field: encode(item, arrays) for field, item in fields.items()
                                                if item is not None}}
    return repr(value)


def _decoded_array(tag: dict, key: str, arrays: Mapping) -> np.ndarray:
    """The NPZ array a ``$tensor``/``$ndarray`` tag names, checked against its shape."""
    if not isinstance(tag.get("shape"), list) or not isinstance(tag.get("dtype"), str):
        raise ValueError(f"array {key!r} has no shape or dtype")
    if key not in arrays:
        raise ValueError(f"array {key!r} is missing")
    array = np.array(arrays[key])  # a writable copy (the NPZ's is read-only)
    if list(array.shape) != tag["shape"]:
        raise ValueError(f"array {key!r} has shape {list(array.shape)}, the record says {tag['shape']}")
    return array


def _decoded_tensor(tag: dict, arrays: Mapping) -> torch.Tensor:
    """The tensor of a ``$tensor`` tag: its NPZ array, checked, in the tag's dtype."""
    key = tag["$tensor"]
    array = _decoded_array(tag, key, arrays)
    dtype = getattr(torch, tag["dtype"], None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"array {key!r}: unknown dtype {tag['dtype']!r}")
    storage = _storage_dtype(dtype)
    if array.dtype != torch.empty(0, dtype=storage).numpy().dtype:
        raise ValueError(f"array {key!r} is {array.dtype}, the record says {tag['dtype']}")
    return torch.from_numpy(array).view(dtype)


def _decoded_ndarray(tag: dict, arrays: Mapping) -> np.ndarray:
    key = tag["$ndarray"]
    array = _decoded_array(tag, key, arrays)
    if array.dtype.str != tag["dtype"]:
        raise ValueError(f"array {key!r} is {array.dtype.str}, the record says {tag['dtype']}")
    return array


def _decoded_float(text) -> float:
    if text not in ("nan", "inf", "-inf"):
        raise ValueError(f"unknown float {text!r}")
    return float(text)


def _decoded_dataclass(tag: dict, arrays: Mapping):
    cls = DATACLASSES.get(tag["$dataclass"])
    if cls is None or not isinstance(tag.get("fields"), dict):
        raise ValueError(f"unknown object {tag['$dataclass']!r}")
    unknown = sorted(set(tag["fields"]) - set(cls.__dataclass_fields__))
    if unknown:
        raise ValueError(f"{cls.__name__} has no field {', '.join(unknown)}")
    return cls(**{field: decode(item, arrays) for field, item in tag["fields"].items()})


TAGS = {"$tensor": _decoded_tensor, "$ndarray": _decoded_ndarray,
        "$float": lambda tag, arrays: _decoded_float(tag["$float"]),
        "$tuple": lambda tag, arrays: tuple(decode(item, arrays) for item in tag["$tuple"]),
        "$dict": lambda tag, arrays: {decode(key, arrays): decode(item, arrays) for key, item in tag["$dict"]},
        "$dataclass": _decoded_dataclass}


def decode(value, arrays: Mapping):
    """The value ``encode`` made ``value`` from, its tensors taken from ``arrays`` (the NPZ).
    Raises ``ValueError`` (or ``ShapeError``, a ``ValueError``) for what ``encode`` cannot have
    written."""
    if isinstance(value, list):
        return [decode(item, arrays) for item in value]
    if not isinstance(value, dict):
        return value
    tags = [key for key in value if key.startswith("$")]
    if not tags:
        return {key: decode(item, arrays) for key, item in value.items()}
    if len(tags) != 1 or tags[0] not in TAGS:
        raise ValueError(f"unknown tag {', '.join(tags)}")
    try:
        return TAGS[tags[0]](value, arrays)
    except (TypeError, KeyError, AttributeError) as error:  # a tag of the wrong shape
        raise ValueError(f"malformed {tags[0]} ({type(error).__name__}: {error})") from None


def pack(state: State, metrics: dict, best: Optional[State], arrays_name: str) -> tuple[dict, bytes]:
    """The checkpoint of ``state`` (and the ``best`` one so far) with the run's ``metrics``:
    the JSON record (naming ``arrays_name`` and its SHA-256) and the NPZ's bytes."""
    arrays: dict = {}
    content = {"iteration": state.iteration, "state": encode(state, arrays),
               "best": None if best is None else encode(best, arrays), "metrics": encode(metrics, arrays)}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    data = buffer.getvalue()
    record = {"format": FORMAT, "version": FORMAT_VERSION, "arrays": arrays_name,
              "sha256": hashlib.sha256(data).hexdigest(), **content}
    return record, data


def unpack(record: dict, data: bytes) -> tuple[State, dict, Optional[State]]:
    """``(state, metrics, best)`` of a record and its NPZ's bytes (what ``pack`` made); tensors on
    the CPU. Raises ``ValueError`` when they do not make a checkpoint."""
    arrays = np.load(io.BytesIO(data), allow_pickle=False)
    if not isinstance(arrays, np.lib.npyio.NpzFile):
        raise ValueError("its arrays file is not an NPZ archive")
    state, best = decode(record.get("state"), arrays), decode(record.get("best"), arrays)
    metrics = decode(record.get("metrics"), arrays)
    if not isinstance(state, State) or not (best is None or isinstance(best, State)) or not isinstance(metrics, dict):
        raise ValueError("it holds no state and metrics")
    return state, metrics, best


def write_checkpoint(folder: Path, state: State, metrics: dict, best: Optional[State]) -> Path:
    """Write the checkpoint into ``folder``: ``iteration_N.npz``, then ``latest.json`` (both
    atomic), then remove the NPZ files of earlier checkpoints. Returns the JSON's path."""
    folder = Path(folder)
    arrays_name = f"iteration_{state.iteration}.npz"
    record, data = pack(state, metrics, best, arrays_name)
    write_bytes_atomic(folder / arrays_name, data)
    write_text_atomic(folder / RECORD_FILE, json.dumps(record, indent=1, allow_nan=False))
    for stale in folder.glob("iteration_*.npz"):
        if stale.name != arrays_name and ARRAYS_NAME.fullmatch(stale.name):
            stale.unlink(missing_ok=True)
    return folder / RECORD_FILE


def _read_record(path: Path) -> dict:
    """The checked JSON record of a checkpoint (its format and version)."""
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise CheckpointError(f"{path}: the checkpoint cannot be read ({type(error).__name__}: "
                              f"{(str(error).splitlines() or [''])[0][:120]})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an svflash checkpoint (no \"format\": \"{FORMAT}\")")
    version = record.get("version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        made_by = "a newer" if isinstance(version, int) and version > FORMAT_VERSION else "another"
        raise CheckpointError(f"{path}: a checkpoint of format version {version!r} ({made_by} svflash made it); "
                              f"this svflash reads version {FORMAT_VERSION} only")
    if not isinstance(record.get("arrays"), str) or not ARRAYS_NAME.fullmatch(record["arrays"]):
        raise CheckpointError(f"{path}: the checkpoint names no arrays file iteration_N.npz")
    return record


def _read_arrays(folder: Path, record: dict, path: Path) -> bytes:
    """The bytes of the NPZ ``record`` names, checked against its SHA-256."""
    arrays = folder / record["arrays"]
    try:
        data = arrays.read_bytes()
    except OSError as error:
        raise CheckpointError(f"{arrays}: the arrays of the checkpoint {path.name} cannot be read "
                              f"({error.strerror or error})") from None
    if hashlib.sha256(data).hexdigest() != record.get("sha256"):
        raise CheckpointError(f"{arrays}: not the arrays the checkpoint {path.name} was written with "
                              "(truncated or changed since)")
    return data


def read_checkpoint(folder: Path) -> Optional[tuple[State, dict, Optional[State]]]:
    """``(state, metrics, best)`` of the checkpoint in ``folder`` (tensors on the CPU, dtypes as
    written), or None when it holds none. Never unpickles: raises ``CheckpointError`` for the
    pickled ``latest.pt`` of an older svflash and for what is not a whole checkpoint of this
    format version."""
    folder = Path(folder)
    path = folder / RECORD_FILE
    if not path.is_file():
        if (folder / LEGACY_FILE).exists():
            raise CheckpointError(f"{folder / LEGACY_FILE}: a checkpoint of an older svflash (a pickle, which this "
                                  "svflash does not load: loading one runs whatever it says)")
        return None
    record = _read_record(path)
    data = _read_arrays(folder, record, path)
    try:
        return unpack(record, data)
    except Exception as error:  # noqa: BLE001 - contents that do not make a checkpoint are one problem
        reason = (str(error).splitlines() or [""])[0][:160]
        raise CheckpointError(f"{path}: the checkpoint is damaged ({type(error).__name__}: {reason})") from None
