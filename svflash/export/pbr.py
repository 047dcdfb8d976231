"""GGX fits of the tabulated basis NDFs and the per-vertex glTF metallic-roughness parameters.

**Fit per basis.** Basis b stores ``s_b(θh) = ρs_b·D_b(θh)`` per colour channel at the NDF
nodes (see :mod:`svflash.brdf.ndf`). It is fitted by ``k_b,c · D_GGX(θh; α_b)`` with one
``α_b`` for all channels and a colour ``k_b`` (for a GGX-made table, ``k = ρs``), minimising
the squared error of the *rendered co-located lobe*: at a flash next to the camera
(i = o, θh = θi = θo) the radiance factor ``f·cos θi`` of the specular part is
``s(θh)·G(θh)/(4 cos θh)`` with the V-groove G, so the residual is weighted by
``(G/(4 cos θh))²`` and integrated over the hemisphere of normals (``sin θh dθh``) for
``θh ≤ cutoff`` (the tabulated model is zero beyond it). The table is evaluated between its
nodes exactly as svflash does (linear in the node index). ``α`` is searched on a log grid of
256 values in [1e-3, 1] (96 per vertex; closed-form least-squares ``k`` for each α, all lobes at once), then
refined by a parabola through the three best grid errors. The error reported is
``sqrt(∫ residual² / ∫ target²)`` (relative RMS, same weights), per basis.

**Blend per vertex.** A vertex's specular lobe is the mixture ``Σ_b w_b s_b`` of tabulated
lobes, not one GGX. Each vertex gets its own least-squares GGX of that blended lobe (the same
fit and measure as per basis), so a vertex dominated by one basis gets that basis's fit. The
summary reports this per-vertex error (mean, 95th percentile, max) beside the error of the
plain linear blend ``α = Σ_b w_b α_b, k = Σ_b w_b k_b`` of the basis fits, for comparison.

**glTF mapping** (metallic-roughness; KHR_materials_specular only where it helps):
``roughness = sqrt(α_v)`` (glTF's α = roughness²); the Fresnel reflectance at normal
incidence ``F0 = k_v`` for ``fresnel: constant`` (F = 1 in svflash: ρs absorbs F), or
``k_v·((η-1)/(η+1))²`` for ``fresnel: schlick``. glTF mixes a dielectric and a metal by
``metallic`` m: the diffuse colour is ``(1 - m)·b`` (b = baseColor), scaled by ``1 - F`` (its
``fresnel_mix``), and ``F0 = m·b + (1 - m)·s`` with s the dielectric F0 (0.04 in core glTF;
``0.04·specularColorFactor·specularColorTexture`` with KHR_materials_specular, kept <= 0.08
here). ``metallic_parameters`` chooses, per vertex (baked like the other fields, by interpolation
across each face), the m of a 201-step grid in [0, 1] whose
least-squares b (and s) best match svflash's diffuse albedo ρd and F0 at v·h = 1 (the flash next
to the lens), both in albedo units: ``error = (|(1-s)(1-m)b - ρd|² + |F0' - F0|²) /
(|ρd|² + |F0|²)`` with ``F0' = m·b + (1-m)·s`` (glTF's fresnel_mix takes the dielectric's F from
its diffuse; the metal has none). So a conductor-like BRDF (high, coloured F0 over little diffuse) maps to
m = 1, b = F0; a dielectric with F0 <= 0.04 (0.08 with the extension) to m = 0, b = ρd/(1-s);
a strong white specular over a diffuse colour to a partial m (every viewer mixes the two
lobes linearly by m, so it reads the same everywhere). The extension is written only when it
lowers the mean error over the vertices by more than ``SPECULAR_EXTENSION_GAIN`` (coloured or
weak dielectric F0); without it no viewer has to convert it (Blender's importer turns it into
its own Specular/Specular Tint, lossily). The export summary reports the error per basis and
per vertex.

**Specular albedo** (the EXR map): ``Σ_b w_b ∫_{θh ≤ cutoff} s_b(θh) cos θh dω_h``, the
cosine-weighted hemispherical integral of the tabulated lobe (= ρs for an untruncated
normalised NDF), per channel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List

import numpy as np
import torch

from svflash.brdf.ndf import evaluate_ndf, ggx_ndf

__all__ = ["GgxFit", "QUADRATURE_POINTS", "DIELECTRIC_F0", "MAX_DIELECTRIC_F0", "SPECULAR_EXTENSION_GAIN",
           "lobe_quadrature", "table_values", "fit_lobes", "ggx_fits_of_basis", "fit_vertices", "linear_blend_error",
           "specular_albedo", "gltf_parameters", "metallic_parameters"]

QUADRATURE_POINTS = 512
DIELECTRIC_F0 = 0.04  # glTF's F0 of a dielectric with ior 1.5
MAX_DIELECTRIC_F0 = 0.08  # the largest dielectric F0 written with KHR_materials_specular (specularColorFactor 2)
SPECULAR_EXTENSION_GAIN = 0.01  # mean mapping error the extension must save to be written
METALLIC_STEPS = 201
ALPHA_RANGE = (1e-3, 1.0)
ALPHA_GRID = 256
VERTEX_POINTS, VERTEX_GRID = 128, 96  # cheaper per-vertex fits (parabolic refinement keeps α precise)


@dataclass(frozen=True)
class GgxFit:
    """One basis lobe as GGX: ``alpha`` (α = roughness²), ``colour`` (C,) k, ``error`` the
    relative RMS error of the rendered co-located lobe."""
    alpha: float
    colour: np.ndarray
    error: float

    @property
    def roughness(self) -> float:
        return math.sqrt(self.alpha)


def lobe_quadrature(num_bins: int, cutoff: float, points: int = QUADRATURE_POINTS):
    """Half-angles and weights for integrals of the co-located rendered lobe.

    Nodes are uniform in the NDF index ``u`` (dense near θh = 0, like the table) over
    ``[0, cutoff]``; a weight is ``(G/(4 cos θ))² sin θ dθ`` with the co-located V-groove G.

    Returns:
        theta ``(Q,)`` radians and weights ``(Q,)`` (numpy float64).
    """
    top = math.sqrt(cutoff / (math.pi / 2)) * (num_bins - 1)
    u = (np.arange(points) + 0.5) / points * top
    theta = (u / (num_bins - 1)) ** 2 * (math.pi / 2)
    dtheta_du = 2 * u / (num_bins - 1) ** 2 * (math.pi / 2)
    cosine = np.cos(theta)
    shadowing = np.minimum(1.0, 2 * cosine ** 2)
    factor = shadowing / (4 * cosine)
    return theta, factor ** 2 * np.sin(theta) * dtheta_du * (top / points)


def table_values(specular: np.ndarray, theta: np.ndarray, cutoff: float) -> np.ndarray:
    """Tabulated lobes ``(..., M)`` at half-angles ``theta (Q,)`` -> ``(..., Q)``, interpolated
    as svflash renders them (linear in the node index, zero beyond the cut-off)."""
    values = evaluate_ndf(torch.as_tensor(specular, dtype=torch.float64), torch.as_tensor(theta), cutoff)
    return np.moveaxis(values.numpy(), 0, -1)


def _ggx(theta: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """GGX NDF at ``theta (Q,)`` for ``alpha (N,)`` -> ``(N, Q)``."""
    return ggx_ndf(torch.as_tensor(theta), torch.as_tensor(alpha, dtype=torch.float64)[:, None]).numpy()


def _parabola_vertex(errors: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Sub-grid offset (in grid steps, within ±0.5) of the minimum of a parabola through the
    errors at ``best - 1, best, best + 1`` (``errors (N, G)``, ``best (N,)`` interior)."""
    rows = np.arange(len(best))
    left, middle, right = (errors[rows, best - 1], errors[rows, best], errors[rows, best + 1])
    curvature = left - 2 * middle + right
    offset = np.where(curvature > 0, 0.5 * (left - right) / np.where(curvature > 0, curvature, 1.0), 0.0)
    return np.clip(offset, -0.5, 0.5)


def fit_lobes(lobes: np.ndarray, theta: np.ndarray, weights: np.ndarray, grid_size: int = ALPHA_GRID):
    """Least-squares GGX of many lobes, one α per lobe shared by its channels.

    Minimises ``Σ_c Σ_q weights_q (lobes[n, c, q] - k_c D_GGX(θ_q; α))²``: a log grid of α
    with the closed-form k for each (all lobes at once, by matrix products), a parabolic
    refinement around the best grid point, then the closed-form k at the refined α.

    Args:
        lobes: ``(N, C, Q)`` lobe values at ``theta (Q,)``; weights: ``(Q,)`` quadrature;
        grid_size: log-spaced α values searched in [1e-3, 1].
    Returns:
        alpha ``(N,)``, colour ``(N, C)`` (non-negative), relative RMS error ``(N,)``.
    """
    grid = np.geomspace(*ALPHA_RANGE, grid_size)
    shapes = _ggx(theta, grid)  # (G, Q)
    norms = (shapes ** 2 * weights).sum(-1)  # (G,)
    energy = (lobes ** 2 * weights).sum((-2, -1))  # (N,)
    explained = np.einsum("ncq,gq->ncg", lobes * weights, shapes, optimize=True).clip(min=0) ** 2 / norms
    errors = energy[:, None] - explained.sum(1)  # (N, G)
    best = np.clip(np.argmin(errors, axis=1), 1, grid_size - 2)
    step = math.log(grid[1] / grid[0])
    log_alpha = np.log(grid[best]) + step * _parabola_vertex(errors, best)
    alpha = np.exp(log_alpha)
    shape = _ggx(theta, alpha)  # (N, Q)
    colour = np.einsum("ncq,nq->nc", lobes * weights, shape) / (shape ** 2 * weights).sum(-1, keepdims=True)
    colour = colour.clip(min=0)
    residual = ((lobes - colour[..., None] * shape[:, None]) ** 2 * weights).sum((-2, -1))
    error = np.sqrt(residual / np.maximum(energy, 1e-300))
    empty = energy <= 0
    return np.where(empty, 1.0, alpha), np.where(empty[:, None], 0.0, colour), np.where(empty, 0.0, error)


def ggx_fits_of_basis(basis: np.ndarray, cutoff: float) -> List[GgxFit]:
    """GGX fit of every basis of ``basis (B, C, M+1)`` (module docstring)."""
    theta, weights = lobe_quadrature(basis.shape[-1] - 1, cutoff)
    lobes = table_values(np.asarray(basis[..., 1:], np.float64), theta, cutoff)  # (B, C, Q)
    alpha, colour, error = fit_lobes(lobes, theta, weights)
    return [GgxFit(float(a), c, float(e)) for a, c, e in zip(alpha, colour, error)]


def fit_vertices(basis: np.ndarray, weights: np.ndarray, cutoff: float, chunk: int = 4096,
                 progress: bool = False):
    """Per-vertex GGX of the blended tabulated lobe ``Σ_b w_b s_b`` (module docstring).

    Args:
        basis: ``(B, C, M+1)``; weights: ``(P, B)``.
    Returns:
        alpha ``(P,)``, colour ``(P, C)``, relative RMS error ``(P,)``.
    """
    from svflash.progress import progress_bar

    theta, quadrature = lobe_quadrature(basis.shape[-1] - 1, cutoff, points=VERTEX_POINTS)
    tables = table_values(np.asarray(basis[..., 1:], np.float64), theta, cutoff)  # (B, C, Q)
    parts = []
    for start in progress_bar(range(0, len(weights), chunk), "fitting GGX per vertex", progress):
        lobes = np.einsum("pb,bcq->pcq", weights[start:start + chunk], tables)
        parts.append(fit_lobes(lobes, theta, quadrature, VERTEX_GRID))
    return tuple(np.concatenate(values) for values in zip(*parts))


def linear_blend_error(basis: np.ndarray, weights: np.ndarray, fits: List[GgxFit], cutoff: float,
                       chunk: int = 4096) -> np.ndarray:
    """``(P,)`` relative RMS error of the alternative blend ``α = Σ_b w_b α_b``,
    ``k = Σ_b w_b k_b`` against the blended tabulated lobe (for comparison in the summary)."""
    theta, quadrature = lobe_quadrature(basis.shape[-1] - 1, cutoff, points=VERTEX_POINTS)
    tables = table_values(np.asarray(basis[..., 1:], np.float64), theta, cutoff)
    alphas = np.array([f.alpha for f in fits])
    colours = np.stack([f.colour for f in fits])
    errors = []
    for start in range(0, len(weights), chunk):
        part = weights[start:start + chunk]
        lobes = np.einsum("pb,bcq->pcq", part, tables)
        model = (part @ colours)[..., None] * _ggx(theta, part @ alphas)[:, None]
        energy = (lobes ** 2 * quadrature).sum((-2, -1))
        residual = ((lobes - model) ** 2 * quadrature).sum((-2, -1))
        errors.append(np.sqrt(residual / np.maximum(energy, 1e-300)) * (energy > 0))
    return np.concatenate(errors)


def specular_albedo(basis: np.ndarray, cutoff: float) -> np.ndarray:
    """``(B, C)`` cosine-weighted hemispherical integral of each tabulated specular lobe:
    ``2π ∫_0^cutoff s(θ) cos θ sin θ dθ`` (midpoint rule in the node index)."""
    num_bins = basis.shape[-1] - 1
    top = math.sqrt(cutoff / (math.pi / 2)) * (num_bins - 1)
    points = 4 * QUADRATURE_POINTS
    u = (np.arange(points) + 0.5) / points * top
    theta = (u / (num_bins - 1)) ** 2 * (math.pi / 2)
    dtheta = 2 * u / (num_bins - 1) ** 2 * (math.pi / 2) * (top / points)
    values = table_values(np.asarray(basis[..., 1:], np.float64), theta, cutoff)  # (B, C, Q)
    return values @ (2 * math.pi * np.cos(theta) * np.sin(theta) * dtheta)


def gltf_parameters(diffuse: np.ndarray, colour: np.ndarray, alpha: np.ndarray, fresnel: str = "constant",
                    ior: float = 1.5) -> dict:
    """Per-point glTF values from svflash's (any leading shape ``...``).

    Args:
        diffuse: ``(..., 3)`` ρd blend; colour: ``(..., 3)`` GGX k; alpha: ``(...)``.
    Returns:
        ``base_colour (..., 3)`` (ρd/(1-F0), clipped to [0, 1]), ``roughness (...)``,
        ``f0 (..., 3)`` (clipped to [0, 1]).
    """
    scale = 1.0 if fresnel == "constant" else ((ior - 1) / (ior + 1)) ** 2
    f0 = np.clip(colour * scale, 0.0, 1.0)
    base = diffuse / np.maximum(1.0 - f0, 1e-3)
    return {"base_colour": np.clip(base, 0.0, 1.0), "roughness": np.sqrt(np.clip(alpha, 0.0, 1.0)), "f0": f0}


def _metallic_candidates(diffuse: np.ndarray, f0: np.ndarray, metallic: np.ndarray, free_dielectric: bool):
    """For each point (``diffuse``, ``f0`` ``(N, 3)``) and each candidate ``metallic`` (``(G,)``
    for all points, or ``(N, G)`` per point): base colour ``(N, G, 3)``, dielectric F0
    ``(N, G, 3)`` and relative error ``(N, G)`` (module docstring)."""
    m = (metallic[None, :] if metallic.ndim == 1 else metallic)[..., None]
    rho, k = diffuse[:, None, :], f0[:, None, :]
    dielectric = np.full(np.broadcast_shapes(rho.shape, m.shape), DIELECTRIC_F0)
    if free_dielectric:   # first guess from the diffuse equation with s = 0.04
        first = np.clip(rho / np.maximum((1.0 - DIELECTRIC_F0) * (1.0 - m), 1e-12), 0.0, 1.0)
        dielectric = np.clip((k - m * first) / np.maximum(1.0 - m, 1e-12), 0.0, MAX_DIELECTRIC_F0)
    # least squares of the two linear equations in b: (1-s)(1-m)·b = ρd, m·b = F0 - (1-m)·s
    diffuse_scale = (1.0 - dielectric) * (1.0 - m)
    target = k - (1.0 - m) * dielectric
    base = np.clip((diffuse_scale * rho + m * target) / np.maximum(diffuse_scale ** 2 + m ** 2, 1e-12), 0.0, 1.0)
    if free_dielectric:
        dielectric = np.clip((k - m * base) / np.maximum(1.0 - m, 1e-12), 0.0, MAX_DIELECTRIC_F0)
    achieved = m * base + (1.0 - m) * dielectric
    residual = ((((1.0 - dielectric) * (1.0 - m) * base - rho) ** 2).sum(-1) + ((achieved - k) ** 2).sum(-1))
    scale = (rho ** 2).sum(-1) + (k ** 2).sum(-1)
    return base, dielectric, residual / np.maximum(scale, 1e-12)


def metallic_parameters(diffuse: np.ndarray, f0: np.ndarray, free_dielectric: bool = False,
                        steps: int = METALLIC_STEPS, chunk: int = 65536) -> dict:
    """glTF metallic-roughness values that best reproduce svflash's diffuse albedo and F0 at
    v·h = 1 (module docstring), per point.

    The best of ``steps`` evenly spaced metallic values in [0, 1] is found coarse to fine
    (every ``sqrt(steps)``-th value, then the values around the best of those), which finds the
    grid's best value wherever the error is unimodal in m.

    Args:
        diffuse: ``(..., 3)`` ρd; f0: ``(..., 3)`` F0 in [0, 1] (``gltf_parameters``' f0);
        free_dielectric: the dielectric F0 may vary in [0, 0.08] per channel
            (KHR_materials_specular); else it is glTF's 0.04.
    Returns:
        ``base_colour (..., 3)``, ``metallic (...)``, ``dielectric_f0 (..., 3)`` and the relative
        ``error (...)``, all in [0, 1].
    """
    shape = np.shape(diffuse)[:-1]
    flat_diffuse = np.reshape(np.clip(diffuse, 0.0, None), (-1, 3)).astype(np.float64)
    flat_f0 = np.reshape(np.clip(f0, 0.0, 1.0), (-1, 3)).astype(np.float64)
    stride = max(1, int(round(math.sqrt(steps - 1))))
    coarse = np.arange(0, steps, stride)
    parts = {"base_colour": [], "metallic": [], "dielectric_f0": [], "error": []}
    for start in range(0, len(flat_diffuse), chunk):
        rho, k = flat_diffuse[start:start + chunk], flat_f0[start:start + chunk]
        rows = np.arange(len(rho))
        _, _, error = _metallic_candidates(rho, k, coarse / (steps - 1), free_dielectric)
        centre = coarse[np.argmin(error, axis=1)]                                  # (N,) grid index
        fine = np.clip(centre[:, None] + np.arange(-stride, stride + 1), 0, steps - 1)    # (N, 2 stride + 1)
        base, dielectric, error = _metallic_candidates(rho, k, fine / (steps - 1), free_dielectric)
        best = np.argmin(error, axis=1)
        parts["base_colour"].append(base[rows, best])
        parts["metallic"].append(fine[rows, best] / (steps - 1))
        parts["dielectric_f0"].append(dielectric[rows, best])
        parts["error"].append(error[rows, best])
    joined = {key: np.concatenate(values) if values else np.zeros((0, 3) if key in ("base_colour", "dielectric_f0")
                                                                   else (0,)) for key, values in parts.items()}
    return {key: value.reshape(shape + value.shape[1:]) for key, value in joined.items()}
