"""The HTML report of one finished ``svflash run`` output directory.

    html, facts = build_run_report("outputs/example")          # reads config.yaml's capture
    Path("outputs/example/report.html").write_text(html)

Sections (``<section id=...>``): ``summary``, ``views`` (photo | render | error map for train
and test views, re-rendered with the saved result and the run's own train/test split),
``curves`` (per-iteration RMSE, Hausdorff, normal angle), ``basis`` (each basis BRDF on a
sphere and its NDF), ``weights`` (weight maps on the mesh), ``timings`` (seconds per stage)
and ``config`` (the resolved config.yaml). Every numeric table column and plot axis carries
its unit (``svflash.report.units``): radiance, dB, s, degrees, 1/sr, and lengths in mm when
the capture's ``units`` give the scale (else scene units).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import List, Sequence

import numpy as np
import torch

from svflash.errors import UserError

__all__ = ["ReportError", "REQUIRED_FILES", "SECTION_IDS", "read_run", "resolve_capture_dir", "run_split",
           "pick_evenly", "final_record", "curve_rows", "build_run_report"]

REQUIRED_FILES = ("mesh.ply", "basis.json", "metrics.json", "config.yaml")
SECTION_IDS = ("summary", "views", "curves", "basis", "weights", "timings", "config")
CURVE_KEYS = ("train_rmse", "test_rmse", "train_psnr_db", "test_psnr_db", "hausdorff_mean", "hausdorff_max",
              "normal_angle_deg")


class ReportError(UserError, ValueError):
    """A result or sweep directory the report cannot be made from."""


def read_run(result_dir: Path) -> tuple[dict, dict]:
    """``metrics.json`` and ``config.yaml`` of a finished run; a ReportError naming the missing file."""
    import yaml

    for name in REQUIRED_FILES:
        if not (result_dir / name).is_file():
            raise ReportError(f"{result_dir / name}: not found; result= must be the output directory of a "
                              "finished `svflash run` (with mesh.ply, basis.json, metrics.json, config.yaml)")
    try:
        metrics = json.loads((result_dir / "metrics.json").read_text())
    except json.JSONDecodeError as error:
        raise ReportError(f"{result_dir / 'metrics.json'}: not valid JSON ({error}); re-run `svflash run`") from None
    config = yaml.safe_load((result_dir / "config.yaml").read_text()) or {}
    return metrics, config


def resolve_capture_dir(result_dir: Path, config: dict, override: str = "") -> Path:
    """The capture the run loaded: ``override`` if given, the run's SfM capture
    (``RESULT/sfm/capture``, init=colmap) or the capture with the masks init=auto made
    (``RESULT/masked_capture``) if present, else config.yaml's ``capture``."""
    from svflash.masks import MASKED_CAPTURE_DIR

    if override:
        candidates = [Path(override)]
    else:
        candidates = [result_dir / "sfm" / "capture", result_dir / MASKED_CAPTURE_DIR,
                      Path(str(config.get("capture", "")))]
    for candidate in candidates:
        if str(candidate) and candidate.is_dir() and (candidate / "images").is_dir():
            return candidate
    shown = override or config.get("capture")
    source = "capture=" if override else f"{result_dir / 'config.yaml'}"
    raise ReportError(f"capture directory {shown!r} (from {source}) not found; pass capture=DIR "
                      "(the capture the run was made from)")


def pick_evenly(indices: Sequence[int], count: int) -> List[int]:
    """Up to ``count`` of ``indices``, spread evenly (first and last included)."""
    indices = list(indices)
    if count >= len(indices):
        return indices
    if count <= 0:
        return []
    positions = np.linspace(0, len(indices) - 1, count).round().astype(int)
    return [indices[p] for p in dict.fromkeys(positions.tolist())]


FINAL_ERROR_KEYS = ("train_rmse", "test_rmse", "train_psnr_db", "test_psnr_db")


def final_record(metrics: dict) -> dict:
    """The iteration record of the kept state (``best_iteration``), else the last one ({} if none),
    with the errors of the result as written where the geometry stage's ``finish`` moved it
    (``metrics["final"]``)."""
    iterations = metrics.get("iterations", [])
    best = metrics.get("best_iteration")
    record = next((r for r in iterations if r.get("iteration") == best), iterations[-1] if iterations else {})
    final = metrics.get("final") or {}
    return {**record, **{key: final[key] for key in FINAL_ERROR_KEYS if key in final}}


def _view_panels(state, capture, indices: List[int]):
    from svflash.render.shade import render_capture_views
    from svflash.report.figures import ViewPanel

    panels = []
    for k, image, covered in render_capture_views(state, capture, indices, progress=True):
        valid = covered & capture.masks[k]
        if capture.confidence is not None:
            valid &= capture.confidence[k] > 0
        panels.append(ViewPanel(capture.names[k], "train" if bool(capture.train[k]) else "test",
                                capture.photos[k].permute(1, 2, 0).cpu().numpy(),
                                image.permute(1, 2, 0).cpu().numpy(), valid.cpu().numpy()))
    return panels


def _views_section(state, capture, views: int):
    from svflash.report.figures import figure_png, view_comparison_figure, view_error
    from svflash.report.html import Section, image_tag, paragraph, table_html
    from svflash.report.units import COUNT, RADIANCE, with_unit

    train = capture.train.nonzero().squeeze(-1).tolist()
    test = capture.test.nonzero().squeeze(-1).tolist()
    indices = pick_evenly(train, views) + pick_evenly(test, views)
    panels = _view_panels(state, capture, indices)
    errors = [view_error(panel.photo, panel.render, panel.valid) for panel in panels]
    rows = [(panel.name, panel.split, error["rmse"], error["pixels"]) for panel, error in zip(panels, errors)]
    body = paragraph(f"{len([p for p in panels if p.split == 'train'])} of {len(train)} training and "
                     f"{len([p for p in panels if p.split == 'test'])} of {len(test)} held-out photos, "
                     "re-rendered with the saved result lit by their flash; error = per-pixel RMS over "
                     "channels inside the mask.")
    body += table_html(("view", "split", with_unit("RMSE", RADIANCE), with_unit("pixels", COUNT)), rows,
                       "view-errors")
    if panels:
        body += image_tag(figure_png(view_comparison_figure(panels, errors)), "photos, renders and error maps")
    return Section("views", "Photos and renders", body), rows


def curve_rows(metrics: dict, factor: float = 1.0) -> List[list]:
    """One row per iteration record: its number and its ``CURVE_KEYS`` values (None when
    absent), distances (Hausdorff) multiplied by ``factor`` (``units.length_unit``)."""
    scales = {key: factor if key.startswith("hausdorff") else 1.0 for key in CURVE_KEYS}
    return [[record.get("iteration")] + [None if record.get(key) is None else record[key] * scales[key]
                                         for key in CURVE_KEYS]
            for record in metrics.get("iterations", [])]


def _curves_section(metrics: dict, units: str):
    from svflash.plots import iterations_figure
    from svflash.report.figures import figure_png
    from svflash.report.html import Section, image_tag, table_html
    from svflash.report.units import length_unit, metric_label

    length, factor = length_unit(units)
    header = [metric_label(key, length) for key in ("iteration",) + CURVE_KEYS]
    png = figure_png(iterations_figure(metrics, units))
    body = table_html(header, curve_rows(metrics, factor), "iterations") + image_tag(png, "per-iteration curves")
    return Section("curves", "Per-iteration curves", body)


def _basis_section(state):
    from svflash.brdf import BrdfModel
    from svflash.report.figures import basis_figure, figure_png
    from svflash.report.html import Section, image_tag, paragraph, table_html
    from svflash.report.units import NUMBER, PER_STERADIAN, RELATIVE, with_unit

    model = BrdfModel.of(state)
    diffuse = state.basis[:, :, 0].cpu().numpy()
    peak = state.basis[:, :, 1:].amax(-1).cpu().numpy()
    rows = [[b] + diffuse[b].tolist() + peak[b].tolist() for b in range(state.basis.shape[0])]
    channels = "rgb"[:diffuse.shape[1]] if diffuse.shape[1] <= 3 else [str(c) for c in range(diffuse.shape[1])]
    header = (with_unit("basis", NUMBER),) + tuple(with_unit(f"ρd {c}", RELATIVE) for c in channels) + \
        tuple(with_unit(f"max ρs·F·D {c}", PER_STERADIAN) for c in channels)
    body = paragraph(f"Each basis BRDF alone on a sphere lit by a light co-located with the camera "
                     f"(one exposure for all), and its tabulated specular lobe over θh; "
                     f"fresnel={model.fresnel}, cut-off {model.cutoff_degrees}°.")
    body += table_html(header, rows, "basis-table")
    body += image_tag(figure_png(basis_figure(state.basis, state.brdf_model)), "basis BRDFs on spheres and their NDFs")
    return Section("basis", "Basis BRDFs", body)


def _weights_section(state, capture, view: int):
    from svflash.report.figures import figure_png, vertex_values_image, weight_maps_figure
    from svflash.report.html import Section, image_tag, paragraph

    cameras = capture.cameras
    image, covered = vertex_values_image(state, state.weights, cameras.intrinsics[view],
                                         cameras.world_to_camera[view], cameras.width, cameras.height)
    body = paragraph(f"Blending weights on the mesh, seen from {capture.names[view]}'s camera; the composite "
                     "gives each basis a colour and blends them by the weights.")
    body += image_tag(figure_png(weight_maps_figure(image.cpu().numpy(), covered.cpu().numpy())),
                      "weight maps on the mesh")
    return Section("weights", "Weight maps", body)


def _timings_section(metrics: dict):
    from svflash.report.figures import figure_png, stage_seconds, timings_figure
    from svflash.report.html import Section, image_tag, paragraph, table_html
    from svflash.report.units import SECONDS, with_unit

    rows, columns, table = stage_seconds(metrics)
    body = table_html(("step",) + tuple(with_unit(name, SECONDS) for name in columns + ["total"]),
                      [[label] + values.tolist() + [float(values.sum())] for label, values in zip(rows, table)],
                      "timings-table")
    body += paragraph(f"whole run: {metrics.get('seconds_total', float('nan')):.1f} s")
    body += image_tag(figure_png(timings_figure(rows, columns, table)), "seconds per stage")
    return Section("timings", "Timings", body)


def _summary_section(result_dir: Path, capture_dir: Path, metrics: dict, config: dict, state, capture):
    from svflash.report.html import Section, table_html
    from svflash.report.units import COUNT, metric_label, with_unit

    record = final_record(metrics)
    stopped = metrics.get("stopped") or {}
    stages = " → ".join(f"{kind}={(config.get(kind) or {}).get('name')}"
                        for kind in ["init"] + list((config.get("pipeline") or {}).get("stages", [])))
    facts = [("result", str(result_dir)), ("capture", str(capture_dir)),
             ("photos", f"{len(capture)} ({int(capture.train.sum())} train, {int(capture.test.sum())} test), "
                        f"{capture.cameras.width}x{capture.cameras.height}"),
             ("mesh", f"{state.num_vertices} vertices, {len(state.faces)} faces"),
             ("scene units", capture.units), (with_unit("basis BRDFs", COUNT), state.basis.shape[0]),
             ("stages", stages), (metric_label("best_iteration"), metrics.get("best_iteration")),
             ("stopped", f"{stopped.get('reason')} (iteration {stopped.get('iteration')})")]
    facts += [(metric_label(key), record.get(key)) for key in ("train_rmse", "test_rmse", "test_psnr_db")]
    facts += [(metric_label("seconds_total"), metrics.get("seconds_total"))]
    return Section("summary", "Summary", table_html(("quantity", "value"), facts, "summary-table"))


def _config_section(result_dir: Path):
    from svflash.report.html import Section, preformatted

    return Section("config", "Config", preformatted((result_dir / "config.yaml").read_text()))


def run_split(names, metrics: dict, config: dict) -> torch.Tensor:
    """``(K,)`` bool train mask of the photos ``names`` as the run split them: a photo is
    training when metrics.json lists it under ``photos.train``, else held out (it was not
    fitted). Results without that list get the split recomputed from the config."""
    from svflash.pipeline import split_photos

    train = (metrics.get("photos") or {}).get("train")
    if isinstance(train, list):
        fitted = set(train)
        return torch.tensor([name in fitted for name in names], dtype=torch.bool)
    pipeline = config.get("pipeline") or {}
    return split_photos(len(names), float(pipeline.get("test_fraction", 0.1)), int(pipeline.get("split_seed", 0)))


def build_run_report(result_dir: str | Path, capture: str = "", views: int = 3,
                     device: str = "cpu") -> tuple[str, dict]:
    """The report page of a finished run and a few facts (``views``: per-view RMSE rows).

    Args:
        result_dir: the output directory of ``svflash run``.
        capture: the capture directory ('' = config.yaml's ``capture``).
        views: how many training and how many test photos to show (each).
    """
    from svflash.io.capture import load_capture
    from svflash.io.result import load_result
    from svflash.pipeline import resolve_device
    from svflash.report.html import html_page

    result_dir = Path(result_dir)
    metrics, config = read_run(result_dir)
    capture_dir = resolve_capture_dir(result_dir, config, capture)
    dtype = getattr(torch, str(config.get("dtype", "float32")))
    target = resolve_device(device)
    state, _ = load_result(result_dir, dtype=dtype, device=target)
    if state.basis is None or state.weights is None:
        raise ReportError(f"{result_dir / 'mesh.ply'}: has no blending weights; the report needs a run with "
                          "the brdf and weights stages")
    loaded = load_capture(capture_dir, dtype=dtype, device=target, progress=True)
    loaded = loaded.with_split(run_split(loaded.names, metrics, config))
    views_section, view_rows = _views_section(state, loaded, views)
    test = loaded.test.nonzero().squeeze(-1).tolist()
    sections = [_summary_section(result_dir, capture_dir, metrics, config, state, loaded), views_section,
                _curves_section(metrics, loaded.units), _basis_section(state),
                _weights_section(state, loaded, test[0] if test else 0), _timings_section(metrics),
                _config_section(result_dir)]
    page = html_page(f"svflash report: {result_dir.name}", sections,
                     f"Reconstruction of {capture_dir} ({len(loaded)} photos).")
    return page, {"views": view_rows, "capture": str(capture_dir)}
