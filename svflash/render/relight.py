"""Relighting a reconstruction: point lights anywhere, directional lights and HDR environment
maps, shaded with the package's BRDF (the blended per-vertex basis, as :func:`render_view`),
with shadow rays cast against the mesh (trimesh + embree).

Environment maps are lat-long (equirectangular) images ``(C, H, W)``, ``W = 2H``, in
Blender's world convention for ``up = +z``: row 0 looks along ``up``, the left edge
(column 0) looks along ``e1`` and the columns turn toward ``e2 = e1 × up``; for ``up = +z``
``e1 = -x`` and ``e2 = +y``, so the centre column looks along ``+x`` and the column at a
quarter of the width along ``+y`` (Cycles' ``direction_to_equirectangular``).
``rotation_deg`` turns the map counter-clockwise about ``up``. The map is piecewise constant over its pixels.

Environment lighting is a Monte Carlo estimate with env-map importance sampling: a pixel
is drawn with probability proportional to its luminance times ``sin θ`` (its solid angle),
by a marginal CDF over rows and a conditional CDF over the columns of each row, then a
uniform point inside it; the solid-angle density is
``p(ω) = P(pixel) · H W / (2 π² sin θ)``, the ``sin θ`` being the lat-long Jacobian.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from svflash.errors import UserError
from svflash.geometry.mesh import face_normals, safe_normalize
from svflash.reflectance import tangent_frames
from svflash.render.shade import (
    BrdfOptions,
    PointLight,
    SurfacePoints,
    box_downsample,
    check_supersample,
    pixel_rays,
    point_light_rays,
    shade_direct,
    supersampled_camera,
    visible_surface,
)
from svflash.types import State, camera_centres

__all__ = ["DirectionalLight", "EnvironmentMap", "EnvmapSampler", "LightsError", "Light", "envmap_frame",
           "load_envmap", "pixel_directions", "uv_to_direction", "direction_to_uv", "lookup_envmap",
           "build_sampler", "sample_envmap", "envmap_pdf", "envmap_pdf_and_radiance", "cosine_hemisphere",
           "sample_uniforms", "ShadowCaster", "blend_basis", "evaluate_tables", "draw_directions", "estimate_envmap",
           "map_on_threads", "shade_surface", "render_relit", "luminance", "headlight", "lights_from_json",
           "point_lights_from_json"]

LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709


class LightsError(UserError, ValueError):
    """A lights file or environment map cannot be used; the message names the file and the fix."""


@dataclass(frozen=True)
class DirectionalLight:
    """A distant light: ``direction`` (3,) the way the light travels (from the light into the
    scene), ``irradiance`` (C,) on a surface facing it."""
    direction: Tensor
    irradiance: Tensor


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


Light = Union[PointLight, DirectionalLight, EnvironmentMap]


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


class ShadowCaster:
    """Shadow rays against one mesh, as batched embree occlusion queries (embreex, the
    library under trimesh's embree intersector): any number of rays in one call, split over
    ``threads`` (embree runs without the GIL), each stopping at its first blocker.

    Args:
        vertices: ``(P, 3)``; faces: ``(F, 3)``.
        offset: how far rays start off the surface, along its geometric normal (scene units;
            default 1e-4 of the bounding-box diagonal).
        threads: parallel queries (default ``torch.get_num_threads()``).
    """

    def __init__(self, vertices: Tensor, faces: Tensor, offset: Optional[float] = None,
                 threads: Optional[int] = None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices_np = vertices.detach().cpu().double().numpy()
        low, high = vertices_np.min(0), vertices_np.max(0)
        self._centre = 0.5 * (low + high)  # embree is float32: query about the mesh's own centre
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=(vertices_np - self._centre).astype(np.float32),
                     indices=faces.detach().cpu().numpy().astype(np.int32))
        self._scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32) / math.sqrt(3), query="OCCLUDED")
        diagonal = float(np.linalg.norm(high - low))
        self.offset = 1e-4 * diagonal if offset is None else offset
        self.threads = max(1, torch.get_num_threads() if threads is None else int(threads))

    def origins(self, points: Tensor, geometric_normals: Tensor, directions: Tensor) -> Tensor:
        """Ray starts ``(N, 3)``: ``points`` moved off the surface to the side ``directions`` leave by."""
        side = torch.sign((geometric_normals * directions).sum(-1, keepdim=True))
        return points + self.offset * side * geometric_normals

    def blocked(self, origins: np.ndarray, directions: np.ndarray, limits: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the ray from each of ``origins`` ``(N, 3)`` (world frame) along unit
        ``directions`` ``(N, 3)`` meets the mesh within ``limits`` ``(N,)`` (inf: at any distance;
        numpy arrays of any float type, queried in float32)."""
        origins = np.ascontiguousarray(origins - self._centre, dtype=np.float32)
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        limits = np.ascontiguousarray(np.maximum(limits, 0.0), dtype=np.float32)  # embree: tfar < 0 reads as blocked
        import threading

        # parallel only from the main thread: render_relit's chunk workers call this already in
        # parallel (threads of threads would oversubscribe the cores)
        parallel = len(origins) >= 1 << 15 and threading.current_thread() is threading.main_thread()
        parts = np.array_split(np.arange(len(origins)), self.threads) if parallel else [None]

        def query(part):
            index = slice(None) if part is None else slice(part[0], part[-1] + 1)
            return self._scene.run(origins[index], directions[index], dists=limits[index], query="OCCLUDED") != -1

        if len(parts) == 1:
            return query(parts[0])
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(len(parts)) as pool:
            return np.concatenate(list(pool.map(query, parts)))

    def visible(self, points: Tensor, geometric_normals: Tensor, directions: Tensor,
                distances: Optional[Tensor] = None) -> Tensor:
        """``(N,)`` bool: nothing blocks the ray from each point along unit ``directions`` ``(N, 3)``
        (up to ``distances`` ``(N,)`` when given, e.g. a point light's distance)."""
        if len(points) == 0:
            return torch.zeros(0, dtype=torch.bool, device=points.device)
        origins = self.origins(points, geometric_normals, directions).detach().cpu().numpy()
        rays = directions.detach().cpu().numpy()
        if distances is None:
            limits = np.full(len(origins), np.inf, np.float32)
        else:
            limits = distances.detach().cpu().double().numpy() - self.offset
        return torch.as_tensor(~self.blocked(origins, rays, limits), device=points.device)


def cosine_hemisphere(normal: Tensor, uniforms: Tensor) -> Tensor:
    """Cosine-weighted directions ``(N, 3)`` about unit ``normal`` ``(N, 3)`` (density
    ``max(n·ω, 0) / π``) from ``uniforms`` ``(N, 2)`` in [0, 1)."""
    radius = uniforms[:, 0].sqrt()
    phi = 2 * math.pi * uniforms[:, 1]
    height = (1 - uniforms[:, 0]).clamp_min(0).sqrt()
    tangent, bitangent = tangent_frames(normal)
    return (radius * phi.cos()).unsqueeze(-1) * tangent + (radius * phi.sin()).unsqueeze(-1) * bitangent + \
        height.unsqueeze(-1) * normal


SAMPLING = ("mis", "envmap")


def sample_uniforms(count: int, samples: int, generator: Optional[torch.Generator] = None,
                    quasi_random: bool = True) -> Tensor:
    """``(count, samples, 2)`` float64 in [0, 1): per point, a scrambled Sobol set shifted by
    an independent uniform offset modulo 1 (Cranley-Patterson rotation: each point's
    estimate stays unbiased, its samples stratified), or plain uniforms."""
    if not quasi_random:
        return torch.rand(count, samples, 2, generator=generator, dtype=torch.float64)
    shift = torch.rand(count, 1, 2, generator=generator, dtype=torch.float64)
    seed = int(torch.randint(0, 2 ** 31 - 1, (1,), generator=generator))
    points = torch.quasirandom.SobolEngine(2, scramble=True, seed=seed).draw(samples, dtype=torch.float64)
    return (points.unsqueeze(0) + shift) % 1.0


def blend_basis(basis: Tensor, weights: Tensor) -> Tensor:
    """Each point's own BRDF table ``(N, M + 1, C)`` (diffuse, then the NDF nodes), the basis
    ``(B, C, M + 1)`` blended by ``weights`` ``(N, B)``: the BRDF is linear in its table, so
    evaluating it costs one table's lookups per sample instead of B."""
    return torch.einsum("nb,bcm->nmc", weights, basis)


def evaluate_tables(tables: Tensor, owner: Tensor, light: Tensor, view: Tensor, normal: Tensor,
                    brdf: BrdfOptions) -> Tensor:
    """BRDF values ``(K, C)`` of K samples, sample k of point ``owner[k]`` with that point's
    table (:func:`blend_basis`, ``(N, M + 1, C)``), unit ``light``, ``view`` and ``normal``
    ``(K, 3)``; equal to ``svflash.brdf.evaluate_brdf`` with the point's weights."""
    from svflash.brdf import design_rows

    count, nodes, channels = tables.shape
    rows = design_rows(light, view, normal, num_bins=nodes - 1, **brdf.as_kwargs())
    flat = tables.reshape(count * nodes, channels)
    first = owner * nodes
    low = first + 1 + rows.index_low
    return rows.diffuse.unsqueeze(-1) * flat[first] + rows.weight_low.unsqueeze(-1) * flat[low] + \
        rows.weight_high.unsqueeze(-1) * flat[low + 1]


def draw_directions(env: EnvironmentMap, sampler: EnvmapSampler, uniforms: Tensor, normal: Tensor,
                    sampling: str = "envmap") -> tuple[Tensor, Tensor, Tensor]:
    """The sample directions of :func:`estimate_envmap`, for ``uniforms`` ``(N, S, 2)`` and
    unit normals ``(N, 3)``: ``envmap`` draws all S from the map; ``mis`` the first
    ``ceil(S/2)`` of each point from the map, the rest cosine-weighted about its normal.

    Returns:
        directions ``(N S, 3)``, the density each was drawn with ``(N S,)`` (for ``mis`` the
        mixture ``(n_env p_env + n_cos p_cos) / S``) and the map's radiance along it ``(N S, C)``,
        in ``normal``'s dtype, sample s of point n at row ``n S + s``.
    """
    if sampling not in SAMPLING:
        raise ValueError(f"sampling={sampling!r}; use one of {', '.join(SAMPLING)}")
    count, samples = uniforms.shape[:2]
    if sampling == "envmap":
        directions, density, radiance = sample_envmap(env, sampler, uniforms.reshape(-1, 2))
        return directions.to(normal), density.to(normal), radiance.to(normal)
    from_envmap = (samples + 1) // 2
    from_cosine = samples - from_envmap
    envmap_dirs, envmap_density, envmap_radiance = sample_envmap(env, sampler,
                                                                 uniforms[:, :from_envmap].reshape(-1, 2))
    cosine_dirs = cosine_hemisphere(normal.repeat_interleave(from_cosine, dim=0),
                                    uniforms[:, from_envmap:].reshape(-1, 2).to(normal))
    cosine_envmap_density, cosine_radiance = envmap_pdf_and_radiance(env, sampler, cosine_dirs)

    def per_point(envmap_part: Tensor, cosine_part: Tensor) -> Tensor:  # (N S, ...), sample s of n at n S + s
        return torch.cat([envmap_part.to(normal).view(count, from_envmap, *envmap_part.shape[1:]),
                          cosine_part.to(normal).view(count, from_cosine, *cosine_part.shape[1:])], dim=1).flatten(0, 1)

    directions = per_point(envmap_dirs, cosine_dirs)
    cosine_density = (normal.repeat_interleave(samples, dim=0) * directions).sum(-1).clamp_min(0) / math.pi
    envmap_density = per_point(envmap_density.unsqueeze(-1), cosine_envmap_density.unsqueeze(-1)).squeeze(-1)
    density = (from_envmap * envmap_density + from_cosine * cosine_density) / samples
    return directions, density, per_point(envmap_radiance, cosine_radiance)


def estimate_envmap(basis: Tensor, weights: Tensor, normal: Tensor, view: Tensor, env: EnvironmentMap,
                    sampler: EnvmapSampler, samples: int, generator: Optional[torch.Generator] = None,
                    visibility=None, brdf: Optional[BrdfOptions] = None, sampling: str = "envmap",
                    quasi_random: bool = True) -> Tensor:
    """Per-sample Monte Carlo estimates of the radiance reflected toward ``view``.

    ``sampling="envmap"``: ``L(ω) f(ω, o) cos θ / p_env(ω)`` with ω drawn by env-map importance
    sampling. ``"mis"``: ``ceil(S/2)`` samples from the env map, the rest cosine-weighted
    about the normal, each weighted by the balance heuristic, i.e. divided by the mixture
    density ``(n_env p_env + n_cos p_cos) / S`` (robust where the bright part of the map is
    below the horizon).

    All N S samples at once: the samples below each point's horizon (which reflect nothing)
    are dropped, the rest go to ``visibility`` in one batch, and the BRDF of those still lit
    is evaluated from each point's blended table (:func:`blend_basis`).

    Args:
        basis: ``(B, C, M + 1)``; weights: ``(N, B)``; normal, view: ``(N, 3)`` unit.
        visibility: None, or a function ``(directions (K, 3), point index (K,)) -> bool (K,)``.
        quasi_random: stratified samples (see :func:`sample_uniforms`) instead of plain uniforms.
    Returns:
        ``(N, S, C)`` one estimate per sample (their mean over S is the estimate).
    """
    brdf = BrdfOptions() if brdf is None else brdf
    count, channels = len(normal), basis.shape[1]
    uniforms = sample_uniforms(count, samples, generator, quasi_random).to(normal.device)
    directions, density, radiance = draw_directions(env, sampler, uniforms, normal, sampling)
    owner = torch.arange(count, device=normal.device).repeat_interleave(samples)
    cos_light = (normal[owner] * directions).sum(-1)
    keep = (cos_light > 0).nonzero().squeeze(-1)
    if visibility is not None and len(keep):
        keep = keep[visibility(directions[keep], owner[keep])]
    values = normal.new_zeros(count * samples, channels)
    if len(keep):
        points = owner[keep]
        reflected = evaluate_tables(blend_basis(basis, weights).to(normal), points, directions[keep], view[points],
                                    normal[points], brdf)
        values[keep] = reflected * radiance[keep] * (cos_light[keep] / density[keep].clamp_min(1e-30)).unsqueeze(-1)
    return values.view(count, samples, channels)


def shade_surface(state: State, surface: SurfacePoints, lights: Sequence[Light], brdf: BrdfOptions,
                  samples: int = 64, shadows: Optional[ShadowCaster] = None,
                  generator: Optional[torch.Generator] = None, samplers: Optional[dict] = None,
                  sampling: str = "envmap") -> Tensor:
    """Radiance ``(N, C)`` of the surface points toward their view, summed over ``lights``.

    Point and directional lights are evaluated exactly; environment maps with ``samples``
    directions per point (``sampling``: see :func:`estimate_envmap`). ``shadows`` (a
    :class:`ShadowCaster`) masks light that the mesh blocks, for every light; None shades unshadowed.
    """
    total = torch.zeros(len(surface), state.basis.shape[1], dtype=state.dtype, device=state.device)
    samplers = {} if samplers is None else samplers
    for light in lights:
        if isinstance(light, EnvironmentMap):
            sampler = samplers.get(id(light)) or build_sampler(light)
            samplers[id(light)] = sampler
            estimates = estimate_envmap(state.basis, surface.weights(state), surface.normals(state), surface.view,
                                        light, sampler, samples, generator, _visibility(state, surface, shadows),
                                        brdf, sampling)
            total = total + estimates.mean(1)
        elif isinstance(light, PointLight):
            total = total + shade_direct(state, surface, *point_light_rays(light, surface.points), brdf, shadows)
        elif isinstance(light, DirectionalLight):
            direction = (-safe_normalize(light.direction.to(surface.points))).expand(len(surface), 3)
            irradiance = light.irradiance.to(surface.points).expand(len(surface), -1)
            total = total + shade_direct(state, surface, direction, None, irradiance, brdf, shadows)
        else:
            raise TypeError(f"unknown light type {type(light).__name__}")
    return total


def _visibility(state: State, surface: SurfacePoints, shadows: Optional[ShadowCaster]):
    """The ``visibility`` of :func:`estimate_envmap` for ``surface``'s points: None without ``shadows``."""
    if shadows is None:
        return None
    geometric = face_normals(state.vertices, surface.faces)

    def visibility(directions: Tensor, owner: Tensor) -> Tensor:
        return shadows.visible(surface.points[owner], geometric[owner], directions)

    return visibility


def map_on_threads(function, *arguments: Sequence, workers: Optional[int] = None):
    """Yield ``function(*a)`` for the ``zip(*arguments)``, in order, computed on ``workers``
    threads (default ``torch.get_num_threads()``) with torch on one thread meanwhile (torch
    releases the GIL inside its operations). An exception, Ctrl-C included, cancels the
    calls not started and waits only for those running."""
    from concurrent.futures import ThreadPoolExecutor

    workers = max(1, torch.get_num_threads() if workers is None else int(workers))
    torch_threads = torch.get_num_threads()
    pool = ThreadPoolExecutor(workers)
    torch.set_num_threads(1)
    try:
        yield from pool.map(function, *arguments)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        torch.set_num_threads(torch_threads)


def render_relit(state: State, intrinsics: Tensor, world_to_camera: Tensor, width: int, height: int,
                 lights: Sequence[Light], samples: int = 64, shadows: Union[bool, ShadowCaster] = True,
                 seed: int = 0, rasterizer=None, background: bool = False, brdf: Optional[BrdfOptions] = None,
                 rows_per_chunk: int = 1 << 18, samplers: Optional[dict] = None,
                 sampling: str = "envmap", progress: bool = False, supersample: int = 1,
                 workers: Optional[int] = None) -> tuple[Tensor, Tensor]:
    """Render one view of ``state`` under ``lights`` (point, directional, environment maps).

    Args:
        samples: Monte Carlo samples per pixel for each environment map (with ``supersample``
            s, each of the s² sub-pixels takes ``ceil(samples / s²)``, so the cost stays).
        sampling: ``mis`` (env map + cosine, balance heuristic) or ``envmap`` (env map only).
        shadows: True (build a :class:`ShadowCaster`), False, or a caster to reuse.
        background: show the first environment map behind the object.
        rows_per_chunk: pixels × samples shaded at once (memory bound).
        progress: a progress bar over the chunks of pixels.
        supersample: s² samples per pixel on a regular grid, averaged (antialiased edges); a
            ``rasterizer``, if given, must be of the supersampled size.
        seed: the image's samples: chunk k of pixels draws from its own generator, seeded by
            the k-th draw of ``seed``'s, so the image does not depend on ``workers``.
        workers: chunks of pixels shaded at once, each on one torch thread (default
            ``torch.get_num_threads()``): parallel without torch's per-operation threads,
            which stall on a machine busy with other work.
    Returns:
        radiance ``(C, H, W)`` and coverage ``(H, W)`` bool.
    """
    if state.basis is None or state.weights is None:
        raise ValueError("cannot render a state without basis BRDFs and weights; run the brdf and weights stages")
    check_supersample(supersample, width, height, rasterizer)
    brdf = BrdfOptions.of(state.brdf_model) if brdf is None else brdf
    caster = ShadowCaster(state.vertices, state.faces) if shadows is True else (shadows or None)
    fine, fine_width, fine_height = supersampled_camera(intrinsics, width, height, supersample)
    samples = max(1, math.ceil(samples / supersample ** 2))
    surface, covered = visible_surface(state, fine, world_to_camera, fine_width, fine_height, rasterizer)
    samplers = {} if samplers is None else samplers
    for light in lights:
        if isinstance(light, EnvironmentMap) and id(light) not in samplers:
            samplers[id(light)] = build_sampler(light)
    image = torch.zeros(state.basis.shape[1], fine_height, fine_width, dtype=state.dtype, device=state.device)
    has_envmap = any(isinstance(light, EnvironmentMap) for light in lights)
    chunk = max(1, rows_per_chunk // max(1, samples)) if has_envmap else rows_per_chunk
    starts = list(range(0, len(surface), chunk))
    seeds = torch.randint(0, 2 ** 62, (len(starts),), generator=torch.Generator().manual_seed(seed)).tolist()

    def shade_chunk(start: int, chunk_seed: int) -> tuple[SurfacePoints, Tensor]:
        part = surface.select(slice(start, start + chunk))
        generator = torch.Generator().manual_seed(chunk_seed)
        return part, shade_surface(state, part, lights, brdf, samples, caster, generator, samplers, sampling)

    from contextlib import closing

    from svflash.progress import progress_bar

    with closing(map_on_threads(shade_chunk, starts, seeds, workers=workers)) as shaded:  # torch's threads back
        for part, values in progress_bar(shaded, "shading", progress, total=len(starts)):   # even on an error
            image[:, part.ys, part.xs] = values.T
    if background:
        envmaps = [light for light in lights if isinstance(light, EnvironmentMap)]
        if envmaps:
            _paint_background(image, covered, envmaps[0], fine, world_to_camera)
    return box_downsample(image, covered, supersample)


def _paint_background(image: Tensor, covered: Tensor, env: EnvironmentMap, intrinsics: Tensor,
                      world_to_camera: Tensor) -> None:
    """Fill the uncovered pixels of ``image`` ``(C, H, W)`` with the map seen along their rays."""
    ys, xs = (~covered).nonzero(as_tuple=True)
    if len(ys) == 0:
        return
    pixels = torch.stack([xs, ys], dim=-1).to(image.dtype) + 0.5
    _, directions = pixel_rays(pixels, intrinsics.to(image.dtype), world_to_camera.to(image.dtype))
    image[:, ys, xs] = lookup_envmap(env, directions).T.to(image)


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
