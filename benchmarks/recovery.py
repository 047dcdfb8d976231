"""Reflectance recovery with the true geometry given (issue: reflectance, item 5).

    python benchmarks/recovery.py [--source synth|mitsuba|both] [--photos 40] [--resolution 192]
        [--num-basis 3] [--iterations 3] [--json FILE] [--keep DIR]

For each source, makes a capture (``svflash synth``: the package's own renderer; or
``benchmarks/mitsuba_capture.py``: Mitsuba 3, an independent renderer with rough-plastic
GGX materials), runs ``svflash run`` with ``init=mesh`` on the true mesh (brdf=basis,
weights=qp, normals=lsq, geometry=none), and reports:

- held-out PSNR: the pipeline's test photos (a seeded 10% of the photos, never fitted),
  rendered by svflash and compared inside the masks, peak = the 99th percentile of the
  photos' radiance (``svflash.render.shade.photometric_error``);
- the median angle between the recovered shading normals and the true normals over the
  vertices with at least 5 observations;
- seconds per stage and in total.
Targets: PSNR >= 35 dB (synth), >= 30 dB (Mitsuba); median normal error <= 3 degrees.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent


def make_source(source: str, directory: Path, photos: int, resolution: int, seed: int) -> Path:
    if source == "synth":
        from svflash.synth import SynthOptions, make_capture

        make_capture(SynthOptions(out=str(directory), num_photos=photos, resolution=resolution, subdivisions=5,
                                  seed=seed), progress=False)
        return directory
    sys.path.insert(0, str(HERE))
    from mitsuba_capture import render_capture

    render_capture(directory, photos=photos, resolution=resolution, seed=seed, progress=False)
    return directory


def true_normals(capture: Path) -> np.ndarray:
    from svflash.io.result import load_mesh

    mesh = load_mesh(capture / "ground_truth" / "mesh.ply")
    if "normals" in mesh:
        return mesh["normals"]
    from svflash.geometry.mesh import vertex_normals
    return vertex_normals(torch.as_tensor(mesh["vertices"]), torch.as_tensor(mesh["faces"])).numpy()


def evaluate(source: str, capture: Path, output: Path, num_basis: int, iterations: int) -> dict:
    from svflash.api import run
    from svflash.io.result import load_mesh

    tick = time.perf_counter()
    # The geometry is given: start from the capture's mesh.ply (the true mesh) and keep it.
    metrics = run(capture, output, ["init=mesh", "geometry=none", f"brdf.num_basis={num_basis}",
                                    f"pipeline.max_iterations={iterations}", "pipeline.stop_when_test_rises=false",
                                    "progress=false"])
    seconds = time.perf_counter() - tick
    result = load_mesh(output / "mesh.ply")
    truth = true_normals(capture)
    cosine = np.clip((result["normals"] * truth).sum(-1), -1, 1)
    angles = np.degrees(np.arccos(cosine))
    from svflash.io.capture import load_capture
    from svflash.render.observe import observe
    observed = observe(load_capture(capture), torch.as_tensor(result["vertices"], dtype=torch.float32),
                       torch.as_tensor(result["faces"])).counts_per_vertex().numpy() >= 5
    best = metrics["iterations"][metrics["best_iteration"] - 1]
    return {"source": source, "held_out_psnr_db": best["test_psnr_db"], "test_rmse": best["test_rmse"],
            "train_rmse": best["train_rmse"], "median_normal_error_deg": float(np.median(angles[observed])),
            "p90_normal_error_deg": float(np.percentile(angles[observed], 90)),
            "vertices": int(len(angles)), "observed_vertices": int(observed.sum()),
            "iterations": len(metrics["iterations"]), "seconds": seconds,
            "stage_seconds": {k: float(sum(it["seconds"].get(k, 0.0) for it in metrics["iterations"]))
                              for k in ("observe", "brdf", "weights", "normals", "evaluate")},
            "psnr_per_iteration": [it["test_psnr_db"] for it in metrics["iterations"]]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", choices=("synth", "mitsuba", "both"), default="both")
    parser.add_argument("--photos", type=int, default=40)
    parser.add_argument("--resolution", type=int, default=192)
    parser.add_argument("--num-basis", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default="")
    parser.add_argument("--keep", default="", help="keep captures and outputs under this directory")
    args = parser.parse_args()
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="svflash_recovery_"))
    sources = ["synth", "mitsuba"] if args.source == "both" else [args.source]
    results = []
    for source in sources:
        capture = make_source(source, root / f"{source}_capture", args.photos, args.resolution, args.seed)
        results.append(evaluate(source, capture, root / f"{source}_output", args.num_basis, args.iterations))
    targets = {"synth": 35.0, "mitsuba": 30.0}
    print(f"{'source':<8} {'held-out PSNR':>14} {'target':>7} {'median normal err':>18} {'p90':>6} {'seconds':>8}")
    for r in results:
        print(f"{r['source']:<8} {r['held_out_psnr_db']:>11.2f} dB {targets[r['source']]:>7.1f} "
              f"{r['median_normal_error_deg']:>16.2f} ° {r['p90_normal_error_deg']:>6.2f} {r['seconds']:>8.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "photos": args.photos,
                                               "resolution": args.resolution, "num_basis": args.num_basis}, indent=1))
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
