"""Rectified flash photos of a planar sample (the MaterialGAN / Guo et al. 2020 layout).

    DIR/parameters.json   {"image_size": S, "camera_pos": [[x, y, z] per image], "light_pos": [...],
                           "light_pow": [r, g, b], "images_dir": "images" (optional), "idx": [...]}
    DIR/images/*.png      one square image per entry, sorted by name (or named by idx: 00.png ...)

Lengths in the file's units (centimetres in the published sets). The sample is the square
of side S in the plane z = 0 centred at the origin, normal +z; pixel (row i, column j) of an
``R x R`` image shows ``x = ((j + 0.5) / R - 0.5) S``, ``y = -((i + 0.5) / R - 0.5) S``. A
pixel stores ``min(light_pow · f · cos θi / d², 1) ** (1 / 2.2)`` in 8 bits.

``planar_observations`` turns such a set into the package's ``State`` (a flat grid mesh,
one vertex per grid cell) and ``Observations`` (each vertex sees the pixel it maps to in
every photo; no rasterisation), so the reflectance stages run on it unchanged.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, Tuple

import numpy as np
import torch

from svflash.errors import UserError

__all__ = ["PlanarError", "PlanarSet", "GAMMA", "load_planar", "write_planar", "grid_points", "grid_mesh",
           "planar_observations", "resample"]

GAMMA = 2.2


class PlanarError(UserError, ValueError):
    """A planar photo folder that does not follow the format."""


@dataclass(frozen=True)
class PlanarSet:
    """Photos of a planar sample.

    Attributes:
        names: K image file names.
        images: ``(K, R, R, 3)`` linear values in [0, 1] (gamma 2.2 decoded).
        clamped: ``(K, R, R)`` bool, True where the stored value is 1 (clipped).
        size: side of the sample square.
        camera: ``(K, 3)`` camera positions; light: ``(K, 3)`` flash positions.
        power: ``(3,)`` flash intensity (value = power · f · cos / d²).
    """
    names: Tuple[str, ...]
    images: np.ndarray
    clamped: np.ndarray
    size: float
    camera: np.ndarray
    light: np.ndarray
    power: np.ndarray


def _positions(parameters: dict, key: str, count: int, path: Path) -> np.ndarray:
    values = np.asarray(parameters.get(key, []), dtype=np.float64)
    if values.shape != (count, 3):
        raise PlanarError(f"{path}: `{key}` must list one [x, y, z] per image ({count}), got shape {values.shape}")
    return values


def load_planar(root: str | Path) -> PlanarSet:
    """Read a planar photo folder (see the module docstring)."""
    import cv2

    root = Path(root)
    path = root / "parameters.json"
    if not path.is_file():
        raise PlanarError(f"{root}: no parameters.json; a planar set needs parameters.json and images/")
    try:
        parameters = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise PlanarError(f"{path}: not valid JSON ({error})") from None
    images_dir = root / parameters.get("images_dir", "images")
    files = sorted(p for p in images_dir.glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff"))
    if "idx" in parameters and all((images_dir / f"{int(i):02d}.png").is_file() for i in parameters["idx"]):
        files = [images_dir / f"{int(i):02d}.png" for i in parameters["idx"]]
    if not files:
        raise PlanarError(f"{images_dir}: no images (PNG, JPEG or TIFF)")
    for key in ("image_size", "light_pow"):
        if key not in parameters:
            raise PlanarError(f"{path}: missing `{key}`")
    camera = _positions(parameters, "camera_pos", len(files), path)
    light = _positions(parameters, "light_pos", len(files), path)
    power = np.broadcast_to(np.asarray(parameters["light_pow"], dtype=np.float64), (3,)).copy()
    stored = []
    for file in files:
        data = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
        if data is None:
            raise PlanarError(f"{file}: not a readable image")
        data = data[..., :3][..., ::-1] if data.ndim == 3 else np.repeat(data[..., None], 3, axis=-1)
        top = np.iinfo(data.dtype).max if data.dtype.kind == "u" else 1.0
        stored.append(data.astype(np.float64) / top)
    shapes = {s.shape for s in stored}
    if len(shapes) != 1 or next(iter(shapes))[0] != next(iter(shapes))[1]:
        raise PlanarError(f"{images_dir}: images must be square and of one size, got {sorted(shapes)}")
    stored = np.stack(stored)
    return PlanarSet(tuple(f.name for f in files), stored ** GAMMA, stored.max(axis=-1) >= 1.0,
                     float(parameters["image_size"]), camera, light, power)


def write_planar(root: str | Path, images: np.ndarray, size: float, camera: np.ndarray, light: np.ndarray,
                 power: Sequence[float]) -> None:
    """Write linear ``images`` ``(K, R, R, 3)`` as a planar folder (clamped at 1, gamma 2.2, 8 bits)."""
    from svflash.io.images import write_png

    root = Path(root)
    for k, image in enumerate(images):
        write_png(root / "images" / f"{k:02d}.png", np.clip(image, 0.0, 1.0) ** (1 / GAMMA), srgb=False)
    parameters = {"image_size": size, "idx": list(range(len(images))), "camera_pos": np.asarray(camera).tolist(),
                  "light_pos": np.asarray(light).tolist(), "light_pow": list(power), "images_dir": "images"}
    (root / "parameters.json").write_text(json.dumps(parameters, indent=1))


def grid_points(resolution: int, size: float) -> np.ndarray:
    """``(R * R, 3)`` surface points of the pixel centres of an ``R x R`` grid, row-major."""
    centres = ((np.arange(resolution) + 0.5) / resolution - 0.5) * size
    ys, xs = np.meshgrid(-centres, centres, indexing="ij")
    return np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)


def grid_mesh(resolution: int, size: float) -> Tuple[np.ndarray, np.ndarray]:
    """A flat mesh: vertices ``(R * R, 3)`` at the grid's pixel centres, faces ``(2 (R-1)², 3)``
    counter-clockwise seen from +z."""
    index = np.arange(resolution * resolution).reshape(resolution, resolution)
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()      # row i (larger y), columns j, j + 1
    c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()        # row i + 1 (smaller y)
    faces = np.concatenate([np.stack([c, b, a], 1), np.stack([c, d, b], 1)])
    return grid_points(resolution, size), faces


def resample(planar: PlanarSet, resolution: int) -> Tuple[np.ndarray, np.ndarray]:
    """Images ``(K, R, R, 3)`` averaged (linear, by area) to ``resolution`` and a clamp mask
    ``(K, R, R)`` (True where any source pixel was clipped)."""
    import cv2

    if resolution == planar.images.shape[1]:
        return planar.images, planar.clamped
    size = (resolution, resolution)
    images = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in planar.images])
    clamped = np.stack([cv2.resize(c.astype(np.float64), size, interpolation=cv2.INTER_AREA) > 0
                        for c in planar.clamped])
    return images, clamped


def planar_observations(points: np.ndarray, images: np.ndarray, usable: np.ndarray, camera: np.ndarray,
                        light: np.ndarray, power: np.ndarray, dtype=torch.float64):
    """``Observations`` of grid ``points`` ``(P, 3)`` in photos ``images`` ``(K, R, R, 3)``
    (P = R²), keeping rows where ``usable`` ``(K, R, R)``; sorted by vertex then photo."""
    from svflash.types import Observations

    count, resolution = images.shape[0], images.shape[1]
    vertex, photo = np.nonzero(usable.reshape(count, -1).T)         # sorted by vertex, then photo
    p = points[vertex]
    to_light = light[photo] - p
    distance = np.linalg.norm(to_light, axis=1)
    light_dir = to_light / distance[:, None]
    view = camera[photo] - p
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    row, column = np.divmod(vertex, resolution)
    tensor = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)
    return Observations(
        vertex=torch.as_tensor(vertex, dtype=torch.long), photo=torch.as_tensor(photo, dtype=torch.long),
        pixel=tensor(np.stack([column + 0.5, row + 0.5], 1)),
        radiance=tensor(images.reshape(count, -1, 3)[photo, vertex]), light=tensor(light_dir), view=tensor(view),
        light_distance=tensor(distance), irradiance=tensor(power[None, :] / distance[:, None] ** 2),
        cos_light=tensor(light_dir[:, 2]), cos_view=tensor(view[:, 2]), confidence=tensor(np.ones(len(vertex))),
        num_vertices=len(points), num_photos=count)
