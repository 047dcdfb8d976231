"""Fit one svflash basis BRDF to the θd = 5° slice of measured BRDFs (the paper's Figure 8).

Nam et al. 2018 fit their reflectance model (METHOD.md, "Reflectance model") to the
θd = 5° slice of each of the 100 MERL BRDFs with noise of 1/10 of the signal added, and
score renderings of the fit against the measured BRDF: 34.50 dB mean PSNR with a constant
Fresnel factor vs 12.98 dB with a fixed index of refraction. This benchmark repeats that
experiment with svflash's own model and solver, on the neural encodings of the MERL set
(and of the RGL isotropic set, ``--set rgl``) described in ../shared/data/SOURCES.md.

Protocol (everything seeded by ``--seed``):

Reference BRDF
    The neural BRDF of each material (MLP 6 -> 21 -> 21 -> 3, ReLU, ReLU, ``max(exp(x)-1, 0)``,
    weights from the ``.h5`` read out of the zip, kernels (in, out)), evaluated at the
    Rusinkiewicz input ``(sin θh, 0, cos θh, sin θd cos φd, sin θd sin φd, cos θd)``.
    :func:`load_neural_brdf` returns it as a torch callable ``f(θh, θd, φd) -> (N, 3)``.

Samples
    The slice θd = 5° on a ``--theta-h-bins`` x ``--phi-d-bins`` grid (default 90 x 180):
    θh_j = ((j + 0.5) / 90)² · 90° (Matusik's square-root spacing, bin centres) and
    φd_k = (k + 0.5) · 180° / 180 (φd in [0, π), the rest follows from reciprocity).
    Directions: n = z, h = (sin θh, 0, cos θh), d = (sin θd cos φd, sin θd sin φd, cos θd),
    light i = R_y(θh) d and view o = R_y(θh) (-dx, -dy, dz) (the standard inverse of
    Rusinkiewicz's change of variables). Samples with n·i <= 0 or n·o <= 0 are dropped.
    Noise: independent zero-mean Gaussian per sample and colour channel with standard
    deviation 0.1 x the sample's value (``--noise 0.1``), i.e. mean |noise| = 0.08 x signal.

Fit
    One basis ``[ρd, ρs·F·D(θ_1..90)]`` per colour channel (90 NDF nodes, cut-off 60°):
    sparse rows Φ from ``svflash.brdf.design_rows`` (``fresnel="constant"``, or ``"schlick"``
    with η = 1.5 for the fixed-IOR variant), normal equations by
    ``svflash.solvers.accumulate_normal_equations`` and the constrained QP (ρd >= 0,
    D non-increasing, non-negative, zero past 60°) by ``svflash.solvers.basis_least_squares``.
    The least squares is in BRDF space (targets: the noisy f values); rows are weighted by
    ``--weighting``: ``cos2`` (default, r = cos² θi, i.e. least squares of the reflected
    radiance f cos θi, the quantity every rendering and photo sees), ``cos`` (r = cos θi),
    ``cos_sin`` (r = cos θi · sin θh, the paper's weights of its weight/normal solves) or
    ``none``. On the 100 MERL materials the four differ by < 1 dB in the headline
    (cos2 34.01, cos 33.95, cos_sin 33.86, none 33.09 dB, seed 0); cos2 is the default
    because it is the radiance-space fit and scored best.

Renderings (identical geometry and light samples for reference and fit)
    An orthographic sphere (``--resolution`` R, default 128: R x R pixels, the disk of radius
    R/2, n = (x, y, sqrt(1 - x² - y²)), view o = +z at every pixel), radiance
    ``Σ_k f(i_k, o) L_k (n·i_k)`` under four lightings, each its own image:

    * ``env``: ../shared/data/envmaps/studio.exr (lat-long; the point at u across the columns
      and v down the rows of the map, both in [0, 1], is the direction at polar angle θ = π v
      from +y and azimuth φ = 2π u - π, ω = (sin θ sin φ, cos θ, sin θ cos φ), so the map's
      centre column lies behind the camera at +z: the mirror image of svflash's own
      (Blender's) convention, hence the map's frame ``ENVMAP_FRAME``). ``--env-samples``
      K = 256 directions drawn once (seeded) by ``svflash.render.envmap.sample_envmap`` (a
      pixel with probability ∝ luminance x sin θ, a uniform point inside it), each carrying
      radiance L / (K · p(ω)), p the solid-angle density; the same K directions for every
      pixel, material and BRDF (a fixed quadrature of the map, not a noisy per-pixel estimate).
    * ``dir0``, ``dir30``, ``dir60``: one white directional light of unit irradiance at 0°,
      30°, 60° from the view direction (rotated about +y), so that θd = 0°, 15°, 30°
      (and every θh) count, not only the fitted 5° slice.

Tone mapping and score (protocol ``srgb_p99``, the headline)
    Per image, exposure s = 1 / (99th percentile of the reference's RGB values over the
    sphere's pixels, the three channels pooled); both images are mapped by
    ``sRGB(clamp(s x, 0, 1))`` (the piecewise IEC 61966-2-1 curve) and
    PSNR = 10 log10(1 / MSE) over the sphere's pixels and the three channels (peak 1).
    A material's headline PSNR is the mean of its four images' PSNRs (dB); the set's is the
    mean over materials. A second protocol, ``linear_max`` (no clamp, no gamma, peak = the
    reference image's maximum, linear MSE), is reported alongside, because the headline
    number moves by several dB with the tone mapping alone (METHOD.md). Extra grazing
    directional lights at 90° and 120° from the view (θd = 45°, 60°) are scored as a
    diagnostic (``--no-grazing`` skips them), outside the headline. A second diagnostic,
    ``imposed_ior``, renders the constant-F coefficients with Schlick's F (η = 1.5)
    multiplied in afterwards, without refitting: one reading of the paper's "fixed IOR"
    (the IOR imposed on ρs) under which the fit cannot absorb F(5°) ≈ F0 = 0.04.

Measured (seed 0, defaults; about 2.5 min for MERL on one core)
    MERL, 100 materials: headline 34.01 dB constant F / 33.63 dB fixed IOR (medians 34.68 /
    34.07); directional lights only 36.10 / 36.10; env only 27.76 / 26.25; linear_max
    44.69 / 44.36; F imposed on the constant-F fit 22.79. RGL, 51 materials: 28.19 / 27.90
    (directional 29.29 / 29.29, env 24.90 / 23.73). The env score is converged in the
    quadrature (K = 1024 or 4096 directions move it by < 0.5 dB): it is low because the map's
    lamps and floor light the sphere at θd up to ~60-90°, which a θd = 5° slice does not
    observe. A fixed IOR does not collapse here: the fit absorbs Schlick's F(5°) ≈ 0.04
    into ρs·D, and F(θd)/F(5°) stays within 1 % up to θd ≈ 35° (1.05 at 45°, 1.75 at 60°),
    so the two variants differ only under grazing θd (env, 120° light).

Usage::

    python benchmarks/merl_fit.py --set merl --json merl.json --plot merl.png
    python benchmarks/merl_fit.py --set rgl --json rgl.json --plot rgl.png
    python benchmarks/merl_fit.py --materials 5          # quick look

The data are read straight out of the zips (nothing is extracted or copied).
"""
from __future__ import annotations

import argparse
import io
import json
import math
import os
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from svflash.brdf import cutoff_index, design_rows, evaluate_brdf  # noqa: E402
from svflash.io.images import linear_to_srgb  # noqa: E402
from svflash.render.envmap import EnvironmentMap, build_sampler, load_envmap, sample_envmap  # noqa: E402
from svflash.solvers import accumulate_normal_equations, basis_least_squares  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SETS = {"merl": DATA / "brdf" / "merl_nbrdf.zip", "rgl": DATA / "brdf" / "rgl_isotropic_nbrdf.zip"}
ENVMAP = DATA / "envmaps" / "studio.exr"
# Rows e1, e2, up of the map's frame (svflash.render.envmap.EnvironmentMap): row 0 looks along +y,
# column 0 along -z and the quarter column along -x (the benchmark's convention, module
# docstring). svflash's envmap_frame would give e2 = e1 × up = +x, the mirror image.
ENVMAP_FRAME = ((0.0, 0.0, -1.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0))

NUM_BINS = 90
CUTOFF = math.radians(60.0)
IOR = 1.5
THETA_D = math.radians(5.0)
VARIANTS = (("constant_f", "constant"), ("fixed_ior", "schlick"))
PAPER = {"constant_f": 34.50, "fixed_ior": 12.98}

NeuralBRDF = Callable[[Tensor, Tensor, Tensor], Tensor]
VectorBRDF = Callable[[Tensor, Tensor, Tensor], Tensor]


# ----------------------------------------------------------------------------------------
# The neural BRDFs
# ----------------------------------------------------------------------------------------

def list_materials(zip_path: Path) -> List[str]:
    """Names of the materials (``.h5`` files at the zip's top folder), sorted."""
    with zipfile.ZipFile(zip_path) as archive:
        names = [Path(n).stem for n in archive.namelist()
                 if n.endswith(".h5") and len(Path(n).parts) == 2]
    return sorted(names)


def neural_weights(zip_path: Path, name: str) -> List[Tuple[np.ndarray, np.ndarray]]:
    """``[(kernel (in, out), bias (out,))]`` of the three dense layers, read with h5py."""
    import h5py

    with zipfile.ZipFile(zip_path) as archive:
        member = next(n for n in archive.namelist()
                      if n.endswith(".h5") and Path(n).stem == name and len(Path(n).parts) == 2)
        payload = archive.read(member)
    layers = []
    with h5py.File(io.BytesIO(payload), "r") as handle:
        for layer in ("dense_1", "dense_2", "dense_3"):
            group = handle[layer][layer]
            layers.append((np.asarray(group["kernel:0"]), np.asarray(group["bias:0"])))
    return layers


def rusinkiewicz_input(theta_h: Tensor, theta_d: Tensor, phi_d: Tensor) -> Tensor:
    """``(N, 6)`` network input ``(sin θh, 0, cos θh, sin θd cos φd, sin θd sin φd, cos θd)``."""
    sin_d = torch.sin(theta_d)
    return torch.stack([torch.sin(theta_h), torch.zeros_like(theta_h), torch.cos(theta_h),
                        sin_d * torch.cos(phi_d), sin_d * torch.sin(phi_d), torch.cos(theta_d)], dim=-1)


def load_neural_brdf(zip_path, name: str, *, dtype: torch.dtype = torch.float32,
                     chunk_size: int = 1 << 18) -> NeuralBRDF:
    """The neural BRDF ``name`` of a zip as a batched torch callable.

    Args:
        zip_path: the ``*_nbrdf.zip`` file.
        name: material name (the ``.h5`` file's stem, e.g. ``"alum-bronze"``).
        dtype: evaluation dtype (the stored weights are float32).
        chunk_size: rows evaluated at once (bounds the temporaries).
    Returns:
        ``f(theta_h, theta_d, phi_d) -> (N, 3)``: the BRDF value (MERL scale, no cosine) at
        Rusinkiewicz angles in radians, each ``(N,)``; output dtype ``dtype``.
    """
    layers = [(torch.as_tensor(k, dtype=dtype), torch.as_tensor(b, dtype=dtype))
              for k, b in neural_weights(Path(zip_path), name)]
    (k1, b1), (k2, b2), (k3, b3) = layers

    def brdf(theta_h: Tensor, theta_d: Tensor, phi_d: Tensor) -> Tensor:
        x = rusinkiewicz_input(*(torch.as_tensor(a, dtype=dtype).reshape(-1) for a in (theta_h, theta_d, phi_d)))
        out = torch.empty(x.shape[0], 3, dtype=dtype)
        for start in range(0, x.shape[0], chunk_size):
            chunk = x[start:start + chunk_size]
            hidden = torch.relu(torch.addmm(b1, chunk, k1))
            hidden = torch.relu(torch.addmm(b2, hidden, k2))
            out[start:start + chunk_size] = torch.clamp_min(torch.expm1(torch.addmm(b3, hidden, k3)), 0.0)
        return out

    brdf.name = name  # type: ignore[attr-defined]
    return brdf


# ----------------------------------------------------------------------------------------
# Rusinkiewicz coordinates
# ----------------------------------------------------------------------------------------

def rusinkiewicz_to_vectors(theta_h: Tensor, theta_d: Tensor, phi_d: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Unit light, view and normal ``(N, 3)`` of Rusinkiewicz angles (φh = 0, n = +z).

    ``h = (sin θh, 0, cos θh)``, ``d = (sin θd cos φd, sin θd sin φd, cos θd)``;
    light = R_y(θh) d, view = R_y(θh) (-dx, -dy, dz) (the mirror of d about h).
    """
    sin_d, cos_d = torch.sin(theta_d), torch.cos(theta_d)
    dx, dy, dz = sin_d * torch.cos(phi_d), sin_d * torch.sin(phi_d), cos_d
    sin_h, cos_h = torch.sin(theta_h), torch.cos(theta_h)

    def rotate(x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        return torch.stack([cos_h * x + sin_h * z, y, -sin_h * x + cos_h * z], dim=-1)

    light = rotate(dx, dy, dz)
    view = rotate(-dx, -dy, dz)
    normal = torch.zeros_like(light)
    normal[..., 2] = 1.0
    return light, view, normal


def vectors_to_rusinkiewicz(light: Tensor, view: Tensor, normal: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Rusinkiewicz angles ``(θh, θd, φd)`` of unit light/view/normal ``(N, 3)``; φd in (-π, π].

    With h = normalize(i + o), b = normalize(n × h) (any tangent when h = n) and
    t = b × h: θh = angle(n, h), d = (i·t, i·b, i·h) in the half-vector frame.
    """
    half = light + view
    half = half / half.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    cross = torch.linalg.cross(normal, half, dim=-1)
    sin_h = cross.norm(dim=-1)
    cos_h = (normal * half).sum(-1)
    theta_h = torch.atan2(sin_h, cos_h)
    # fallback tangent where h is (anti)parallel to n: any vector orthogonal to n
    helper = torch.where((normal[..., :1].abs() < 0.9), torch.tensor([1.0, 0.0, 0.0], dtype=normal.dtype),
                         torch.tensor([0.0, 1.0, 0.0], dtype=normal.dtype))
    fallback = torch.linalg.cross(normal, helper, dim=-1)
    degenerate = (sin_h < 1e-12).unsqueeze(-1)
    binormal = torch.where(degenerate, fallback, cross)
    binormal = binormal / binormal.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    tangent = torch.linalg.cross(binormal, half, dim=-1)
    dx = (light * tangent).sum(-1)
    dy = (light * binormal).sum(-1)
    dz = (light * half).sum(-1)
    theta_d = torch.atan2(torch.sqrt(dx * dx + dy * dy), dz)
    phi_d = torch.atan2(dy, dx)
    return theta_h, theta_d, phi_d


def neural_on_vectors(brdf: NeuralBRDF) -> VectorBRDF:
    """A ``f(θh, θd, φd)`` callable as ``f(light, view, normal) -> (N, 3)`` (0 below horizons)."""

    def on_vectors(light: Tensor, view: Tensor, normal: Tensor) -> Tensor:
        angles = vectors_to_rusinkiewicz(light, view, normal)
        values = brdf(*angles)
        valid = ((light * normal).sum(-1) > 0) & ((view * normal).sum(-1) > 0)
        return values * valid.unsqueeze(-1).to(values.dtype)

    return on_vectors


def model_on_vectors(basis: Tensor, fresnel: str, ior: float = IOR, cutoff: float = CUTOFF) -> VectorBRDF:
    """svflash's model (``evaluate_brdf`` with one basis, weight 1) as ``f(light, view, normal)``."""

    def on_vectors(light: Tensor, view: Tensor, normal: Tensor) -> Tensor:
        dtype = light.dtype
        weights = torch.ones(light.shape[0], 1, dtype=dtype)
        return evaluate_brdf(basis.to(dtype), weights, light, view, normal, cutoff=cutoff,
                             fresnel=fresnel, ior=ior)

    return on_vectors


# ----------------------------------------------------------------------------------------
# Samples of the θd = 5° slice and the fit
# ----------------------------------------------------------------------------------------

@dataclass
class Slice:
    """Valid samples of the θd slice: angles ``(N,)`` and unit vectors ``(N, 3)``, float64."""

    theta_h: Tensor
    theta_d: Tensor
    phi_d: Tensor
    light: Tensor
    view: Tensor
    normal: Tensor


def slice_samples(theta_h_bins: int = 90, phi_d_bins: int = 180, theta_d: float = THETA_D) -> Slice:
    """The θd slice on Matusik's θh bin centres x uniform φd in [0, π); below-horizon samples dropped."""
    j = torch.arange(theta_h_bins, dtype=torch.float64)
    theta_h = ((j + 0.5) / theta_h_bins) ** 2 * (math.pi / 2)
    phi_d = (torch.arange(phi_d_bins, dtype=torch.float64) + 0.5) * (math.pi / phi_d_bins)
    th, pd = torch.meshgrid(theta_h, phi_d, indexing="ij")
    th, pd = th.reshape(-1), pd.reshape(-1)
    td = torch.full_like(th, theta_d)
    light, view, normal = rusinkiewicz_to_vectors(th, td, pd)
    keep = (light[:, 2] > 0) & (view[:, 2] > 0)
    return Slice(th[keep], td[keep], pd[keep], light[keep], view[keep], normal[keep])


def add_noise(values: Tensor, relative_std: float, generator: torch.Generator) -> Tensor:
    """``values + N(0, (relative_std · values)²)``, independent per entry."""
    noise = torch.randn(values.shape, generator=generator, dtype=values.dtype)
    return values + relative_std * values * noise


def row_weights(samples: Slice, weighting: str) -> Optional[Tensor]:
    """Least-squares row weights: ``none``, ``cos`` (cos θi), ``cos_sin`` (cos θi sin θh) or ``cos2``
    (cos² θi: least squares of the reflected radiance f cos θi)."""
    cos_light = samples.light[:, 2]
    if weighting == "none":
        return None
    if weighting == "cos":
        return cos_light
    if weighting == "cos_sin":
        return cos_light * torch.sin(samples.theta_h)
    if weighting == "cos2":
        return cos_light * cos_light
    raise ValueError(f"unknown weighting {weighting!r}")


def fit_merl_basis(samples: Slice, targets: Tensor, fresnel: str, *, weighting: str = "cos",
                   num_bins: int = NUM_BINS, cutoff: float = CUTOFF, ior: float = IOR,
                   max_iter: int = 20000) -> Tensor:
    """One basis BRDF fitted to BRDF values ``targets (N, 3)`` at the slice's samples.

    Returns:
        ``(1, 3, num_bins + 1)`` float64 coefficients ``[ρd, ρs·F·D(θ_1..M)]`` per channel.
    """
    rows = design_rows(samples.light, samples.view, samples.normal, num_bins=num_bins, cutoff=cutoff,
                       fresnel=fresnel, ior=ior)
    columns = torch.stack([torch.zeros_like(rows.index_low), 1 + rows.index_low, 2 + rows.index_low], dim=-1)
    values = torch.stack([rows.diffuse, rows.weight_low, rows.weight_high], dim=-1)
    equations = accumulate_normal_equations(columns, values, targets.to(torch.float64), row_weights(samples, weighting),
                                            num_bins + 1)
    result = basis_least_squares(equations.gram, equations.rhs, cutoff_index(num_bins, cutoff), num_bases=1,
                                 constant=equations.constant, max_iter=max_iter)
    solution = result.solution
    if not bool(torch.isfinite(solution).all()):
        raise RuntimeError("basis fit returned non-finite coefficients")
    return solution.reshape(3, 1, num_bins + 1).transpose(0, 1).contiguous()


# ----------------------------------------------------------------------------------------
# Renderings and scores
# ----------------------------------------------------------------------------------------

@dataclass(eq=False)
class Scene:
    """One lighting of the sphere: (pixel, light direction) pairs with n·i > 0.

    Attributes:
        name: lighting name.
        pixel: ``(Q,)`` long index into the sphere's pixels.
        light, view, normal: ``(Q, 3)`` unit vectors.
        radiance: ``(Q, 3)`` the pair's weight ``L_k ΔΩ_k/(K p_k) (n·i)`` (or ``E (n·i)``).
        num_pixels: number of sphere pixels.
        resolution: image side R.
    """

    name: str
    pixel: Tensor
    light: Tensor
    view: Tensor
    normal: Tensor
    radiance: Tensor
    num_pixels: int
    resolution: int


def sphere_normals(resolution: int, dtype: torch.dtype = torch.float32) -> Tuple[Tensor, Tensor]:
    """Normals ``(P, 3)`` of the orthographic unit sphere's pixels and their ``(P,)`` flat image index."""
    centres = (torch.arange(resolution, dtype=torch.float64) + 0.5) / resolution * 2.0 - 1.0
    y, x = torch.meshgrid(-centres, centres, indexing="ij")
    r2 = x * x + y * y
    inside = (r2 < 1.0).reshape(-1)
    normal = torch.stack([x, y, torch.sqrt((1.0 - r2).clamp_min(0.0))], dim=-1).reshape(-1, 3)
    return normal[inside].to(dtype), torch.nonzero(inside).reshape(-1)


def read_envmap(path: Path) -> EnvironmentMap:
    """A lat-long EXR (negative values clipped to 0) as float64, in the benchmark's frame."""
    radiance = load_envmap(path, dtype=torch.float64).radiance
    return EnvironmentMap(radiance, torch.tensor(ENVMAP_FRAME, dtype=torch.float64))


def envmap_directions(env: EnvironmentMap, count: int, seed: int) -> Tuple[Tensor, Tensor]:
    """``count`` directions ``(K, 3)`` importance-sampled from a lat-long map, radiance ``(K, 3)``.

    ``svflash.render.envmap.sample_envmap`` with seeded uniforms: pixel probability ∝
    luminance · sin θ, a uniform point inside the pixel; each sample carries ``L / (K p(ω))``.
    """
    uniforms = torch.rand(count, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    directions, density, radiance = sample_envmap(env, build_sampler(env), uniforms)
    return directions, radiance / (count * density.unsqueeze(-1))


def make_scene(name: str, normals: Tensor, directions: Tensor, radiance: Tensor, resolution: int) -> Scene:
    """All (pixel, direction) pairs with n·i > 0 of a set of distant lights."""
    cosine = normals @ directions.T  # (P, K)
    pixel, light_index = torch.nonzero(cosine > 0, as_tuple=True)
    light = directions[light_index]
    normal = normals[pixel]
    view = torch.zeros_like(normal)
    view[:, 2] = 1.0
    weight = radiance[light_index] * cosine[pixel, light_index].unsqueeze(-1)
    return Scene(name, pixel, light, view, normal, weight, normals.shape[0], resolution)


def make_scenes(resolution: int = 128, env_samples: int = 256, seed: int = 0,
                angles_deg: Sequence[float] = (0.0, 30.0, 60.0), envmap_path: Optional[Path] = ENVMAP,
                dtype: torch.dtype = torch.float32) -> List[Scene]:
    """The env-map scene (if ``envmap_path``) and one directional scene per angle from the view."""
    normals, _ = sphere_normals(resolution, dtype)
    scenes = []
    if envmap_path is not None:
        directions, radiance = envmap_directions(read_envmap(Path(envmap_path)), env_samples, seed)
        scenes.append(make_scene("env", normals, torch.as_tensor(directions, dtype=dtype),
                                 torch.as_tensor(radiance, dtype=dtype), resolution))
    for angle in angles_deg:
        a = math.radians(angle)
        direction = torch.tensor([[math.sin(a), 0.0, math.cos(a)]], dtype=dtype)
        scenes.append(make_scene(f"dir{angle:g}", normals, direction, torch.ones(1, 3, dtype=dtype), resolution))
    return scenes


def render(scene: Scene, brdf: VectorBRDF, chunk_size: int = 1 << 19) -> Tensor:
    """``(P, 3)`` linear radiance ``Σ_k f(i_k, o) L_k (n·i_k)`` at the sphere's pixels."""
    image = torch.zeros(scene.num_pixels, 3, dtype=scene.radiance.dtype)
    for start in range(0, scene.pixel.shape[0], chunk_size):
        stop = start + chunk_size
        values = brdf(scene.light[start:stop], scene.view[start:stop], scene.normal[start:stop])
        image.index_add_(0, scene.pixel[start:stop], values.to(image.dtype) * scene.radiance[start:stop])
    return image


def srgb(x: Tensor) -> Tensor:
    """IEC 61966-2-1 sRGB encoding of linear values in [0, 1] (``svflash.io.images.linear_to_srgb``)."""
    return torch.as_tensor(linear_to_srgb(x.detach().cpu().numpy()), device=x.device)


def exposure(reference: Tensor) -> float:
    """1 / the 99th percentile of the reference's values (channels pooled); 1 if that is 0."""
    level = float(torch.quantile(reference.reshape(-1).to(torch.float64), 0.99))
    return 1.0 / level if level > 0 else 1.0


def psnr_srgb_p99(reference: Tensor, test: Tensor) -> float:
    """Headline protocol: exposure from the reference's 99th percentile, clamp, sRGB, peak 1."""
    scale = exposure(reference)
    a = srgb((reference.to(torch.float64) * scale).clamp(0.0, 1.0))
    b = srgb((test.to(torch.float64) * scale).clamp(0.0, 1.0))
    mse = float(((a - b) ** 2).mean())
    return 10.0 * math.log10(1.0 / max(mse, 1e-20))


def psnr_linear_max(reference: Tensor, test: Tensor) -> float:
    """Linear HDR protocol: no clamp, no gamma, peak = the reference's maximum."""
    reference, test = reference.to(torch.float64), test.to(torch.float64)
    peak = float(reference.max())
    mse = float(((reference - test) ** 2).mean())
    return 10.0 * math.log10(max(peak, 1e-30) ** 2 / max(mse, 1e-30))


# ----------------------------------------------------------------------------------------
# The benchmark
# ----------------------------------------------------------------------------------------

def score_material(reference: VectorBRDF, fits: Dict[str, VectorBRDF], scenes: Sequence[Scene],
                   grazing: Sequence[Scene] = ()) -> Dict[str, dict]:
    """Per variant: per-scene PSNR under both protocols, and the headline (mean over ``scenes``)."""
    out: Dict[str, dict] = {key: {"srgb_p99": {}, "linear_max": {}, "grazing_srgb_p99": {}} for key in fits}
    for is_grazing, scene in [(False, s) for s in scenes] + [(True, s) for s in grazing]:
        truth = render(scene, reference)
        for key, fit in fits.items():
            image = render(scene, fit)
            if is_grazing:
                out[key]["grazing_srgb_p99"][scene.name] = psnr_srgb_p99(truth, image)
            else:
                out[key]["srgb_p99"][scene.name] = psnr_srgb_p99(truth, image)
                out[key]["linear_max"][scene.name] = psnr_linear_max(truth, image)
    for key in fits:
        out[key]["headline"] = float(np.mean(list(out[key]["srgb_p99"].values())))
        out[key]["headline_linear_max"] = float(np.mean(list(out[key]["linear_max"].values())))
    return out


def run(set_name: str = "merl", materials: Optional[int] = None, seed: int = 0, resolution: int = 128,
        env_samples: int = 256, theta_h_bins: int = 90, phi_d_bins: int = 180, noise: float = 0.1,
        weighting: str = "cos2", grazing: bool = True, imposed: bool = True, zip_path: Optional[Path] = None,
        envmap_path: Optional[Path] = ENVMAP, verbose: bool = True) -> dict:
    """Fit and score every material of a set; returns the JSON-ready result dictionary."""
    zip_path = Path(zip_path) if zip_path is not None else SETS[set_name]
    names = list_materials(zip_path)
    if materials is not None:
        names = names[:materials]
    samples = slice_samples(theta_h_bins, phi_d_bins)
    scenes = make_scenes(resolution, env_samples, seed, envmap_path=envmap_path)
    grazing_scenes = make_scenes(resolution, env_samples, seed, angles_deg=(90.0, 120.0), envmap_path=None) \
        if grazing else []
    generator = torch.Generator().manual_seed(seed)
    records = []
    start = time.perf_counter()
    for number, name in enumerate(names):
        neural = load_neural_brdf(zip_path, name)
        clean = neural(samples.theta_h, samples.theta_d, samples.phi_d).to(torch.float64)
        targets = add_noise(clean, noise, generator)
        bases = {key: fit_merl_basis(samples, targets, mode, weighting=weighting) for key, mode in VARIANTS}
        fits = {key: model_on_vectors(bases[key], mode) for key, mode in VARIANTS}
        if imposed:
            # diagnostic: the constant-F coefficients with Schlick's F imposed afterwards (not refitted)
            fits["imposed_ior"] = model_on_vectors(bases["constant_f"], "schlick")
        scores = score_material(neural_on_vectors(neural), fits, scenes, grazing_scenes)
        record = {"name": name,
                  "psnr_constant_f": scores["constant_f"]["headline"],
                  "psnr_fixed_ior": scores["fixed_ior"]["headline"],
                  "per_lighting": {key: scores[key]["srgb_p99"] for key in scores},
                  "linear_max": {key: scores[key]["linear_max"] for key in scores},
                  "psnr_linear_max_constant_f": scores["constant_f"]["headline_linear_max"],
                  "psnr_linear_max_fixed_ior": scores["fixed_ior"]["headline_linear_max"],
                  "grazing": {key: scores[key]["grazing_srgb_p99"] for key in scores},
                  "psnr_imposed_ior": scores["imposed_ior"]["headline"] if imposed else None,
                  "rho_d": bases["constant_f"][0, :, 0].tolist()}
        records.append(record)
        if verbose:
            print(f"[{number + 1:3d}/{len(names)}] {name:32s} constant F {record['psnr_constant_f']:6.2f} dB   "
                  f"fixed IOR {record['psnr_fixed_ior']:6.2f} dB   ({time.perf_counter() - start:6.1f} s)",
                  flush=True)
    elapsed = time.perf_counter() - start
    mean = {key: float(np.mean([r[f"psnr_{key}"] for r in records])) for key, _ in VARIANTS}
    lightings = [s.name for s in scenes]
    result = {
        "mean_psnr_db": mean,
        "materials": records,
        "set": set_name,
        "median_psnr_db": {key: float(np.median([r[f"psnr_{key}"] for r in records])) for key, _ in VARIANTS},
        "per_lighting_mean_psnr_db": {key: {s: float(np.mean([r["per_lighting"][key][s] for r in records]))
                                            for s in lightings} for key, _ in VARIANTS},
        "linear_max_mean_psnr_db": {key: float(np.mean([r[f"psnr_linear_max_{key}"] for r in records]))
                                    for key, _ in VARIANTS},
        "grazing_mean_psnr_db": {key: {s.name: float(np.mean([r["grazing"][key][s.name] for r in records]))
                                       for s in grazing_scenes} for key, _ in VARIANTS},
        "imposed_ior_mean_psnr_db": (float(np.mean([r["psnr_imposed_ior"] for r in records])) if imposed else None),
        "imposed_ior_per_lighting_mean_psnr_db": (
            {s: float(np.mean([r["per_lighting"]["imposed_ior"][s] for r in records])) for s in lightings}
            if imposed else None),
        "paper_mean_psnr_db": PAPER,
        "protocol": {
            "samples": f"theta_d = 5 deg; {theta_h_bins} theta_h at ((j+0.5)/{theta_h_bins})^2 * 90 deg x "
                       f"{phi_d_bins} phi_d at (k+0.5)*180/{phi_d_bins} deg; below-horizon samples dropped "
                       f"({samples.theta_h.shape[0]} kept)",
            "noise": f"zero-mean Gaussian, std = {noise} x value, per sample and channel, seed {seed}",
            "fit": f"one basis, {NUM_BINS} NDF bins, cutoff 60 deg, BRDF-space least squares, "
                   f"row weights {weighting}; fixed_ior = Schlick with ior {IOR}",
            "render": f"orthographic sphere {resolution}x{resolution}; lightings {lightings}: studio.exr with "
                      f"{env_samples} importance-sampled directions (seed {seed}) and unit directional lights "
                      f"at 0/30/60 deg from the view",
            "tonemap": "per image: exposure 1/p99(reference RGB over sphere pixels), clamp [0,1], sRGB curve; "
                       "PSNR peak 1 over sphere pixels x 3 channels; material = mean over its images",
            "seed": seed,
            "weighting": weighting,
            "resolution": resolution,
            "env_samples": env_samples,
        },
        "seconds": elapsed,
    }
    return result


def print_table(result: dict) -> None:
    records = result["materials"]
    print()
    print(f"set {result['set']}: {len(records)} materials, headline protocol srgb_p99 "
          f"(mean of the per-image PSNRs over {list(result['per_lighting_mean_psnr_db']['constant_f'])})")
    header = f"{'':28s}{'constant F':>12s}{'fixed IOR':>12s}"
    print(header)
    for label, key in (("mean", "mean_psnr_db"), ("median", "median_psnr_db")):
        values = result[key]
        print(f"{label:28s}{values['constant_f']:12.2f}{values['fixed_ior']:12.2f}")
    for lighting in result["per_lighting_mean_psnr_db"]["constant_f"]:
        values = {v: result["per_lighting_mean_psnr_db"][v][lighting] for v, _ in VARIANTS}
        print(f"{'mean, ' + lighting:28s}{values['constant_f']:12.2f}{values['fixed_ior']:12.2f}")
    directional = [k for k in result["per_lighting_mean_psnr_db"]["constant_f"] if k.startswith("dir")]
    if directional:
        values = {v: float(np.mean([result["per_lighting_mean_psnr_db"][v][k] for k in directional]))
                  for v, _ in VARIANTS}
        print(f"{'mean, directional only':28s}{values['constant_f']:12.2f}{values['fixed_ior']:12.2f}")
    for lighting in result["grazing_mean_psnr_db"]["constant_f"]:
        values = {v: result["grazing_mean_psnr_db"][v][lighting] for v, _ in VARIANTS}
        print(f"{'mean, ' + lighting + ' (diag.)':28s}{values['constant_f']:12.2f}{values['fixed_ior']:12.2f}")
    values = result["linear_max_mean_psnr_db"]
    print(f"{'mean, linear_max protocol':28s}{values['constant_f']:12.2f}{values['fixed_ior']:12.2f}")
    if result.get("imposed_ior_mean_psnr_db") is not None:
        print(f"{'mean, F imposed (diag.)':28s}{'':12s}{result['imposed_ior_mean_psnr_db']:12.2f}")
    print(f"{'paper (mean)':28s}{PAPER['constant_f']:12.2f}{PAPER['fixed_ior']:12.2f}")
    for variant, label in (("constant_f", "constant F"), ("fixed_ior", "fixed IOR")):
        worst = sorted(records, key=lambda r: r[f"psnr_{variant}"])[:5]
        print(f"worst 5, {label}: " + ", ".join(f"{r['name']} {r[f'psnr_{variant}']:.2f}" for r in worst))
    print(f"({result['seconds']:.1f} s)")


def plot(result: dict, path: str) -> None:
    """Per-material dots (both variants), materials sorted by the constant-F PSNR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = sorted(result["materials"], key=lambda r: r["psnr_constant_f"])
    count = len(records)
    height = max(3.0, 0.16 * count + 1.5)
    figure, axes = plt.subplots(figsize=(8.0, height))
    positions = np.arange(count)
    axes.scatter([r["psnr_constant_f"] for r in records], positions, s=14, color="tab:blue",
                 label=f"constant F (mean {result['mean_psnr_db']['constant_f']:.2f} dB)", zorder=3)
    axes.scatter([r["psnr_fixed_ior"] for r in records], positions, s=14, color="tab:orange", marker="x",
                 label=f"fixed IOR 1.5 (mean {result['mean_psnr_db']['fixed_ior']:.2f} dB)", zorder=3)
    axes.axvline(PAPER["constant_f"], color="tab:blue", linestyle="--", linewidth=0.8,
                 label=f"paper, MERL, constant F ({PAPER['constant_f']} dB)")
    axes.axvline(PAPER["fixed_ior"], color="tab:orange", linestyle="--", linewidth=0.8,
                 label=f"paper, MERL, fixed IOR ({PAPER['fixed_ior']} dB)")
    axes.set_yticks(positions)
    axes.set_yticklabels([r["name"] for r in records], fontsize=6.5)
    axes.set_ylim(-1, count)
    axes.set_xlabel("PSNR (dB), sRGB p99 protocol, mean over env + 0/30/60 deg lights")
    axes.set_title(f"One-basis fit of the theta_d = 5 deg slice, {result['set'].upper()} ({count} materials)")
    axes.grid(axis="x", alpha=0.3)
    axes.legend(loc="lower right", fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv: Optional[Sequence[str]] = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", choices=sorted(SETS), default="merl")
    parser.add_argument("--materials", type=int, default=None, help="only the first N materials (sorted by name)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--plot", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--env-samples", type=int, default=256)
    parser.add_argument("--theta-h-bins", type=int, default=90)
    parser.add_argument("--phi-d-bins", type=int, default=180)
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--weighting", choices=("none", "cos", "cos_sin", "cos2"), default="cos2")
    parser.add_argument("--no-grazing", action="store_true", help="skip the 90/120 deg diagnostic lights")
    parser.add_argument("--no-imposed", action="store_true",
                        help="skip the diagnostic 'constant-F fit rendered with Schlick F imposed'")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = run(args.set, args.materials, args.seed, args.resolution, args.env_samples, args.theta_h_bins,
                 args.phi_d_bins, args.noise, args.weighting, grazing=not args.no_grazing,
                 imposed=not args.no_imposed, verbose=not args.quiet)
    print_table(result)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=1)
    if args.plot:
        plot(result, args.plot)
    return result


if __name__ == "__main__":
    main()
