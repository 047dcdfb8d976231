"""Reflectance on scenes nobody tuned for: Mitsuba captures of several shapes and materials,
scored on held-out views and under an unseen light, against a per-vertex Lambertian baseline.

    python benchmarks/reflectance_scenes.py --group dev|seen|held_out|all [--scenes NAME,...]
        [--brdf basis,free_diffuse] [--starts hull,true_mesh] [--resolution 512] [--spp 64]
        [--photos 72] [--keep DIR] [--json FILE] [--override KEY=VALUE ...]

Scenes (``benchmarks/scenes.py``): the **development** group (``DEV_SCENES``: a ridged torus
of textured colour under a clear coat with a gold band, a bunny of glossy red plastic, rough
copper and textured off-white plastic with 0.5 mm relief, a bumpy sphere of gold, silver and
blue plastic) is what settings were chosen on. The **held-out** group (``HELD_OUT_SCENES``:
``random:SEED`` scenes drawn from the same shapes and material kinds) is run only once a
change is final; the notes report the groups apart. ``SEEN_SCENES`` (``random:1..3``) were the
first held-out group: run once after the first round of changes, then looked into (their error
budgets); they are development scenes now, reported as their own group (``--group seen``), and
``random:4..6`` took their place.

Each scene has 72 train photos (flash 2 cm beside the lens), 8 held-out views with their
flash and 8 views lit by a point light 15 cm from the camera (``light_views``). For each
``--brdf`` and start:

- ``hull``: ``svflash run`` as a user would (``init=auto``: the visual hull of the masks,
  the default geometry stage), plus ``--override`` arguments;
- ``true_mesh``: the same stages from the true mesh with the geometry fixed
  (``init=mesh init.path=ground_truth/working_mesh.ply geometry=none``, the true surface at
  the pipeline's vertex density): reflectance alone.

Scores (``benchmarks/scoring.py``): display PSNR (clip to [0, 1], gamma 1/2.2, inside the
object) and linear PSNR on the held-out views (``test``) and under the unseen light
(``light``), the fraction of spurious highlights (render brighter than 2x the photo), the
fit's seconds per iteration (brdf + weights + normals stages). The baseline is each vertex's
median albedo on the visual hull, rendered Lambertian (``lambertian``).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

DEV_SCENES = ("torus_coat", "bunny_mix", "sphere_metals")
SEEN_SCENES = ("random:1", "random:2", "random:3")
HELD_OUT_SCENES = ("random:4", "random:5", "random:6")
FIT_STAGES = ("brdf", "weights", "normals")


def scene_directory(root: Path, name: str, args) -> Path:
    """The rendered capture of scene ``name`` under ``root`` (rendered once, then reused)."""
    from scenes import render_scene, scene_spec

    directory = root / f"{name.replace(':', '_')}_{args.resolution}"
    stamp = {"scene": name, "photos": args.photos, "resolution": args.resolution, "spp": args.spp}
    stamp_file = directory / "benchmark_stamp.json"
    if stamp_file.is_file() and json.loads(stamp_file.read_text()) == stamp:
        return directory
    if directory.exists():
        shutil.rmtree(directory)
    render_scene(directory, scene_spec(name), photos=args.photos, resolution=args.resolution, spp=args.spp,
                 variant=args.variant)
    stamp_file.write_text(json.dumps(stamp))
    return directory


def true_mesh(capture: Path) -> Path:
    """The true surface at the pipeline's vertex density (``working_mesh.ply``; older captures: ``mesh.ply``)."""
    working = capture / "ground_truth" / "working_mesh.ply"
    return working if working.is_file() else capture / "ground_truth" / "mesh.ply"


def fit_seconds_per_iteration(metrics: dict) -> float:
    iterations = metrics["iterations"]
    if not iterations:
        return float("nan")
    return sum(sum(it["seconds"].get(kind, 0.0) for kind in FIT_STAGES) for it in iterations) / len(iterations)


def run_variant(capture: Path, output: Path, brdf: str, start: str, overrides: List[str], reuse: bool = False) -> dict:
    """One ``svflash run``, scored on the scene's held-out and unseen-light views (``reuse``: score the
    finished run already in ``output`` instead of running again)."""
    from materials import main as materials_report  # prints the per-material table of the run
    from scoring import score_views

    from svflash.api import run
    from svflash.io.result import load_result

    arguments = [f"brdf={brdf}", "progress=false", *overrides]
    if start == "true_mesh":
        arguments += ["init=mesh", f"init.path={true_mesh(capture)}", "geometry=none"]
    tick = time.perf_counter()
    if reuse and (output / "metrics.json").is_file():
        metrics = json.loads((output / "metrics.json").read_text())
    else:
        if output.exists():
            shutil.rmtree(output)
        metrics = run(capture, output, arguments)
    seconds = metrics.get("seconds_total", time.perf_counter() - tick)
    state, _ = load_result(output, dtype=torch.float64)
    row = {"brdf": brdf, "start": start, "seconds": seconds, "iterations": len(metrics["iterations"]),
           "best_iteration": metrics["best_iteration"], "vertices": state.num_vertices,
           "fit_seconds_per_iteration": fit_seconds_per_iteration(metrics),
           "pipeline_test_psnr_db": [it.get("test_psnr_db") for it in metrics["iterations"]]}
    for label, views in (("test", capture / "test_views"), ("light", capture / "light_views")):
        scores = score_views(state, views, output / f"renders_{label}")
        row.update({f"{label}_{key}": value for key, value in scores.items() if key not in ("views", "pixels")})
    row["materials"] = materials_report(["--capture", str(capture), "--result", str(output)])[0]["materials"]
    return row


def baseline_row(capture: Path) -> dict:
    from scoring import lambertian_state, score_views

    tick = time.perf_counter()
    state = lambertian_state(capture)
    row = {"brdf": "lambertian", "start": "hull", "vertices": state.num_vertices}
    for label, views in (("test", capture / "test_views"), ("light", capture / "light_views")):
        scores = score_views(state, views)
        row.update({f"{label}_{key}": value for key, value in scores.items() if key not in ("views", "pixels")})
    row["seconds"] = time.perf_counter() - tick
    return row


def print_table(results: Dict[str, List[dict]], groups: Dict[str, str]) -> None:
    header = (f"{'scene':<16} {'group':<9} {'model':<13} {'start':<10} {'test dB':>8} {'(lin)':>6} {'light dB':>9} "
              f"{'(lin)':>6} {'spur %':>7} {'vis %':>6} {'fit s/it':>9} {'run s':>6}")
    print(header)
    for scene, rows in results.items():
        for row in rows:
            print(f"{scene:<16} {groups[scene]:<9} {row['brdf']:<13} {row['start']:<10} "
                  f"{row['test_display_psnr_db']:>8.2f} {row['test_linear_psnr_db']:>6.1f} "
                  f"{row['light_display_psnr_db']:>9.2f} {row['light_linear_psnr_db']:>6.1f} "
                  f"{100 * row['test_spurious_fraction']:>7.2f} {100 * row['test_spurious_visible_fraction']:>6.2f} "
                  f"{row.get('fit_seconds_per_iteration', float('nan')):>9.1f} {row['seconds']:>6.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--group", default="dev", choices=("dev", "seen", "held_out", "all"))
    parser.add_argument("--scenes", default="", help="comma-separated scene names (instead of --group)")
    parser.add_argument("--brdf", default="basis,free_diffuse")
    parser.add_argument("--starts", default="hull,true_mesh")
    parser.add_argument("--baseline", default="true", choices=("true", "false"))
    parser.add_argument("--photos", type=int, default=72)
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--variant", default="llvm_ad_rgb")
    parser.add_argument("--override", action="append", default=[], help="extra svflash run KEY=VALUE")
    parser.add_argument("--keep", default="")
    parser.add_argument("--reuse-runs", action="store_true", help="score runs already finished under --keep")
    parser.add_argument("--json", default="")
    args = parser.parse_args()
    if args.scenes:
        scenes = args.scenes.split(",")
    else:
        scenes = {"dev": list(DEV_SCENES), "seen": list(SEEN_SCENES), "held_out": list(HELD_OUT_SCENES),
                  "all": [*DEV_SCENES, *SEEN_SCENES, *HELD_OUT_SCENES]}[args.group]
    groups = {name: "held_out" if name in HELD_OUT_SCENES else "seen" if name in SEEN_SCENES else "dev"
              for name in scenes}
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="svflash_reflectance_"))
    root.mkdir(parents=True, exist_ok=True)
    results: Dict[str, List[dict]] = {}
    for scene in scenes:
        capture = scene_directory(root, scene, args)
        rows = []
        for brdf in args.brdf.split(","):
            for start in args.starts.split(","):
                output = root / "runs" / f"{scene.replace(':', '_')}_{args.resolution}" / f"{brdf}_{start}"
                rows.append(run_variant(capture, output, brdf, start, args.override, args.reuse_runs))
                print(json.dumps({"scene": scene, **rows[-1]}), flush=True)
        if args.baseline == "true":
            rows.append(baseline_row(capture))
        results[scene] = rows
    print_table(results, groups)
    if args.json:
        Path(args.json).write_text(json.dumps({"settings": vars(args), "groups": groups, "results": results},
                                              indent=1))
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
