"""Benchmark of the observe stage: visibility + samples of a ~100k-vertex mesh in 72 photos.

    python benchmarks/observe.py [--photos 72 --resolution 512 --vertices 100000] [--json FILE]

Prints a table and writes JSON: seconds (total, rendering, per photo), peak resident memory
of the process (VmHWM, includes the photos themselves) and the increase over the baseline
before observing, observation count. Target on the 2-core machine: < 30 s and < 1 GB.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import time

import torch


def peak_rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def torus(vertices: int):
    import trimesh

    minor = int(round(math.sqrt(vertices / 1.75)))
    major = int(round(vertices / minor))
    mesh = trimesh.creation.torus(major_radius=0.035, minor_radius=0.015, major_sections=major, minor_sections=minor)
    return torch.as_tensor(mesh.vertices, dtype=torch.float32), torch.as_tensor(mesh.faces)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=72)
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--vertices", type=int, default=100_000)
    parser.add_argument("--json", default="")
    args = parser.parse_args()

    from svflash.render.observe import VisibilityOptions, observe
    from svflash.synth import orbit_cameras
    from svflash.types import Capture, Flash

    torch.set_num_threads(os.cpu_count() or 1)
    vertices, faces = torus(args.vertices)
    cameras = orbit_cameras(args.photos, 0.3, args.resolution, 30.0, seed=0).to(dtype=torch.float32)
    k, r = args.photos, args.resolution
    photos = torch.rand(k, 3, r, r, dtype=torch.float32)
    capture = Capture(names=[f"v{i:03d}" for i in range(k)], photos=photos, masks=torch.ones(k, r, r, dtype=torch.bool),
                      cameras=cameras, flash=Flash(torch.tensor([[0.02, 0.0, 0.0]]).expand(k, 3).clone(),
                                                   torch.ones(k, 3)), train=torch.ones(k, dtype=torch.bool))
    baseline = current_rss_mb()
    render_seconds = 0.0
    from svflash.render.rasterize import Rasterizer
    original_depth = Rasterizer.depth

    def timed_depth(self, *a, **kw):
        nonlocal render_seconds
        tick = time.perf_counter()
        result = original_depth(self, *a, **kw)
        render_seconds += time.perf_counter() - tick
        return result

    Rasterizer.depth = timed_depth
    tick = time.perf_counter()
    observations = observe(capture, vertices, faces, VisibilityOptions())
    seconds = time.perf_counter() - tick
    Rasterizer.depth = original_depth
    peak = peak_rss_mb()
    result = {"photos": k, "resolution": r, "vertices": int(len(vertices)), "faces": int(len(faces)),
              "observations": len(observations), "seconds": seconds, "render_seconds": render_seconds,
              "seconds_per_photo": seconds / k, "peak_rss_mb": peak, "rss_increase_mb": peak - baseline,
              "baseline_rss_mb": baseline, "torch_threads": torch.get_num_threads(),
              "gl_platform": os.environ.get("PYOPENGL_PLATFORM"),
              "targets": {"seconds": 30.0, "peak_rss_mb": 1024.0}}
    rows = [("photos x resolution", f"{k} x {r}x{r}"), ("mesh vertices / faces", f"{len(vertices)} / {len(faces)}"),
            ("observations", f"{len(observations):,}"), ("total seconds", f"{seconds:.2f} (target < 30)"),
            ("  of which depth rendering", f"{render_seconds:.2f}"), ("peak RSS MB", f"{peak:.0f} (target < 1024)"),
            ("  increase while observing MB", f"{peak - baseline:.0f}"), ("GL platform", result["gl_platform"])]
    width = max(len(a) for a, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(result, file, indent=1)


if __name__ == "__main__":
    main()
