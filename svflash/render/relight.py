"""Relighting a reconstruction: point lights anywhere, directional lights and HDR environment
maps, shaded with the package's BRDF (the blended per-vertex basis, as :func:`render_view`),
with shadow rays cast against the mesh (trimesh + embree).

Environment lighting is a Monte Carlo estimate with env-map importance sampling
(:func:`estimate_envmap`); the maps themselves, their lat-long convention and their
sampling are in :mod:`svflash.render.envmap`, the light types and lights files in
:mod:`svflash.render.lights` and the shadow rays in :mod:`svflash.render.shadows`.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from svflash.brdf.options import BrdfModel
from svflash.geometry.mesh import face_normals, safe_normalize
from svflash.reflectance import tangent_frames
from svflash.render.envmap import (
    EnvironmentMap,
    EnvmapSampler,
    build_sampler,
    envmap_pdf_and_radiance,
    lookup_envmap,
    sample_envmap,
)
from svflash.render.lights import DirectionalLight, Light
from svflash.render.shade import (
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
from svflash.render.shadows import ShadowCaster
from svflash.types import State

__all__ = ["cosine_hemisphere", "sample_uniforms", "blend_basis", "evaluate_tables", "draw_directions",
           "estimate_envmap", "map_on_threads", "shade_surface", "render_relit"]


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
                    brdf: BrdfModel) -> Tensor:
    """BRDF values ``(K, C)`` of K samples, sample k of point ``owner[k]`` with that point's
    table (:func:`blend_basis`, ``(N, M + 1, C)``), unit ``light``, ``view`` and ``normal``
    ``(K, 3)``; equal to ``svflash.brdf.evaluate_brdf`` with the point's weights."""
    from svflash.brdf import design_rows

    count, nodes, channels = tables.shape
    rows = design_rows(light, view, normal, num_bins=nodes - 1, **brdf.brdf_kwargs())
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
                    visibility=None, brdf: Optional[BrdfModel] = None, sampling: str = "envmap",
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
    brdf = BrdfModel() if brdf is None else brdf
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


def shade_surface(state: State, surface: SurfacePoints, lights: Sequence[Light], brdf: BrdfModel,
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
                 seed: int = 0, rasterizer=None, background: bool = False, brdf: Optional[BrdfModel] = None,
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
    brdf = BrdfModel.of(state) if brdf is None else brdf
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
