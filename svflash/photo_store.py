"""Photos kept in a file and read one at a time (``pipeline.max_photo_memory_gb``).

A ``PhotoStore`` stands where a capture holds its photos ``(K, C, H, W)`` (or confidences
``(K, H, W)``) as a tensor, for captures too large to hold: every stage reads photos as
``capture.photos[k]``, which here reads photo k from the file (``os.pread``, so the process's
memory holds one photo, not the file's pages) and returns it as a tensor of the capture's dtype on
its device. The file stores the values in that dtype, so results are the same as with the tensor.
Indexing with a slice, indices or a bool mask gives a store of those photos (no copy). The file
is removed when the last store reading it is gone.

Written here: no library reads rows of a raw file into torch without mapping it (numpy.memmap and
torch.from_file map the file, and the pages they touch stay in the process's resident memory).
"""
from __future__ import annotations

import os
import weakref
from pathlib import Path
from typing import Iterator, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["PhotoStore"]


class _File:
    """The open file behind one or more stores; removed when the last of them is gone."""

    def __init__(self, path: Path, row_shape: tuple, numpy_dtype: np.dtype, count: int, remove_folder: bool):
        self.path, self.row_shape, self.numpy_dtype = Path(path), tuple(row_shape), np.dtype(numpy_dtype)
        self.row_bytes = int(np.prod(row_shape)) * self.numpy_dtype.itemsize
        self.handle = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        os.ftruncate(self.handle, self.row_bytes * count)
        weakref.finalize(self, _close_and_remove, self.handle, str(self.path), remove_folder)

    def write(self, row: int, values: np.ndarray) -> None:
        data = np.ascontiguousarray(values, dtype=self.numpy_dtype)
        if data.shape != self.row_shape:
            raise ValueError(f"a row of {self.path} is {self.row_shape}, got {data.shape}")
        written = os.pwrite(self.handle, data.tobytes(), row * self.row_bytes)
        if written != self.row_bytes:
            raise OSError(f"{self.path}: short write ({written} of {self.row_bytes} bytes)")

    def read(self, row: int) -> np.ndarray:
        data = os.pread(self.handle, self.row_bytes, row * self.row_bytes)
        if len(data) != self.row_bytes:
            raise OSError(f"{self.path}: short read ({len(data)} of {self.row_bytes} bytes)")
        return np.frombuffer(data, dtype=self.numpy_dtype).reshape(self.row_shape)


def _close_and_remove(handle: int, path: str, remove_folder: bool) -> None:
    """Close and delete the file; with ``remove_folder``, its folder too once it is empty."""
    try:
        os.close(handle)
    finally:
        try:
            os.unlink(path)
            if remove_folder:
                os.rmdir(os.path.dirname(path))
        except OSError:
            pass  # already gone, or the folder still holds another store's file


_NUMPY = {torch.float32: np.float32, torch.float64: np.float64, torch.float16: np.float16}


class PhotoStore:
    """Rows ``(K, *row_shape)`` of floating values in a file, read one row at a time.

    ``PhotoStore.create(path, count, row_shape, dtype)`` makes the file (``write(k, array)`` fills
    row k); ``store[k]`` reads row k -> ``Tensor`` ``row_shape``; ``store[rows]`` (slice, indices,
    bool mask) -> a store of those rows. ``shape``, ``dtype``, ``device``, ``dim()``, ``len()`` and
    ``is_floating_point()`` answer as a tensor's would; ``to(device, dtype)`` changes what reads
    return (the file keeps its values); ``dense()`` reads all rows into one tensor.
    """

    def __init__(self, file: _File, rows: Sequence[int], dtype: torch.dtype, device="cpu"):
        self._file, self._rows = file, list(rows)
        self.dtype, self.device = dtype, torch.device(device)

    @classmethod
    def create(cls, path: str | Path, count: int, row_shape: tuple, dtype: torch.dtype,
               remove_folder: bool = False) -> "PhotoStore":
        """A new file of ``count`` rows (zeros) at ``path``; ``remove_folder``: its folder is removed
        with it once empty (a folder made for the stores)."""
        if dtype not in _NUMPY:
            raise ValueError(f"a photo store holds float16/32/64 values, not {dtype}")
        return cls(_File(Path(path), row_shape, _NUMPY[dtype], count, remove_folder), range(count), dtype)

    @property
    def path(self) -> Path:
        return self._file.path

    @property
    def shape(self) -> torch.Size:
        return torch.Size((len(self._rows), *self._file.row_shape))

    def dim(self) -> int:
        return 1 + len(self._file.row_shape)

    def __len__(self) -> int:
        return len(self._rows)

    def is_floating_point(self) -> bool:
        return True

    def write(self, index: int, values: np.ndarray) -> None:
        """Row ``index`` of this store becomes ``values`` (``row_shape``)."""
        self._file.write(self._rows[index], values)

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)) or (isinstance(key, Tensor) and key.dim() == 0):
            row = self._rows[int(key)]
            return torch.from_numpy(self._file.read(row).copy()).to(device=self.device, dtype=self.dtype)
        return PhotoStore(self._file, self._select(key), self.dtype, self.device)

    def _select(self, key) -> List[int]:
        if isinstance(key, slice):
            return self._rows[key]
        if isinstance(key, Tensor):
            key = key.cpu()
            if key.dtype == torch.bool:
                if len(key) != len(self._rows):
                    raise IndexError(f"a mask of {len(key)} for a store of {len(self._rows)} rows")
                key = key.nonzero().squeeze(-1)
            key = key.tolist()
        return [self._rows[int(i)] for i in key]

    def __iter__(self) -> Iterator[Tensor]:
        return (self[k] for k in range(len(self)))

    def to(self, device=None, dtype: Optional[torch.dtype] = None) -> "PhotoStore":
        return PhotoStore(self._file, self._rows, dtype or self.dtype, self.device if device is None else device)

    def dense(self) -> Tensor:
        """Every row in one tensor ``shape`` (as much memory as the rows)."""
        out = torch.empty(tuple(self.shape), dtype=self.dtype, device=self.device)
        for k in range(len(self)):
            out[k] = self[k]
        return out

    def __repr__(self) -> str:
        return f"PhotoStore({tuple(self.shape)}, {self.dtype}, {self.path})"
