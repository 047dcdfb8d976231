"""Turntable sequences: cameras orbiting a mesh, and the frames written as an animated GIF."""
from __future__ import annotations

import math
from pathlib import Path
from typing import List, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

__all__ = ["orbit_poses", "turntable_views", "write_gif"]


def orbit_poses(vertices: Tensor, count: int, resolution: int, elevation_deg: float = 20.0,
                fov_deg: float = 30.0, up: Sequence[float] = (0.0, 0.0, 1.0),
                margin: float = 1.1) -> Tuple[Tensor, Tensor]:
    """``count`` cameras evenly spaced on a circle around the mesh, looking at its centre.

    The circle is about the ``up`` axis through the bounding-box centre, ``elevation_deg``
    above the horizontal plane, far enough that the bounding sphere (times ``margin``) fits
    the field of view ``fov_deg``.

    Args:
        vertices: ``(P, 3)`` mesh vertices.
    Returns:
        intrinsics ``(count, 3, 3)`` and OpenCV world-to-camera ``(count, 4, 4)`` (float64).
    """
    from svflash.render.envmap import envmap_frame
    from svflash.synth import look_at

    points = vertices.detach().cpu().double().numpy()
    centre = 0.5 * (points.min(0) + points.max(0))
    radius = float(np.linalg.norm(points - centre, axis=-1).max())
    distance = margin * radius / math.sin(math.radians(fov_deg) / 2)
    first, second, up_axis = envmap_frame(up).numpy()
    elevation = math.radians(elevation_deg)
    poses = []
    for k in range(count):
        azimuth = 2 * math.pi * k / count
        horizontal = math.cos(azimuth) * first + math.sin(azimuth) * second
        offset = distance * (math.cos(elevation) * horizontal + math.sin(elevation) * up_axis)
        poses.append(look_at(centre + offset, centre, up_axis))
    focal = 0.5 * resolution / math.tan(math.radians(fov_deg) / 2)
    intrinsics = np.array([[focal, 0, resolution / 2], [0, focal, resolution / 2], [0, 0, 1.0]])
    return torch.as_tensor(np.repeat(intrinsics[None], count, 0)), torch.as_tensor(np.stack(poses))


def write_gif(path: Path, frames: List[Path], fps: float = 12.0) -> None:
    """An endlessly looping GIF (pillow) of PNG ``frames``, ``fps`` frames per second."""
    from PIL import Image

    images = [Image.open(frame).convert("RGB") for frame in frames]
    palettes = [image.quantize(colors=256, method=Image.Quantize.MEDIANCUT) for image in images]
    path.parent.mkdir(parents=True, exist_ok=True)
    palettes[0].save(path, save_all=True, append_images=palettes[1:], duration=int(round(1000 / fps)), loop=0,
                     disposal=2)


def turntable_views(vertices: Tensor, count: int, resolution: int, elevation_deg: float = 20.0,
                    fov_deg: float = 30.0, up: Sequence[float] = (0.0, 0.0, 1.0), dtype=torch.float32,
                    device=None) -> List[tuple]:
    """``(name, intrinsics (3, 3), world_to_camera (4, 4), width, height)`` of the frames
    ``frame_000 ...`` of :func:`orbit_poses`."""
    intrinsics, poses = orbit_poses(vertices, count, resolution, elevation_deg, fov_deg, up)
    return [(f"frame_{k:03d}", intrinsics[k].to(dtype=dtype, device=device),
             poses[k].to(dtype=dtype, device=device), resolution, resolution) for k in range(count)]
