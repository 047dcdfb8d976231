"""Lat-long HDR environment maps: loading, the map's frame, direction <-> pixel conversions,
look-ups and importance sampling.

Environment maps are lat-long (equirectangular) images ``(C, H, W)``, ``W = 2H``, in
Blender's world convention for ``up = +z``: row 0 looks along ``up``, the left edge
(column 0) looks along ``e1`` and the columns turn toward ``e2 = e1 × up``; for ``up = +z``
``e1 = -x`` and ``e2 = +y``, so the centre column looks along ``+x`` and the column at a
quarter of the width along ``+y`` (Cycles' ``direction_to_equirectangular``).
``rotation_deg`` turns the map counter-clockwise about ``up``. The map is piecewise constant over its pixels.
The conversions take an :class:`EnvironmentMap`'s ``frame`` as it is, so a map in another
lat-long convention is described by its own orthonormal frame (benchmarks/merl_fit.py's is
the mirror image of this one).

Importance sampling: a pixel is drawn with probability proportional to its luminance times
``sin θ`` (its solid angle), by a marginal CDF over rows and a conditional CDF over the
columns of each row, then a uniform point inside it; the solid-angle density is
``p(ω) = P(pixel) · H W / (2 π² sin θ)``, the ``sin θ`` being the lat-long Jacobian
(:func:`build_sampler`, :func:`sample_envmap`, :func:`envmap_pdf`). The relighting
estimator that uses them is :mod:`svflash.render.relight`.

A map (or a lights file, :mod:`svflash.render.lights`) that cannot be used raises :class:`LightsError`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, Union

import numpy as np
import torch
from torch import Tensor

from svflash.errors import UserError
from svflash.geometry.mesh import safe_normalize

__all__ = ["EnvironmentMap", "EnvmapSampler", "LightsError", "luminance", "envmap_frame", "load_envmap",
           "pixel_directions", "uv_to_direction", "direction_to_uv", "lookup_envmap", "build_sampler",
           "sample_envmap", "envmap_pdf", "envmap_pdf_and_radiance"]


LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709


class LightsError(UserError, ValueError):
    """A lights file or environment map cannot be used; the message names the file and the fix."""


@dataclass(frozen=True)
class EnvironmentMap:
    """A lat-long HDR environment: ``radiance`` (C, H, W), ``frame`` (3, 3) rows ``e1, e2, up``."""
    radiance: Tensor
    frame: Tensor

    @property
    def height(self) -> int:
        return self.radiance.shape[1]

    @property
    def width(self) -> int:
        return self.radiance.shape[2]


def luminance(radiance: Tensor) -> Tensor:
    """Rec. 709 luminance of ``(C, ...)`` RGB (the mean for other channel counts) -> ``(...)``."""
    if radiance.shape[0] == 3:
        weights = radiance.new_tensor(LUMINANCE).view(3, *([1] * (radiance.dim() - 1)))
        return (radiance * weights).sum(0)
    return radiance.mean(0)


def envmap_frame(up: Sequence[float], rotation_deg: float = 0.0, dtype=torch.float64, device=None) -> Tensor:
    """``(3, 3)`` rows ``e1, e2, up`` of the map: ``e1`` minus the world axis least aligned
    with ``up``, made orthogonal to it (``-x`` for ``up = +z``), turned by ``rotation_deg``
    counter-clockwise about ``up`` (right-hand rule: the whole map turns); ``e2 = e1 × up``."""
    up_vector = safe_normalize(torch.as_tensor(up, dtype=torch.float64))
    axis = torch.zeros(3, dtype=torch.float64)
    axis[int(up_vector.abs().argmin())] = -1.0
    first = safe_normalize(axis - (axis @ up_vector) * up_vector)
    second = torch.linalg.cross(first, up_vector, dim=-1)
    angle = math.radians(rotation_deg)
    turned_first = math.cos(angle) * first - math.sin(angle) * second  # counter-clockwise about up
    turned_second = torch.linalg.cross(turned_first, up_vector, dim=-1)
    return torch.stack([turned_first, turned_second, up_vector]).to(dtype=dtype, device=device)


def load_envmap(path: Union[str, Path], scale: float = 1.0, rotation_deg: float = 0.0,
                up: Sequence[float] = (0.0, 0.0, 1.0), dtype=torch.float32, device=None) -> EnvironmentMap:
    """Read a lat-long HDR map (linear EXR, or any image :func:`read_image` reads) times ``scale``."""
    from svflash.io.images import read_image

    path = Path(path)
    if not path.is_file():
        raise LightsError(f"{path}: environment map not found; give a lat-long EXR (e.g. ../shared/data/envmaps/)")
    try:
        image = read_image(path, "linear")
    except UserError:
        raise
    except Exception as error:
        raise LightsError(f"{path}: cannot be read as an image ({error}); give a linear lat-long EXR") from None
    image = np.asarray(image, dtype=np.float64)
    if image.ndim == 2:
        image = image[..., None].repeat(3, axis=-1)
    height, width = image.shape[:2]
    if width != 2 * height:
        raise LightsError(f"{path}: {width}x{height} is not a lat-long map (width must be twice the height)")
    if not np.isfinite(image).all():
        raise LightsError(f"{path}: has NaN or infinite pixels; fix or clamp the map")
    image = np.clip(image, 0.0, None)  # lossy EXR compression leaves tiny negatives
    radiance = torch.as_tensor(image * scale, dtype=dtype, device=device).permute(2, 0, 1).contiguous()
    return EnvironmentMap(radiance, envmap_frame(up, rotation_deg, dtype, device))


def pixel_directions(env: EnvironmentMap) -> Tensor:
    """``(H, W, 3)`` world directions of the map's pixel centres."""
    rows = (torch.arange(env.height, dtype=env.frame.dtype, device=env.frame.device) + 0.5) / env.height
    cols = (torch.arange(env.width, dtype=env.frame.dtype, device=env.frame.device) + 0.5) / env.width
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    return uv_to_direction(env, torch.stack([u, v], dim=-1))


def uv_to_direction(env: EnvironmentMap, uv: Tensor) -> Tensor:
    """World unit directions ``(..., 3)`` of map coordinates ``uv`` ``(..., 2)`` in ``[0, 1]²``
    (u along the columns, v down the rows)."""
    theta = uv[..., 1] * math.pi
    phi = uv[..., 0] * 2 * math.pi
    local = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()], dim=-1)
    return local @ env.frame.to(local)


def direction_to_uv(env: EnvironmentMap, directions: Tensor) -> Tensor:
    """Map coordinates ``(..., 2)`` in ``[0, 1]²`` of world directions ``(..., 3)``."""
    local = safe_normalize(directions) @ env.frame.to(directions).T
    phi = torch.atan2(local[..., 1], local[..., 0]) % (2 * math.pi)
    theta = torch.acos(local[..., 2].clamp(-1.0, 1.0))
    return torch.stack([phi / (2 * math.pi), theta / math.pi], dim=-1)


def _uv_to_pixel(env: EnvironmentMap, uv: Tensor) -> tuple[Tensor, Tensor]:
    cols = (uv[..., 0] * env.width).long().clamp(0, env.width - 1)
    rows = (uv[..., 1] * env.height).long().clamp(0, env.height - 1)
    return rows, cols


def lookup_envmap(env: EnvironmentMap, directions: Tensor) -> Tensor:
    """Radiance ``(N, C)`` arriving from world directions ``(N, 3)`` (nearest pixel)."""
    rows, cols = _uv_to_pixel(env, direction_to_uv(env, directions))
    return env.radiance[:, rows, cols].T.to(directions)


@dataclass(frozen=True)
class EnvmapSampler:
    """Tables for importance sampling one map.

    Attributes:
        marginal: ``(H + 1,)`` CDF over rows (0 first, 1 last).
        conditional: ``(H, W + 1)`` CDF over the columns of each row.
        probability: ``(H, W)`` probability of drawing each pixel (sums to 1).
    """
    marginal: Tensor
    conditional: Tensor
    probability: Tensor


def _cdf(weights: Tensor) -> Tensor:
    """``(..., n + 1)`` normalised CDF of non-negative ``(..., n)`` weights (uniform where all are 0)."""
    total = weights.sum(-1, keepdim=True)
    weights = torch.where(total > 0, weights, torch.ones_like(weights))
    cumulative = weights.cumsum(-1)
    cumulative = cumulative / cumulative[..., -1:]
    return torch.cat([torch.zeros_like(cumulative[..., :1]), cumulative], dim=-1)


def build_sampler(env: EnvironmentMap) -> EnvmapSampler:
    """Luminance × ``sin θ`` weighted marginal (rows) and conditional (columns) CDFs."""
    dtype = torch.float64
    theta = (torch.arange(env.height, dtype=dtype, device=env.radiance.device) + 0.5) / env.height * math.pi
    weights = luminance(env.radiance.to(dtype)).clamp_min(0.0) * theta.sin().unsqueeze(-1)
    if float(weights.sum()) <= 0:
        weights = theta.sin().unsqueeze(-1).expand(env.height, env.width).clone()
    row_weights = weights.sum(-1)
    probability = weights / weights.sum()
    return EnvmapSampler(_cdf(row_weights), _cdf(weights), probability)


def _invert_cdf(cdf: Tensor, uniforms: Tensor) -> tuple[Tensor, Tensor]:
    """Bin index ``(N,)`` and position inside the bin in [0, 1) of uniforms ``(N,)`` in a
    1-D CDF ``(n + 1,)``."""
    index = (torch.searchsorted(cdf, uniforms.contiguous(), right=True) - 1).clamp(0, len(cdf) - 2)
    low, high = cdf[index], cdf[index + 1]
    offset = ((uniforms - low) / (high - low).clamp_min(1e-300)).clamp(0.0, 1.0 - 1e-12)
    return index, offset


def _invert_conditional(conditional: Tensor, rows: Tensor, uniforms: Tensor) -> tuple[Tensor, Tensor]:
    """Column ``(N,)`` and position inside it of uniforms ``(N,)`` in the conditional CDFs
    ``(H, W + 1)`` of ``rows`` ``(N,)``: one search in the rows laid end to end, row r
    shifted by r (so the whole table is sorted), without copying a row per sample."""
    height, width_plus_one = conditional.shape
    shifted = (conditional + torch.arange(height, dtype=conditional.dtype,
                                          device=conditional.device).unsqueeze(-1)).flatten()
    targets = rows.to(conditional.dtype) + uniforms
    position = torch.searchsorted(shifted, targets.contiguous(), right=True)
    index = (position - rows * width_plus_one - 1).clamp(0, width_plus_one - 2)
    low, high = conditional[rows, index], conditional[rows, index + 1]
    offset = ((uniforms - low) / (high - low).clamp_min(1e-300)).clamp(0.0, 1.0 - 1e-12)
    return index, offset


def sample_envmap(env: EnvironmentMap, sampler: EnvmapSampler, uniforms: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Draw directions by importance: ``uniforms`` ``(N, 2)`` in [0, 1).

    Returns:
        directions ``(N, 3)``, solid-angle density ``(N,)`` and radiance ``(N, C)``.
    """
    uniforms = uniforms.to(torch.float64)
    rows, row_offset = _invert_cdf(sampler.marginal, uniforms[:, 0])
    cols, col_offset = _invert_conditional(sampler.conditional, rows, uniforms[:, 1])
    uv = torch.stack([(cols + col_offset) / env.width, (rows + row_offset) / env.height], dim=-1)
    directions = uv_to_direction(env, uv)
    density = _solid_angle_density(env, sampler.probability[rows, cols], uv[:, 1])
    radiance = env.radiance[:, rows, cols].T
    dtype = env.radiance.dtype
    return directions.to(dtype), density.to(dtype), radiance


def _solid_angle_density(env: EnvironmentMap, probability: Tensor, v: Tensor) -> Tensor:
    sin_theta = (v * math.pi).sin().clamp_min(1e-12)
    return probability * env.height * env.width / (2 * math.pi ** 2 * sin_theta)


def envmap_pdf(env: EnvironmentMap, sampler: EnvmapSampler, directions: Tensor) -> Tensor:
    """Solid-angle density ``(N,)`` with which :func:`sample_envmap` draws ``directions`` ``(N, 3)``."""
    return envmap_pdf_and_radiance(env, sampler, directions)[0]


def envmap_pdf_and_radiance(env: EnvironmentMap, sampler: EnvmapSampler, directions: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`envmap_pdf` ``(N,)`` and the radiance ``(N, C)`` along ``directions`` ``(N, 3)``
    (as :func:`lookup_envmap`), from one look-up of their pixels."""
    uv = direction_to_uv(env, directions.to(torch.float64))
    rows, cols = _uv_to_pixel(env, uv)
    density = _solid_angle_density(env, sampler.probability[rows, cols], uv[:, 1]).to(directions)
    return density, env.radiance[:, rows, cols].T.to(directions)
