"""Scale benchmark (issue 15): seconds per stage and peak memory of `svflash run` against the
number of photos and their size.

    python benchmarks/scale.py [--photos 60 120 240 400] [--megapixels 1 2] [--iterations 1]
                               [--work DIR] [--json FILE]

For each (photos, megapixels) pair: a synthetic capture (`svflash synth mesh=bumpy_sphere`, square
photos of ~N MP, half-float EXR, kept in --work and reused), then `svflash run` in a fresh process
with `pipeline.max_iterations=1` (the defaults otherwise). Its peak resident memory is the child's
own maximum (``os.wait4``'s ru_maxrss, the same number as /usr/bin/time's "Maximum resident set
size"); the seconds per stage come from its metrics.json (``load+other`` is the wall time less the
stages: reading the photos, checks, writing). The table ends with the fitted growth: the
exponents b in time ~ (photos x pixels)^b and peak ~ (photos x pixels)^b (least squares on
logarithms; 1 is linear). Targets (issue 15): 160 photos of 1 MP within 2.5 GB; 400 of 2 MP
within 8 GB; memory growing with the mesh and a chunk, not with the photos.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

STAGES = ("init", "observe", "brdf", "weights", "normals", "geometry", "evaluate")


def side_for(megapixels: float) -> int:
    """The side of a square photo of about ``megapixels`` MP (a multiple of 8)."""
    return int(round(math.sqrt(megapixels * 1e6) / 8.0)) * 8


def run_measured(command: list, log: Path) -> tuple[float, float, int]:
    """``(wall seconds, peak RSS GB, exit status)`` of ``command`` run as a child (output to ``log``)."""
    start = time.perf_counter()
    with open(log, "w") as out:
        child = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    return time.perf_counter() - start, usage.ru_maxrss / 2 ** 20, child.returncode


def make_capture(work: Path, photos: int, side: int) -> Path:
    capture = work / f"capture_{photos}x{side}"
    if (capture / "sparse").is_dir():
        return capture
    command = [sys.executable, "-m", "svflash.cli", "synth", f"out={capture}", "mesh=bumpy_sphere",
               f"num_photos={photos}", f"resolution={side}", "half=true", "progress=false"]
    seconds, _, code = run_measured(command, work / f"synth_{photos}x{side}.log")
    if code != 0:
        raise SystemExit(f"synth failed ({code}); see {work / f'synth_{photos}x{side}.log'}")
    print(f"  synthesised {photos} photos of {side}x{side} in {seconds:.0f} s", flush=True)
    return capture


def measure(work: Path, photos: int, megapixels: float, iterations: int) -> dict:
    side = side_for(megapixels)
    capture = make_capture(work, photos, side)
    output = work / f"run_{photos}x{side}"
    command = [sys.executable, "-m", "svflash.cli", "run", f"capture={capture}", f"output={output}",
               f"pipeline.max_iterations={iterations}", "pipeline.resume=false", "progress=false"]
    seconds, peak_gb, code = run_measured(command, work / f"run_{photos}x{side}.log")
    row = {"photos": photos, "megapixels": side * side / 1e6, "side": side, "seconds": seconds,
           "peak_gb": peak_gb, "exit": code, "photos_float32_gb": photos * 3 * side * side * 4 / 2 ** 30}
    if code == 0:
        metrics = json.loads((output / "metrics.json").read_text())
        stage_seconds = {"init": metrics["init"]["seconds"]}
        for record in metrics["iterations"]:
            for stage, value in record["seconds"].items():
                stage_seconds[stage] = stage_seconds.get(stage, 0.0) + value
        stage_seconds["load+other"] = seconds - sum(stage_seconds.values())
        row["stage_seconds"] = stage_seconds
    return row


def growth(rows: list, key: str) -> float | None:
    """The exponent b of ``key ~ (photos x pixels)^b`` over ``rows`` (None with fewer than 2 sizes)."""
    points = [(math.log(r["photos"] * r["megapixels"]), math.log(r[key])) for r in rows if r["exit"] == 0]
    if len({x for x, _ in points}) < 2:
        return None
    mean_x = sum(x for x, _ in points) / len(points)
    mean_y = sum(y for _, y in points) / len(points)
    return sum((x - mean_x) * (y - mean_y) for x, y in points) / sum((x - mean_x) ** 2 for x, _ in points)


def table(rows: list) -> str:
    head = ["photos", "MP", "peak GB", "photos f32 GB", "total s", *STAGES, "load+other"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        stages = r.get("stage_seconds", {})
        cells = [str(r["photos"]), f"{r['megapixels']:.2f}", f"{r['peak_gb']:.2f}", f"{r['photos_float32_gb']:.2f}",
                 f"{r['seconds']:.0f}" + ("" if r["exit"] == 0 else f" (exit {r['exit']})"),
                 *[f"{stages[s]:.1f}" if s in stages else "-" for s in (*STAGES, "load+other")]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, nargs="+", default=[60, 120, 240, 400])
    parser.add_argument("--megapixels", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--iterations", type=int, default=1)
    parser.add_argument("--work", default="/tmp/svflash_scale")
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for megapixels in args.megapixels:
        for photos in args.photos:
            print(f"{photos} photos of {megapixels:g} MP ...", flush=True)
            rows.append(measure(work, photos, megapixels, args.iterations))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    print(table(rows))
    fitted = {"time_exponent": growth(rows, "seconds"), "peak_exponent": growth(rows, "peak_gb")}
    print(f"growth with photos x pixels: time ~ ^{fitted['time_exponent']}, peak memory ~ ^{fitted['peak_exponent']}"
          " (1 = linear)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "growth": fitted, "iterations": args.iterations},
                                              indent=1))
    return 0 if all(r["exit"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
