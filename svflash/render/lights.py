"""The light types of relighting and the lights files that describe them.

A light is a :class:`svflash.render.shade.PointLight`, a :class:`DirectionalLight` or an
:class:`svflash.render.envmap.EnvironmentMap` (:data:`Light`). :func:`lights_from_json` reads a
scene lights file's ``"lights"`` list (point, directional and envmap entries, see the
README), :func:`point_lights_from_json` a per-image lights file, and :func:`headlight` is
the light of a turntable given none. A file that cannot be used raises :class:`LightsError`
(defined beside :func:`svflash.render.envmap.load_envmap`, which raises it too), naming the
file, the entry and the fix.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import List, Sequence, Union

import torch
from torch import Tensor

from svflash.render.envmap import EnvironmentMap, LightsError, load_envmap
from svflash.render.shade import PointLight
from svflash.types import camera_centres

__all__ = ["DirectionalLight", "Light", "LightsError", "lights_from_json", "point_lights_from_json", "headlight"]


@dataclass(frozen=True)
class DirectionalLight:
    """A distant light: ``direction`` (3,) the way the light travels (from the light into the
    scene), ``irradiance`` (C,) on a surface facing it."""
    direction: Tensor
    irradiance: Tensor


Light = Union[PointLight, DirectionalLight, EnvironmentMap]


def _light_vector(entry: dict, key: str, where: str, dtype, device, non_negative: bool = False) -> Tensor:
    """``entry[key]`` as a tensor of 3 finite numbers (>= 0 with ``non_negative``); else an
    error naming ``where`` (the file and the entry)."""
    value = entry.get(key)
    if not isinstance(value, (list, tuple)) or len(value) != 3 or \
            not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise LightsError(f"{where} needs {key}: [3 finite numbers], got {value!r}")
    if non_negative and min(value) < 0:
        raise LightsError(f"{where}: {key} {value} is negative; light cannot be negative, give values >= 0")
    return torch.as_tensor(value, dtype=dtype, device=device)


def point_lights_from_json(entries: dict, source: str, dtype=torch.float32, device=None) -> dict:
    """Image name -> ``PointLight`` from a per-image lights file ``{name: {position, intensity}}``."""
    lights = {}
    for name, entry in entries.items():
        where = f"{source}: entry {name!r}"
        if not isinstance(entry, dict):
            raise LightsError(f"{where} needs position [x, y, z] and intensity [r, g, b]")
        lights[name] = PointLight(_light_vector(entry, "position", where, dtype, device),
                                  _light_vector(entry, "intensity", where, dtype, device, non_negative=True))
    return lights


def lights_from_json(entries: List[dict], source: str, dtype=torch.float32, device=None,
                     up: Sequence[float] = (0.0, 0.0, 1.0)) -> List[Light]:
    """Lights from a scene lights file's ``"lights"`` list (see the README); ``source`` is
    the file, for messages and for envmap paths relative to it."""
    base = Path(source).parent
    lights: List[Light] = []

    for index, entry in enumerate(entries):
        kind = entry.get("type") if isinstance(entry, dict) else None
        where = f"{source}: lights[{index}] ({kind})"
        if kind == "point":
            lights.append(PointLight(_light_vector(entry, "position", where, dtype, device),
                                     _light_vector(entry, "intensity", where, dtype, device, non_negative=True)))
        elif kind == "directional":
            direction = _light_vector(entry, "direction", where, dtype, device)
            if float(direction.norm()) == 0:
                raise LightsError(f"{source}: lights[{index}] direction is zero")
            lights.append(DirectionalLight(direction, _light_vector(entry, "irradiance", where, dtype, device,
                                                                    non_negative=True)))
        elif kind == "envmap":
            if not isinstance(entry.get("path"), str):
                raise LightsError(f"{source}: lights[{index}] (envmap) needs path: \"map.exr\"")
            path = Path(entry["path"])
            path = path if path.is_absolute() else base / path
            entry_up = entry.get("up", list(up))
            if not isinstance(entry_up, (list, tuple)) or len(entry_up) != 3:
                raise LightsError(f"{source}: lights[{index}] up must be [x, y, z]")
            _light_vector({"up": entry_up}, "up", where, dtype, device)
            scale, rotation = entry.get("scale", 1.0), entry.get("rotation_deg", 0.0)
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                       for v in (scale, rotation)) or scale < 0:
                raise LightsError(f"{where}: scale must be a number >= 0 and rotation_deg a number, "
                                  f"got {scale!r}, {rotation!r}")
            lights.append(load_envmap(path, float(scale), float(rotation), entry_up, dtype, device))
        else:
            raise LightsError(f"{source}: lights[{index}] has type {kind!r}; use point, directional or envmap")
    return lights


def headlight(world_to_camera: Tensor, vertices: Tensor, channels: int = 3) -> PointLight:
    """A point light at the camera centre giving irradiance 1 at the centre of the
    bounding box of ``vertices`` ``(P, 3)`` (the light of a turntable given no lights)."""
    camera_centre = camera_centres(world_to_camera)
    centre = 0.5 * (vertices.min(0).values + vertices.max(0).values)
    distance = float((camera_centre.to(centre) - centre).norm())
    return PointLight(camera_centre.to(centre), vertices.new_full((channels,), distance ** 2))
