"""Leave-one-out validation on real flash photos of a planar sample (issue 5, item 5).

    python benchmarks/planar_real.py [--capture ../shared/data/flash_planar/bath_tile] [--json FILE]
        [--png FILE] [--resolution 64] [--num-basis 6] [--iterations 2] [--photos N]

Reads a planar folder (``svflash.io.planar``: parameters.json + images/, the sample square
at z = 0) as a flat grid mesh whose vertices observe the pixel they map to in each photo,
drops clipped samples (stored value 1), and for each photo k fits the package's stages
``brdf=basis``, ``weights=qp``, ``normals=lsq`` (from the registry, as the pipeline runs
them, ``--iterations`` rounds) on the other photos, then renders photo k with the fitted
SVBRDF (``svflash.brdf.shade``: the same forward model as the stages) and scores it.

PSNR is in the photos' own encoding: values clamped to [0, 1] and gamma-2.2 encoded (peak
1), over all grid cells, at the fitting resolution (photos averaged by area in linear
space); also reported: the linear-value PSNR, the PSNR over the cells not clipped in the
held-out photo (the clipped highlight is where the fit, which never sees clipped samples,
misses most), and a baseline: the mean of the other photos as the prediction. Writes ``{"mean_loo_psnr_db": x,
"photos": [{"name", "psnr_db", "psnr_linear_db", "clamped_fraction"}...], ...}`` and a
figure with one row per photo: photo | prediction | |error| x 4.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
DEFAULT_CAPTURE = HERE.parent.parent / "shared" / "data" / "flash_planar" / "bath_tile"


def stages(num_basis: int):
    """The reflectance stages, from the registry like ``svflash run`` gets them."""
    from svflash.registry import get_stage

    brdf = get_stage("brdf", "basis")
    weights = get_stage("weights", "qp")
    normals = get_stage("normals", "lsq")
    return [brdf(brdf.Config(num_basis=num_basis)), weights(), normals()]


def fit(state, observations, num_basis: int, iterations: int):
    """The fitted state after ``iterations`` rounds of brdf -> weights -> normals."""
    state = state.replace(observations=observations)
    pipeline = stages(num_basis)
    for _ in range(iterations):
        for stage in pipeline:
            state = stage(None, state.replace(info={}))     # the reflectance stages read only the state
    return state


def predict(state, observations):
    """``(N, 3)`` predicted linear values of ``observations`` with the fitted SVBRDF."""
    from svflash.brdf import BrdfModel, shade

    options = BrdfModel.of(state)
    vertex = observations.vertex
    return shade(state.basis, state.weights[vertex], observations.light, observations.view,
                 state.shading_normals()[vertex], observations.irradiance, **options.brdf_kwargs())


def psnr(prediction: np.ndarray, reference: np.ndarray) -> float:
    """PSNR (dB) for peak 1."""
    mse = float(np.mean((prediction - reference) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def encode(values: np.ndarray) -> np.ndarray:
    from svflash.io.planar import GAMMA

    return np.clip(values, 0.0, 1.0) ** (1.0 / GAMMA)


def leave_one_out(capture: Path, resolution: int, num_basis: int, iterations: int, photos: int = 0,
                  progress: bool = True) -> dict:
    """Leave-one-out scores (see the module docstring) and the images for the figure."""
    from svflash.io.planar import grid_mesh, load_planar, planar_observations, resample
    from svflash.progress import progress_bar
    from svflash.types import State

    planar = load_planar(capture)
    count = len(planar.names) if photos <= 0 else min(photos, len(planar.names))
    resolution = min(resolution, planar.images.shape[1])
    images, clamped = resample(planar, resolution)
    images, clamped = images[:count], clamped[:count]
    vertices, faces = grid_mesh(resolution, planar.size)
    all_rows = np.ones(clamped.shape, dtype=bool)
    everything = planar_observations(vertices, images, all_rows, planar.camera[:count], planar.light[:count],
                                     planar.power)
    start = State(torch.as_tensor(vertices), torch.as_tensor(faces, dtype=torch.long))
    # rows of `everything` run vertex by vertex, photo by photo, like clamped's transpose
    unclipped_rows = torch.as_tensor(~clamped.reshape(count, -1).T.ravel())
    results, figure_rows = [], []
    for k in progress_bar(range(count), "leave one out", enabled=progress):
        began = time.perf_counter()
        training = everything.select(unclipped_rows & (everything.photo != k))
        state = fit(start, training, num_basis, iterations)
        held_out = everything.in_photos(torch.arange(count) == k)
        predicted = predict(state, held_out).numpy().reshape(resolution, resolution, 3)
        photo = images[k]
        unclipped = ~clamped[k]
        others = np.delete(images, k, axis=0).mean(axis=0)
        shown_photo, shown_prediction = encode(photo), encode(predicted)
        results.append({"name": planar.names[k], "psnr_db": psnr(shown_prediction, shown_photo),
                        "psnr_linear_db": psnr(np.clip(predicted, 0, 1), photo),
                        "psnr_unclipped_db": psnr(shown_prediction[unclipped], shown_photo[unclipped]),
                        "baseline_psnr_db": psnr(encode(others), shown_photo),
                        "clamped_fraction": float(clamped[k].mean()),
                        "seconds": time.perf_counter() - began})
        figure_rows.append((shown_photo, shown_prediction))
    mean = float(np.mean([r["psnr_db"] for r in results]))
    summary = {"capture": str(capture), "mean_loo_psnr_db": mean,
               "mean_loo_psnr_linear_db": float(np.mean([r["psnr_linear_db"] for r in results])),
               "mean_loo_psnr_unclipped_db": float(np.mean([r["psnr_unclipped_db"] for r in results])),
               "mean_baseline_psnr_db": float(np.mean([r["baseline_psnr_db"] for r in results])),
               "photos": results, "resolution": resolution, "num_basis": num_basis, "iterations": iterations,
               "psnr_space": "gamma 2.2 encoded, clamped to [0, 1], peak 1", "size": planar.size}
    return {"summary": summary, "figure": figure_rows}


def write_figure(path: Path, rows) -> None:
    """One row per photo: photo | prediction | |error| x 4 (already display-encoded)."""
    from svflash.io.images import write_png

    gap = 4
    lines = []
    for photo, predicted in rows:
        error = np.clip(np.abs(photo - np.clip(predicted, 0, 1)) * 4, 0, 1)
        spacer = np.ones((photo.shape[0], gap, 3))
        lines.append(np.concatenate([photo, spacer, np.clip(predicted, 0, 1), spacer, error], axis=1))
        lines.append(np.ones((gap, lines[-1].shape[1], 3)))
    write_png(path, np.concatenate(lines[:-1], axis=0), srgb=False)


def print_table(summary: dict) -> None:
    print(f"{'photo':<12} {'PSNR dB':>8} {'linear dB':>10} {'unclipped':>10} {'baseline':>9} {'clipped':>8} {'s':>6}")
    for row in summary["photos"]:
        print(f"{row['name']:<12} {row['psnr_db']:8.2f} {row['psnr_linear_db']:10.2f} {row['psnr_unclipped_db']:10.2f} "
              f"{row['baseline_psnr_db']:9.2f} {row['clamped_fraction']:8.3f} {row['seconds']:6.1f}")
    print(f"{'mean':<12} {summary['mean_loo_psnr_db']:8.2f} {summary['mean_loo_psnr_linear_db']:10.2f} "
          f"{summary['mean_loo_psnr_unclipped_db']:10.2f} {summary['mean_baseline_psnr_db']:9.2f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capture", default=str(DEFAULT_CAPTURE), help="planar folder (parameters.json, images/)")
    parser.add_argument("--json", default="", help="write the scores here")
    parser.add_argument("--png", default="", help="write the side-by-side figure here")
    parser.add_argument("--resolution", type=int, default=64, help="fitting grid (photos averaged down to it)")
    parser.add_argument("--num-basis", type=int, default=6)
    parser.add_argument("--iterations", type=int, default=2, help="rounds of brdf -> weights -> normals")
    parser.add_argument("--photos", type=int, default=0, help="use only the first N photos (0: all)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from svflash.errors import UserError

    try:
        out = leave_one_out(Path(args.capture), args.resolution, args.num_basis, args.iterations, args.photos,
                            not args.no_progress)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print_table(out["summary"])
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        from svflash.io.outputs import json_ready

        Path(args.json).write_text(json.dumps(json_ready(out["summary"]), indent=1))   # inf (perfect) -> null
    if args.png:
        write_figure(Path(args.png), out["figure"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
