"""The report's figures: matplotlib (Agg) figures returned as PNG bytes, and the arrays they show.

Pure functions of tensors/arrays; nothing here reads a result directory (``command.py`` does).

    view_error(photo, render, valid)          per-pixel error map and the view's RMSE
    view_comparison_png(views, errors)        photo | render | error map, one row per view
    basis_spheres(basis, model, size)         each basis BRDF on a sphere lit by a point light
    basis_figure_png(basis, model)            spheres + tabulated NDF per channel (paper Fig. 14)
    vertex_values_image(...)                  per-vertex values interpolated into a camera's image
    weight_maps_png(maps, coverage)           one map per basis + an RGB composite
    timings_png(rows, columns, table)         seconds per stage and iteration (stacked bars)
    sweep_png(series, key, numeric)           test RMSE against a swept key (paper Fig. 13)
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

__all__ = ["ViewPanel", "crop_box", "figure_png", "display_image", "view_error", "view_comparison_png", "basis_spheres",
           "basis_figure_png", "vertex_values_image", "weight_maps_png", "timings_png", "stage_seconds",
           "sweep_png"]

BASIS_COLOURS = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
                          [0.58, 0.4, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.5, 0.5, 0.5],
                          [0.74, 0.74, 0.13], [0.09, 0.75, 0.81]])  # matplotlib's tab10


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_png(figure, dpi: int = 90) -> bytes:
    """Encode a matplotlib figure as PNG bytes and close it."""
    plt = _pyplot()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    plt.close(figure)
    return buffer.getvalue()


def display_image(radiance: np.ndarray, scale: float) -> np.ndarray:
    """``(H, W, C)`` linear radiance -> ``(H, W, 3)`` sRGB in [0, 1] after multiplying by ``scale``."""
    from svflash.io.images import linear_to_srgb

    image = radiance if radiance.shape[-1] == 3 else np.repeat(radiance[..., :1], 3, axis=-1)
    return linear_to_srgb(image * scale)


def exposure_for(radiance: np.ndarray, valid: np.ndarray, percentile: float = 99.0) -> float:
    """The scale that maps the ``percentile`` of the valid ``(H, W, C)`` radiance to 1."""
    values = radiance[valid] if valid.any() else radiance.reshape(-1, radiance.shape[-1])
    peak = float(np.percentile(values, percentile)) if values.size else 0.0
    return 1.0 / peak if peak > 0 else 1.0


def view_error(photo: np.ndarray, render: np.ndarray, valid: np.ndarray) -> Dict[str, object]:
    """Error of one render against its photo.

    Args:
        photo, render: ``(H, W, C)`` linear radiance; valid: ``(H, W)`` bool (mask, coverage, confidence).
    Returns:
        ``map`` ``(H, W)`` per-pixel RMS over channels (0 outside ``valid``), ``rmse`` over the valid
        pixels and channels (NaN when none), ``pixels`` the valid pixel count.
    """
    squared = np.square(render.astype(np.float64) - photo.astype(np.float64))
    error_map = np.where(valid, np.sqrt(squared.mean(-1)), 0.0)
    pixels = int(valid.sum())
    rmse = float(np.sqrt(squared[valid].mean())) if pixels else float("nan")
    return {"map": error_map, "rmse": rmse, "pixels": pixels}


def crop_box(mask: np.ndarray, margin: float = 0.04) -> tuple[slice, slice]:
    """Row and column slices around the True pixels of ``(H, W)`` ``mask`` plus a margin
    (a fraction of the image size); the whole image when nothing is True."""
    if not mask.any():
        return slice(None), slice(None)
    rows, columns = np.nonzero(mask)
    pad = max(2, int(margin * max(mask.shape)))
    return (slice(max(rows.min() - pad, 0), rows.max() + pad + 1),
            slice(max(columns.min() - pad, 0), columns.max() + pad + 1))


@dataclass
class ViewPanel:
    """One row of the photo | render | error figure: ``(H, W, C)`` arrays and ``(H, W)`` valid mask."""
    name: str
    split: str
    photo: np.ndarray
    render: np.ndarray
    valid: np.ndarray


def view_comparison_png(views: Sequence[ViewPanel], errors: Sequence[Dict[str, object]]) -> bytes:
    """Photo | render | error map (one shared error scale) for each view, one row each;
    ``errors`` are the views' ``view_error`` results."""
    plt = _pyplot()
    top = max([float(np.percentile(e["map"][v.valid], 99)) for e, v in zip(errors, views) if v.valid.any()]
              or [1.0]) or 1.0
    figure, axes = plt.subplots(len(views), 3, figsize=(8.8, 2.7 * len(views)), squeeze=False)
    figure.subplots_adjust(left=0.01, right=0.86, bottom=0.01, top=1 - 0.12 / len(views), wspace=0.04, hspace=0.12)
    for row, (view, error) in enumerate(zip(views, errors)):
        scale = exposure_for(view.photo, view.valid)
        box = crop_box(view.valid)
        axes[row, 0].imshow(display_image(view.photo[box], scale))
        axes[row, 0].set_title(f"{view.name} ({view.split}) photo", fontsize=9)
        axes[row, 1].imshow(display_image(view.render[box], scale))
        axes[row, 1].set_title("render (same exposure)", fontsize=9)
        shown = axes[row, 2].imshow(error["map"][box], cmap="inferno", vmin=0.0, vmax=top)
        axes[row, 2].set_title(f"|error|, RMSE {error['rmse']:.3g}", fontsize=9)
        for axis in axes[row]:
            axis.set_axis_off()
    figure.colorbar(shown, cax=figure.add_axes([0.88, 0.3, 0.015, 0.4]), label="|error| (radiance)")
    return figure_png(figure)


def sphere_geometry(size: int, dtype=torch.float64) -> tuple[Tensor, Tensor]:
    """Unit normals ``(N, 3)`` of the visible hemisphere of an orthographic sphere seen along -z
    (camera at +z) and the ``(size, size)`` bool disk they fill (row-major, y down)."""
    centres = (torch.arange(size, dtype=dtype) + 0.5) / size * 2.0 - 1.0
    y, x = torch.meshgrid(-centres, centres, indexing="ij")
    disk = x.square() + y.square() < 1.0
    z = torch.sqrt((1.0 - x.square() - y.square()).clamp_min(0.0))
    normals = torch.stack([x, y, z], dim=-1)[disk]
    return normals, disk


def basis_spheres(basis: Tensor, model: dict, size: int = 96, light_degrees: float = 0.0) -> np.ndarray:
    """Each basis BRDF alone on a sphere, seen orthographically and lit by a distant light
    ``light_degrees`` from the view direction (0 = co-located, like the flash), irradiance 1.

    Args:
        basis: ``(B, C, M + 1)``; model: ``brdf_model`` options (fresnel, ior, cutoff_degrees).
    Returns:
        ``(B, size, size, C)`` linear radiance (0 off the sphere).
    """
    from svflash.brdf import shade
    from svflash.render.shade import BrdfOptions

    options = BrdfOptions.of(model)
    basis = basis.to(torch.float64)
    normals, disk = sphere_geometry(size)
    angle = math.radians(light_degrees)
    view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(normals)
    light = torch.tensor([math.sin(angle), 0.0, math.cos(angle)], dtype=torch.float64).expand_as(normals)
    count, channels = basis.shape[:2]
    images = torch.zeros(count, size, size, channels, dtype=torch.float64)
    irradiance = torch.ones(len(normals), 1, dtype=torch.float64)
    for b in range(count):
        weights = torch.zeros(len(normals), count, dtype=torch.float64)
        weights[:, b] = 1.0
        images[b][disk] = shade(basis, weights, light, view, normals, irradiance, **options.as_kwargs())
    return images.numpy()


def basis_figure_png(basis: Tensor, model: dict, size: int = 96, light_degrees: float = 0.0) -> bytes:
    """The paper's Figure 14: each basis BRDF on a sphere (one shared exposure) next to its
    tabulated specular lobe ρs·F·D(θh) per colour channel."""
    from svflash.brdf.ndf import node_angles

    plt = _pyplot()
    spheres = basis_spheres(basis, model, size, light_degrees)
    disk = spheres.sum(-1) > 0
    scale = exposure_for(spheres.reshape(-1, *spheres.shape[2:]), disk.reshape(-1, *disk.shape[2:]), 98.0)
    count = basis.shape[0]
    angles = np.degrees(node_angles(basis.shape[-1] - 1).numpy())
    specular = basis[:, :, 1:].detach().cpu().to(torch.float64).numpy()
    colours = ["tab:red", "tab:green", "tab:blue"]
    pairs = 1 if count <= 3 else 2  # (sphere, NDF) pairs per row
    rows = math.ceil(count / pairs)
    figure, axes = plt.subplots(rows, 2 * pairs, figsize=(7.0 * pairs, 2.3 * rows), squeeze=False,
                                gridspec_kw={"width_ratios": [1, 2] * pairs})
    figure.subplots_adjust(left=0.03, right=0.98, bottom=0.5 / (2.3 * rows), top=1 - 0.3 / (2.3 * rows),
                           wspace=0.3, hspace=0.45)
    for axis in axes.flat:
        axis.set_axis_off()
    for b in range(count):
        sphere_axis, ndf_axis = axes[b // pairs, 2 * (b % pairs)], axes[b // pairs, 2 * (b % pairs) + 1]
        sphere_axis.imshow(display_image(spheres[b], scale))
        diffuse = ", ".join(f"{v:.3g}" for v in basis[b, :, 0].tolist())
        sphere_axis.set_title(f"basis {b}: ρd = ({diffuse})", fontsize=8)
        ndf_axis.set_axis_on()
        for c in range(specular.shape[1]):
            ndf_axis.plot(angles, specular[b, c], color=colours[c % 3], label="rgb"[c] if c < 3 else str(c))
        ndf_axis.set_xlim(0, model.get("cutoff_degrees", 60.0) * 1.05)
        ndf_axis.set_ylabel("ρs·F·D", fontsize=8)
        ndf_axis.set_xlabel("θh (degrees)", fontsize=8)
        ndf_axis.grid(alpha=0.3)
        if b == 0:
            ndf_axis.legend(fontsize=7)
    return figure_png(figure)


def vertex_values_image(state, values: Tensor, intrinsics: Tensor, world_to_camera: Tensor, width: int,
                        height: int, rasterizer=None) -> tuple[Tensor, Tensor]:
    """Per-vertex values interpolated (barycentrically) over the surface of ``state``'s mesh
    that one camera sees (``svflash.render.shade.visible_surface``).

    Args:
        values: ``(P, D)`` one row per vertex.
    Returns:
        ``(D, H, W)`` image (0 off the mesh) and ``(H, W)`` bool coverage.
    """
    from svflash.render.shade import visible_surface

    surface, covered = visible_surface(state, intrinsics, world_to_camera, width, height, rasterizer)
    image = torch.zeros(values.shape[1], height, width, dtype=values.dtype, device=values.device)
    image[:, surface.ys, surface.xs] = (values[surface.faces] * surface.bary.unsqueeze(-1).to(values.dtype)).sum(1).T
    return image, covered


def weight_maps_png(maps: np.ndarray, coverage: np.ndarray) -> bytes:
    """One panel per basis weight ``(B, H, W)`` in [0, 1] (viridis) plus an RGB composite
    (each basis a fixed colour, blended by its weights; white = off the mesh)."""
    plt = _pyplot()
    rows_kept, columns_kept = crop_box(coverage)
    maps, coverage = maps[:, rows_kept, columns_kept], coverage[rows_kept, columns_kept]
    count = maps.shape[0]
    columns = min(count + 1, 5)
    rows = math.ceil((count + 1) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(2.1 * columns, 2.2 * rows), squeeze=False)
    figure.subplots_adjust(left=0.01, right=0.9, bottom=0.01, top=1 - 0.3 / (2.2 * rows), wspace=0.05, hspace=0.15)
    palette = BASIS_COLOURS[np.arange(count) % len(BASIS_COLOURS)]
    composite = np.einsum("bhw,bc->hwc", maps, palette)
    composite[~coverage] = 1.0
    panels = [(np.clip(composite, 0, 1), "composite", None)] + \
        [(np.where(coverage, maps[b], np.nan), f"weight {b}", palette[b]) for b in range(count)]
    for axis in axes.flat:
        axis.set_axis_off()
    for axis, (image, title, colour) in zip(axes.flat, panels):
        shown = axis.imshow(image, cmap="viridis", vmin=0.0, vmax=1.0) if image.ndim == 2 else axis.imshow(image)
        axis.set_title(title, fontsize=8, color=colour if colour is not None else "black")
    figure.colorbar(shown, cax=figure.add_axes([0.92, 0.25, 0.015, 0.5]), label="weight")
    return figure_png(figure)


def stage_seconds(metrics: dict) -> tuple[List[str], List[str], np.ndarray]:
    """Rows (``init`` then iterations), columns (stages in order of first use) and the
    ``(rows, columns)`` seconds (0 where a stage did not run) from ``metrics.json``."""
    records = [("init", {"init": metrics.get("init", {}).get("seconds", 0.0) or 0.0})]
    records += [(f"iteration {it['iteration']}", it.get("seconds", {})) for it in metrics.get("iterations", [])]
    columns: List[str] = []
    for _, seconds in records:
        columns += [name for name in seconds if name not in columns]
    table = np.array([[float(seconds.get(name) or 0.0) for name in columns] for _, seconds in records])
    return [label for label, _ in records], columns, table.reshape(len(records), len(columns))


def timings_png(rows: List[str], columns: List[str], table: np.ndarray) -> bytes:
    """Horizontal stacked bars: seconds per stage for init and each iteration (``stage_seconds``)."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(8.0, 0.5 * len(rows) + 1.4), constrained_layout=True)
    left = np.zeros(len(rows))
    for j, name in enumerate(columns):
        axis.barh(rows, table[:, j], left=left, label=name)
        left += table[:, j]
    axis.invert_yaxis()
    axis.set_xlabel("seconds")
    axis.legend(ncol=min(len(columns), 6), fontsize=8, loc="lower right")
    axis.grid(axis="x", alpha=0.3)
    return figure_png(figure)


def sweep_png(series: Dict[str, Sequence[Tuple[str, Optional[float]]]], key: str, numeric: bool,
              ylabel: str = "test RMSE (radiance)") -> bytes:
    """The paper's Figure 13: a metric (test RMSE) against the swept ``key``.

    Args:
        series: name -> ``[(value of key as text, metric or None), ...]``, one line per name.
        numeric: the key's values on a numeric axis (sorted); else categorical, in first-seen order.
    """
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(6.0, 3.6), constrained_layout=True)
    categories = list(dict.fromkeys(label for points in series.values() for label, _ in points))
    for name, points in series.items():
        points = [(label, value) for label, value in points if value is not None]
        if numeric:
            points.sort(key=lambda point: float(point[0]))
            xs = [float(label) for label, _ in points]
        else:
            xs = [categories.index(label) for label, _ in points]
        axis.plot(xs, [value for _, value in points], "o-" if numeric else "o", label=name)
    if not numeric:
        axis.set_xticks(range(len(categories)), categories, rotation=30 if len(categories) > 4 else 0)
    elif all(float(label).is_integer() for label in categories):
        from matplotlib.ticker import MaxNLocator

        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    axis.set_xlabel(key)
    axis.set_ylabel(ylabel)
    axis.grid(alpha=0.3)
    if len(series) > 1:
        axis.legend(fontsize=8)
    return figure_png(figure)
