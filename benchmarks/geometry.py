"""Geometry refinement from the visual hull on a Mitsuba 3 capture with fine relief.

    python benchmarks/geometry.py [--photos 72] [--test-photos 8] [--resolution 512]
        [--relief 0.0005] [--iterations 6] [--plugins poisson,nehab] [--spp 64]
        [--variant scalar_rgb|llvm_ad_rgb] [--json FILE] [--keep DIR]

A ~10 cm sphere with bumps and ridges of ``--relief`` metres (0.5 mm) and three rough-plastic
materials is rendered by Mitsuba 3 (benchmarks/mitsuba_capture.py: an independent renderer)
from ``--photos`` flash views plus ``--test-photos`` held-out views. For each geometry plugin,
``svflash run`` starts from the visual hull of the masks (``init=visual_hull``) and alternates
observe -> brdf -> weights -> normals -> geometry until the test RMSE rises or
``--iterations``. Reported per plugin: mean and max distance between the true surface and
the initial / final mesh (symmetric: both directions' vertex-to-surface distances, pymeshlab),
``distance_ratio`` = final / initial mean distance, held-out PSNR of the final result on the
extra views (rendered by svflash, inside the masks, peak = 99th percentile of the photos),
iterations until the stop, seconds per stage and in total.
Targets: distance_ratio <= 0.5; held-out PSNR >= 30 dB; a whole run <= 10 minutes.
Not done here (yet): the same with SfM poses instead of the true ones.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def symmetric_distance(mesh_a: dict, mesh_b: dict) -> dict:
    from svflash.geometry.surface import hausdorff

    forward = hausdorff(mesh_a["vertices"], mesh_a["faces"], mesh_b["vertices"], mesh_b["faces"])
    backward = hausdorff(mesh_b["vertices"], mesh_b["faces"], mesh_a["vertices"], mesh_a["faces"])
    return {"mean": 0.5 * (forward["mean"] + backward["mean"]), "max": max(forward["max"], backward["max"])}


def held_out_psnr(result: Path, views: Path, work: Path) -> float:
    from svflash.cli import main as cli
    from svflash.io.images import read_image

    out = work / "held_out_renders"
    if cli(["render", f"result={result}", f"cameras={views / 'sparse' / '0'}", f"out={out}", "png=false",
            f"flash={views / 'flash.yaml'}"]) != 0:
        raise RuntimeError("svflash render failed")
    squared, count, peaks = 0.0, 0, []
    for image in sorted((views / "images").glob("*.exr")):
        photo = read_image(image)
        render = read_image(out / image.name)
        mask = read_image(views / "masks" / f"{image.stem}.png", "linear")[..., 0] > 0
        squared += float(((photo - render)[mask] ** 2).sum())
        count += int(mask.sum()) * photo.shape[-1]
        peaks.append(float(np.percentile(photo[mask], 99)))
    return 20 * math.log10(max(peaks) / math.sqrt(squared / count))


def run_plugin(plugin: str, capture: Path, output: Path, iterations: int) -> dict:
    from svflash.api import run
    from svflash.io.result import load_mesh

    tick = time.perf_counter()
    metrics = run(capture, output, ["init=visual_hull", f"geometry={plugin}", f"pipeline.max_iterations={iterations}",
                                    "progress=false"])
    seconds = time.perf_counter() - tick
    truth = load_mesh(capture / "ground_truth" / "mesh.ply")
    initial = symmetric_distance(load_mesh(output / "init_mesh.ply"), truth)
    final = symmetric_distance(load_mesh(output / "mesh.ply"), truth)
    stages = {}
    for record in metrics["iterations"]:
        for kind, value in record["seconds"].items():
            stages[kind] = stages.get(kind, 0.0) + value
    return {"plugin": plugin, "initial_mean_distance": initial["mean"], "initial_max_distance": initial["max"],
            "final_mean_distance": final["mean"], "final_max_distance": final["max"],
            "distance_ratio": final["mean"] / initial["mean"], "iterations": len(metrics["iterations"]),
            "best_iteration": metrics["best_iteration"], "stopped": metrics["stopped"], "seconds": seconds,
            "init_seconds": metrics["init"]["seconds"], "stage_seconds": stages,
            "test_psnr_per_iteration": [r.get("test_psnr_db") for r in metrics["iterations"]]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=72)
    parser.add_argument("--test-photos", type=int, default=8)
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--relief", type=float, default=0.0005)
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--plugins", default="poisson,nehab")
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--variant", default="scalar_rgb")
    parser.add_argument("--json", default="")
    parser.add_argument("--keep", default="")
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))
    from mitsuba_capture import render_capture

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="svflash_geometry_"))
    capture = root / "capture"
    tick = time.perf_counter()
    if not (capture / "sparse").is_dir():
        render_capture(capture, mesh="sphere", photos=args.photos, resolution=args.resolution, spp=args.spp,
                       relief=args.relief, variant=args.variant, test_photos=args.test_photos, progress=True)
    render_seconds = time.perf_counter() - tick
    results = []
    for plugin in args.plugins.split(","):
        output = root / f"output_{plugin}"
        result = run_plugin(plugin, capture, output, args.iterations)
        result["held_out_psnr_db"] = held_out_psnr(output, capture / "test_views", output) \
            if (capture / "test_views").is_dir() else None
        results.append(result)
    print(f"capture: {args.photos} photos {args.resolution}x{args.resolution}, relief {args.relief * 1000:.2f} mm, "
          f"rendered in {render_seconds:.0f} s")
    print(f"{'plugin':<8} {'init mean/max (mm)':>20} {'final mean/max (mm)':>20} {'ratio':>6} {'PSNR':>7} "
          f"{'iters':>5} {'seconds':>8}")
    for r in results:
        print(f"{r['plugin']:<8} {r['initial_mean_distance'] * 1e3:>9.4f}/{r['initial_max_distance'] * 1e3:<9.3f} "
              f"{r['final_mean_distance'] * 1e3:>9.4f}/{r['final_max_distance'] * 1e3:<9.3f} {r['distance_ratio']:>6.3f} "
              f"{(r['held_out_psnr_db'] or float('nan')):>7.2f} {r['iterations']:>5} {r['seconds']:>8.0f}")
        print("         seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in r["stage_seconds"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps({
            "capture": {"photos": args.photos, "test_photos": args.test_photos, "resolution": args.resolution,
                        "relief_m": args.relief, "render_seconds": render_seconds},
            **{r["plugin"]: r for r in results}}, indent=1))
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
