"""Scores of a reconstruction on held-out views, the way a viewer sees them and in radiance.

Shared by the benchmarks (geometry, reflectance_scenes). A views directory is in the capture
format (``images/``, ``masks/``, ``sparse/0``, ``flash.yaml``), optionally with
``lights.json`` (svflash render's per-image point lights): then each view is lit by its light,
else by its flash; either way with shadows cast by the reconstructed mesh (svflash render's
relighting), as the photo has them, and antialiased as the photos are (``SUPERSAMPLE``² samples
per pixel, svflash render's default ``supersample=3``; one sample per pixel costs 0.2-2.9 dB on
the benchmark scenes, all of it at silhouettes and occlusion edges).

Per view set:

- ``display_psnr_db``: linear radiance clipped to [0, 1], gamma 1/2.2, inside the photo's
  mask (the true object), peak 1; every masked pixel counts (a pixel the mesh misses
  renders black);
- ``linear_psnr_db``: radiance inside the masks, peak = the largest 99th percentile of the
  photos' masked radiance (as ``svflash.render.shade.photometric_error``);
- ``spurious_fraction``: masked pixels whose rendered luminance exceeds twice the photo's
  (a highlight the photo does not have); ``spurious_visible_fraction`` counts only those
  that also differ by more than 0.05 in display luminance (visible at a glance).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, Optional

import numpy as np
import torch

__all__ = ["display_values", "luminance", "render_views", "linear_peak", "score_views", "lambertian_state", "psnr_db"]

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
from svflash.render import DEFAULT_SUPERSAMPLE as SUPERSAMPLE  # noqa: E402  (svflash render's default)


def display_values(linear: np.ndarray) -> np.ndarray:
    """Display values of linear radiance: clipped to [0, 1], then gamma 1/2.2."""
    return np.clip(linear, 0.0, 1.0) ** (1.0 / 2.2)


def luminance(image: np.ndarray) -> np.ndarray:
    """``(...,)`` Rec. 709 luminance of ``(..., 3)`` linear RGB."""
    return image @ LUMINANCE


def psnr_db(squared_error: float, count: int, peak: float) -> float:
    if count == 0:
        return float("nan")
    mse = squared_error / count
    return float("inf") if mse <= 0 else 20.0 * math.log10(peak / math.sqrt(mse))


def _render(state, capture, index: int, light_position: Optional[list], caster, rasterizer, supersample: int):
    """``(H, W, 3)`` numpy render of view ``index`` with shadows: lit by its flash, or by a point light."""
    from svflash.render.relight import render_relit
    from svflash.render.shade import PointLight, flash_light

    intrinsics = capture.cameras.intrinsics[index]
    world_to_camera = capture.cameras.world_to_camera[index]
    width, height = capture.cameras.width, capture.cameras.height
    if light_position is None:
        light = flash_light(capture, index)
        light = PointLight(light.position.to(state.dtype), light.intensity.to(state.dtype))
    else:
        light = PointLight(torch.as_tensor(light_position, dtype=state.dtype),
                           capture.flash.intensity[index].to(state.dtype))
    image, _ = render_relit(state, intrinsics, world_to_camera, width, height, [light], shadows=caster,
                            rasterizer=rasterizer, supersample=supersample)
    return image.permute(1, 2, 0).cpu().numpy()


def render_views(state, views: Path, supersample: int = SUPERSAMPLE):
    """Renders of ``state`` for every view of the views directory ``views`` (module docstring).

    Returns:
        ``capture`` (the views loaded), and three lists with one entry per view: ``renders``
        ``(H, W, 3)`` float64, ``photos`` ``(H, W, 3)`` float64 and ``masks`` ``(H, W)`` bool.
    """
    from svflash.io.capture import load_capture
    from svflash.render.rasterize import Rasterizer
    from svflash.render.shadows import ShadowCaster

    views = Path(views)
    capture = load_capture(views, dtype=state.dtype)
    lights = json.loads((views / "lights.json").read_text()) if (views / "lights.json").is_file() else None
    caster = ShadowCaster(state.vertices, state.faces)
    renders, photos, masks = [], [], []
    width, height = capture.cameras.width * supersample, capture.cameras.height * supersample
    with Rasterizer(state.vertices, state.faces, width, height) as raster:
        for index, name in enumerate(capture.names):
            light = None if lights is None else lights[name]["position"]
            renders.append(_render(state, capture, index, light, caster, raster, supersample))
            photos.append(capture.photos[index].permute(1, 2, 0).cpu().numpy().astype(np.float64))
            masks.append(capture.masks[index].cpu().numpy())
    return capture, renders, photos, masks


def linear_peak(photos, masks) -> float:
    """The linear PSNR's peak: the largest 99th percentile of the photos' masked radiance (1 if none)."""
    peaks = [float(np.percentile(photo[mask], 99)) for photo, mask in zip(photos, masks) if mask.any()]
    return max(peaks) if peaks else 1.0


def score_views(state, views: Path, renders_out: Optional[Path] = None,
                supersample: int = SUPERSAMPLE) -> Dict[str, float]:
    """Scores (module docstring) of ``state`` on the views directory ``views``.

    ``renders_out``: also write each render there as ``NAME.png`` (display values, beside
    the photo) for looking at. ``supersample``: samples per pixel per axis of the renders.
    """
    capture, renders, photos, masks = render_views(state, views, supersample)
    totals = {"linear": 0.0, "display": 0.0, "count": 0, "spurious": 0, "visible": 0}
    peak = linear_peak(photos, masks)
    for index, (render, photo, mask) in enumerate(zip(renders, photos, masks)):
        totals["linear"] += float(((render - photo)[mask] ** 2).sum())
        totals["display"] += float(((display_values(render) - display_values(photo))[mask] ** 2).sum())
        totals["count"] += int(mask.sum()) * photo.shape[-1]
        rendered, seen = luminance(render)[mask], luminance(photo)[mask]
        brighter = rendered > 2.0 * seen
        totals["spurious"] += int(brighter.sum())
        totals["visible"] += int((brighter & (display_values(rendered) - display_values(seen) > 0.05)).sum())
        if renders_out is not None:
            from svflash.io.images import write_png

            write_png(Path(renders_out) / f"{Path(capture.names[index]).stem}.png",
                      np.concatenate([photo, render], axis=1))
    pixels = max(1, totals["count"] // 3)
    return {"views": len(capture), "pixels": pixels,
            "display_psnr_db": psnr_db(totals["display"], totals["count"], 1.0),
            "linear_psnr_db": psnr_db(totals["linear"], totals["count"], peak),
            "spurious_fraction": totals["spurious"] / pixels, "spurious_visible_fraction": totals["visible"] / pixels}


def lambertian_state(capture_dir: Path, resolution: int = 128, target_vertices: int = 40000, dtype=torch.float64):
    """The per-vertex Lambertian baseline: each vertex of the visual hull of the capture's masks
    gets albedo = π × its observation of median brightness of L / (E/d² · n·i);
    vertices never observed take their nearest observed vertex's. Returns a ``State`` whose
    three bases are unit diffuse reflectors of one channel each, weighted by the albedo."""
    from scipy.spatial import cKDTree

    from svflash.brdf import BrdfModel
    from svflash.io.capture import load_capture
    from svflash.reflectance import median_brightness_colours, reflectance_rows
    from svflash.registry import get_stage

    capture = load_capture(capture_dir, dtype=dtype)
    state = get_stage("init", "visual_hull")({"resolution": resolution, "target_vertices": target_vertices})(capture,
                                                                                                           None)
    state = get_stage("observe", "pyrender")()(capture, state)
    observations = state.observations
    rows = reflectance_rows(observations, state.geometric_normals(), BrdfModel(), "uniform")
    colours, seen = median_brightness_colours(observations.vertex, rows.target, rows.weight, state.num_vertices)
    albedo = math.pi * colours
    if (~seen).any() and seen.any():
        points = state.vertices.numpy()
        _, nearest = cKDTree(points[seen.numpy()]).query(points[~seen.numpy()])
        albedo[~seen] = albedo[seen][torch.as_tensor(nearest)]
    bins = 90
    basis = torch.zeros(3, 3, bins + 1, dtype=dtype)
    basis[torch.arange(3), torch.arange(3), 0] = 1.0
    return state.replace(basis=basis, weights=albedo, observations=None, normals=None, info={})
