"""The report's figures: matplotlib (Agg) figures (``figure_png`` makes PNG bytes of one), and
the arrays they show. Every numeric axis is labelled ``name (unit)`` (``svflash.report.units``)
and text is ``TEXT_PT`` (10 pt) at ``DPI``, in figures no wider than the page
(``svflash.report.html.PAGE_WIDTH_PX``), so it keeps its size there.

Pure functions of tensors/arrays; nothing here reads a result directory (``command.py`` does).

    view_error(photo, render, valid)          per-pixel error map and the view's RMSE
    view_comparison_figure(views, errors)     photo | render | error map, one row per view
    basis_spheres(basis, model, size)         each basis BRDF on a sphere lit by a point light
    basis_figure(basis, model)                spheres + tabulated NDF per channel (paper Fig. 14)
    vertex_values_image(...)                  per-vertex values interpolated into a camera's image
    weight_maps_figure(maps, coverage)        one map per basis + an RGB composite
    timings_figure(rows, columns, table)      seconds per stage and iteration (stacked bars)
    sweep_figure(series, key, numeric)        test RMSE against a swept key (paper Fig. 13)
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from svflash.report.units import DEGREES, PER_STERADIAN, RADIANCE, RELATIVE, SECONDS, key_label, with_unit

__all__ = ["ViewPanel", "crop_box", "figure_png", "display_image", "view_error", "view_comparison_figure",
           "basis_spheres", "basis_figure", "vertex_values_image", "weight_maps_figure", "timings_figure",
           "stage_seconds", "sweep_figure", "DPI", "TEXT_PT"]

DPI = 90        # figure_png's resolution: the page shows a PNG at its size, up to html.PAGE_WIDTH_PX
TEXT_PT = 10.0  # titles, labels, ticks and legends

BASIS_COLOURS = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
                          [0.58, 0.4, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.5, 0.5, 0.5],
                          [0.74, 0.74, 0.13], [0.09, 0.75, 0.81]])  # matplotlib's tab10


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_png(figure, dpi: int = DPI) -> bytes:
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


def view_comparison_figure(views: Sequence[ViewPanel], errors: Sequence[Dict[str, object]]):
    """Photo | render | error map (one shared error scale, in linear radiance) for each view,
    one row each; ``errors`` are the views' ``view_error`` results."""
    plt = _pyplot()
    top = max([float(np.percentile(e["map"][v.valid], 99)) for e, v in zip(errors, views) if v.valid.any()]
              or [1.0]) or 1.0
    figure, axes = plt.subplots(len(views), 3, figsize=(8.8, 2.7 * len(views)), squeeze=False)
    figure.subplots_adjust(left=0.01, right=0.86, bottom=0.01, top=1 - 0.12 / len(views), wspace=0.04, hspace=0.12)
    for row, (view, error) in enumerate(zip(views, errors)):
        scale = exposure_for(view.photo, view.valid)
        box = crop_box(view.valid)
        axes[row, 0].imshow(display_image(view.photo[box], scale))
        axes[row, 0].set_title(f"{view.name} ({view.split}) photo", fontsize=TEXT_PT)
        axes[row, 1].imshow(display_image(view.render[box], scale))
        axes[row, 1].set_title("render (same exposure)", fontsize=TEXT_PT)
        shown = axes[row, 2].imshow(error["map"][box], cmap="inferno", vmin=0.0, vmax=top)
        axes[row, 2].set_title(f"|error|, RMSE {error['rmse']:.3g}", fontsize=TEXT_PT)
        for axis in axes[row]:
            axis.set_axis_off()
    figure.colorbar(shown, cax=figure.add_axes([0.88, 0.3, 0.015, 0.4]), label=with_unit("|error|", RADIANCE))
    return figure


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
    from svflash.brdf import BrdfModel, shade

    options = BrdfModel.from_dict(model)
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
        images[b][disk] = shade(basis, weights, light, view, normals, irradiance, **options.brdf_kwargs())
    return images.numpy()


def basis_figure(basis: Tensor, model: dict, size: int = 96, light_degrees: float = 0.0):
    """The paper's Figure 14: each basis BRDF on a sphere (one shared exposure) next to its
    tabulated specular lobe ρs·F·D(θh) per colour channel (1/sr against degrees).

    Args:
        basis: ``(B, C, M + 1)``; model: ``brdf_model`` options (cutoff_degrees, ...).
    Returns:
        the figure: one (sphere, lobe) pair per basis, two pairs a row beyond three bases,
        at most ``svflash.report.html.PAGE_WIDTH_PX`` wide at ``DPI`` (the page does not shrink it).
    """
    from svflash.brdf import BrdfModel
    from svflash.brdf.ndf import node_angles

    plt = _pyplot()
    cutoff_degrees = BrdfModel.from_dict(model).cutoff_degrees
    spheres = basis_spheres(basis, model, size, light_degrees)
    disk = spheres.sum(-1) > 0
    scale = exposure_for(spheres.reshape(-1, *spheres.shape[2:]), disk.reshape(-1, *disk.shape[2:]), 98.0)
    count = basis.shape[0]
    angles = np.degrees(node_angles(basis.shape[-1] - 1).numpy())
    specular = basis[:, :, 1:].detach().cpu().to(torch.float64).numpy()
    colours = ["tab:red", "tab:green", "tab:blue"]
    pairs = 1 if count <= 3 else 2  # (sphere, NDF) pairs per row
    rows = math.ceil(count / pairs)
    figure, axes = plt.subplots(rows, 2 * pairs, figsize=(6.0 * pairs, 2.9 * rows), squeeze=False,
                                gridspec_kw={"width_ratios": [1.3, 2] * pairs}, layout="constrained")
    for axis in axes.flat:
        axis.set_axis_off()
    for b in range(count):
        sphere_axis, ndf_axis = axes[b // pairs, 2 * (b % pairs)], axes[b // pairs, 2 * (b % pairs) + 1]
        sphere_axis.imshow(display_image(spheres[b], scale))
        diffuse = ", ".join(f"{v:.2g}" for v in basis[b, :, 0].tolist())  # the table has more digits
        sphere_axis.set_title(f"basis {b}\nρd = ({diffuse})", fontsize=TEXT_PT)
        ndf_axis.set_axis_on()
        for c in range(specular.shape[1]):
            ndf_axis.plot(angles, specular[b, c], color=colours[c % 3], label="rgb"[c] if c < 3 else str(c))
        ndf_axis.set_xlim(0, cutoff_degrees * 1.05)
        ndf_axis.set_ylabel(with_unit("ρs·F·D", PER_STERADIAN), fontsize=TEXT_PT)
        ndf_axis.set_xlabel(with_unit("θh", DEGREES), fontsize=TEXT_PT)
        ndf_axis.tick_params(labelsize=TEXT_PT)
        ndf_axis.grid(alpha=0.3)
        if b == 0:
            ndf_axis.legend(fontsize=TEXT_PT)
    return figure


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


def weight_maps_figure(maps: np.ndarray, coverage: np.ndarray):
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
        axis.set_title(title, fontsize=TEXT_PT, color=colour if colour is not None else "black")
    figure.colorbar(shown, cax=figure.add_axes([0.92, 0.25, 0.015, 0.5]), label=with_unit("weight", RELATIVE))
    return figure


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


def timings_figure(rows: List[str], columns: List[str], table: np.ndarray):
    """Horizontal stacked bars: seconds per stage for init and each iteration (``stage_seconds``:
    ``rows`` labels, ``columns`` stages, ``(rows, columns)`` seconds); the legend sits above
    the axes, outside them, so it covers no bar however long the bars are."""
    plt = _pyplot()
    legend_rows = math.ceil(len(columns) / 4)
    figure, axis = plt.subplots(figsize=(8.0, 0.5 * len(rows) + 1.2 + 0.3 * legend_rows), layout="constrained")
    left = np.zeros(len(rows))
    for j, name in enumerate(columns):
        axis.barh(rows, table[:, j], left=left, label=name)
        left += table[:, j]
    axis.invert_yaxis()
    axis.set_xlabel(with_unit("time", SECONDS))
    axis.set_ylabel("step")
    figure.legend(loc="outside upper center", ncol=min(len(columns), 4), fontsize=TEXT_PT)
    axis.grid(axis="x", alpha=0.3)
    return figure


def sweep_figure(series: Dict[str, Sequence[Tuple[str, Optional[float]]]], key: str, numeric: bool,
                 ylabel: str = with_unit("test RMSE", RADIANCE)):
    """The paper's Figure 13: a metric (test RMSE) against the swept ``key``.

    Args:
        series: name -> ``[(value of key as text, metric or None), ...]``, one line per name.
        numeric: the key's values on a numeric axis (sorted); else categorical, in first-seen order.
    Several series get a legend outside the axes, on the right.
    """
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(6.0, 3.6), layout="constrained")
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
    axis.set_xlabel(key_label(key, numeric))
    axis.set_ylabel(ylabel)
    axis.grid(alpha=0.3)
    if len(series) > 1:
        figure.legend(loc="outside right upper", fontsize=TEXT_PT)
    return figure
