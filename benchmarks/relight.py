"""Benchmark of relighting (`svflash render`): an environment map and a point light, with shadows.

    python benchmarks/relight.py [--result DIR] [--envmap EXR] [--resolution 256] [--samples 256]
        [--supersample 3] [--repeat 3] [--baseline REV] [--cli true] [--json FILE]

On the bundled example's result (``--result``; without it, the README's example
``svflash run capture=tests/data/bumpy_sphere pipeline.max_iterations=1`` is run into a
temporary folder first), one turntable view of ``--resolution`` pixels:

- ``envmap``: ``render_relit`` under ``--envmap`` (default ``../shared/data/envmaps/studio.exr``,
  a synthetic sky with a sun where it is missing) at ``--samples`` per pixel, shadows on
  (the caster is built inside the timing), ``sampling=envmap``, then ``sampling=mis``;
- ``point``: an off-axis point light with its shadow, by ``render_relit`` and by
  ``render_view`` (the path of ``svflash render lights=`` with per-image point lights);
- ``cli`` (``--cli true``): the whole ``svflash render ... envmap= turntable=1`` command in a
  fresh process (imports, reading the map and writing the EXR included);
- ``--baseline REV``: the envmap case again with ``svflash/render/relight.py`` as it was at
  git revision REV (e.g. the commit before the batched estimator), for old vs new.

Each case runs ``--repeat`` times; the table and JSON give the best and the median seconds
(the 2-core machine is shared, so single timings are noisy), the load average before and
after, and the shaded pixels. Target (issue 16): envmap at 256x256 and 256 samples <= 10 s.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ENVMAP = REPO.parent / "shared" / "data" / "envmaps" / "studio.exr"
TARGET_SECONDS = 10.0


def example_result(folder: Path) -> Path:
    """Run the README's example into ``folder`` / example and return that result folder."""
    from svflash.cli import main

    output = folder / "example"
    code = main(["run", f"capture={REPO / 'tests/data/bumpy_sphere'}", f"output={output}",
                 "pipeline.max_iterations=1"])
    if code != 0:
        raise SystemExit(f"the example run failed (exit {code}); pass --result DIR")
    return output


def synthetic_sky(path: Path) -> Path:
    """A 128x256 sky (brighter toward the zenith) with a small sun, written as EXR."""
    import numpy as np

    from svflash.io.images import write_exr

    height = 128
    rows = np.linspace(1.2, 0.1, height)[:, None, None] * np.array([0.6, 0.7, 1.0])
    image = np.broadcast_to(rows, (height, 2 * height, 3)).copy()
    image[30:33, 40:43] = 200.0
    write_exr(path, image)
    return path


def timed(function, repeat: int) -> dict:
    """Best and median seconds of ``repeat`` calls, and the last call's result."""
    seconds, result = [], None
    for _ in range(repeat):
        tick = time.perf_counter()
        result = function()
        seconds.append(time.perf_counter() - tick)
    return {"best_s": min(seconds), "median_s": statistics.median(seconds), "runs_s": seconds, "result": result}


def baseline_module(revision: str, scratch: Path):
    """``svflash.render.relight`` as it was at git ``revision``, imported under another name
    from a copy in ``scratch``."""
    source = subprocess.run(["git", "-C", str(REPO), "show", f"{revision}:svflash/render/relight.py"],
                            check=True, capture_output=True, text=True).stdout
    path = scratch / "relight_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("relight_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["relight_baseline"] = module
    spec.loader.exec_module(module)
    return module


def cli_seconds(result: Path, envmap: Path, args, out: Path) -> dict:
    """Wall seconds of the whole ``svflash render`` command in a fresh process, writing to ``out``."""
    command = [sys.executable, "-c", "import sys; from svflash.cli import main; sys.exit(main(sys.argv[1:]))",
               "render", f"result={result}", f"envmap={envmap}", "turntable=1", f"resolution={args.resolution}",
               f"samples={args.samples}", f"supersample={args.supersample}", "gif=false",
               f"out={out}"]

    def run():
        subprocess.run(command, check=True, capture_output=True)

    return timed(run, args.repeat)


def print_table(summary: dict) -> None:
    """The settings, then one row per case: best and median seconds and every run's."""
    load = summary["load_average_before"][0], summary["load_average_after"][0]
    print(f"{summary['resolution']}x{summary['resolution']}, {summary['samples']} samples, supersample "
          f"{summary['supersample']}, shadows on; {summary['result']}; {Path(summary['envmap']).name}; "
          f"load average {load[0]:.1f} -> {load[1]:.1f} on {summary['cpu_count']} CPUs")
    print(f"{'case':<24} {'best s':>8} {'median s':>9}  runs")
    for name, row in summary["cases"].items():
        runs = ", ".join(f"{s:.2f}" for s in row["runs_s"])
        print(f"{name:<24} {row['best_s']:>8.2f} {row['median_s']:>9.2f}  {runs}")
    verdict = "met" if summary["envmap_target_met"] else "NOT met"
    print(f"target: envmap <= {TARGET_SECONDS:.0f} s at 256x256, 256 samples ({verdict} at these settings)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--result", default="")
    parser.add_argument("--envmap", default=str(DEFAULT_ENVMAP))
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--supersample", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--baseline", default="", help="a git revision to time the old relight.py at")
    parser.add_argument("--cli", default="true", choices=("true", "false"))
    parser.add_argument("--json", default="")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="relight_bench_") as scratch:
        benchmark(args, Path(scratch))


def benchmark(args, scratch: Path) -> None:
    """Time the cases (module docstring), print the table and write ``args.json``."""
    from svflash.io.result import load_result
    from svflash.render.envmap import load_envmap
    from svflash.render.relight import render_relit
    from svflash.render.shade import PointLight, render_view
    from svflash.render.shadows import ShadowCaster
    from svflash.render.turntable import turntable_views

    result = Path(args.result) if args.result else example_result(scratch)
    envmap = Path(args.envmap)
    if not envmap.is_file():
        print(f"{envmap} not found: a synthetic sky instead")
        envmap = synthetic_sky(scratch / "sky.exr")
    state, _ = load_result(result)
    _, intrinsics, world_to_camera, width, height = turntable_views(
        state.vertices, 1, args.resolution, 20.0, 30.0, (0.0, 0.0, 1.0), state.dtype, state.device)[0]
    view = (intrinsics, world_to_camera, width, height)
    env = load_envmap(envmap, dtype=state.dtype)
    centre = 0.5 * (state.vertices.min(0).values + state.vertices.max(0).values)
    size = float((state.vertices.max(0).values - state.vertices.min(0).values).norm())
    light = PointLight(centre + torch.tensor([1.5, -1.0, 1.2], dtype=state.dtype) * size,
                       torch.full((3,), 4.0 * size ** 2, dtype=state.dtype))
    load_before = os.getloadavg()
    common = dict(supersample=args.supersample, seed=0)
    cases = {
        "envmap": lambda: render_relit(state, *view, [env], args.samples, True, sampling="envmap", **common),
        "envmap_mis": lambda: render_relit(state, *view, [env], args.samples, True, sampling="mis", **common),
        "point_relit": lambda: render_relit(state, *view, [light], 1, True, **common),
        "point_render_view": lambda: render_view(state, *view, light, supersample=args.supersample,
                                                 shadows=ShadowCaster(state.vertices, state.faces)),
    }
    if args.baseline:
        old = baseline_module(args.baseline, scratch)
        # relight.py held load_envmap until the split into envmap.py; later revisions load with today's
        old_env = getattr(old, "load_envmap", load_envmap)(envmap, dtype=state.dtype)
        cases[f"envmap_at_{args.baseline}"] = lambda: old.render_relit(state, *view, [old_env], args.samples, True,
                                                                       sampling="envmap", **common)
    report = {}
    for name, function in cases.items():
        timing = timed(function, args.repeat)
        image, covered = timing.pop("result")
        report[name] = {**timing, "mean_radiance": float(image.mean()), "covered_pixels": int(covered.sum())}
    if args.cli == "true":
        report["cli_envmap"] = cli_seconds(result, envmap, args, scratch / "cli")
        report["cli_envmap"].pop("result")
    summary = {"result": str(result), "envmap": str(envmap), "resolution": args.resolution, "samples": args.samples,
               "supersample": args.supersample, "repeat": args.repeat, "torch_threads": torch.get_num_threads(),
               "cpu_count": os.cpu_count(), "load_average_before": load_before,
               "load_average_after": os.getloadavg(), "target_envmap_s": TARGET_SECONDS, "cases": report,
               "envmap_target_met": report["envmap"]["best_s"] <= TARGET_SECONDS}
    print_table(summary)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    if not math.isfinite(report["envmap"]["mean_radiance"]):
        raise SystemExit("the envmap render is not finite")


if __name__ == "__main__":
    main()
