"""Geometry refinement from the visual hull on a Mitsuba 3 capture with fine relief.

    python benchmarks/geometry.py [--photos 72] [--test-photos 8] [--resolution 512]
        [--relief 0.0005] [--mesh sphere|bumpy_sphere|...] [--seed 0] [--iterations 6] [--plugins poisson,nehab] [--spp 64]
        [--variant scalar_rgb|llvm_ad_rgb] [--poses true,sfm,sfm_calibrated] [--stop rule,none] [--silhouettes false] [--sfm-label-cells 12000] [--sfm-materials 6]
        [--json FILE] [--keep DIR]

A ~10 cm sphere (``--mesh``) with bumps and ridges of ``--relief`` metres (0.5 mm) and three
rough-plastic materials is rendered by Mitsuba 3 (benchmarks/mitsuba_capture.py: an independent renderer)
from ``--photos`` flash views plus ``--test-photos`` held-out views. For each geometry plugin,
``svflash run`` starts from the visual hull of the masks (``init=visual_hull``) and alternates
observe -> brdf -> weights -> normals -> geometry until the test RMSE rises or
``--iterations``. Reported per plugin: mean and max distance between the true surface and
the initial / final mesh (symmetric: both directions' vertex-to-surface distances, pymeshlab),
``distance_ratio`` = final / initial mean distance, held-out PSNR of the final result on the
extra views (rendered by svflash, inside the masks, peak = 99th percentile of the photos),
iterations until the stop, seconds per stage and in total.
Targets: distance_ratio <= 0.5; held-out PSNR >= 30 dB; a whole run <= 10 minutes.

``--stop rule`` is METHOD.md's loop (stop when the held-out RMSE rises, keep the best
iteration); ``--stop none`` runs all ``--iterations`` and keeps the last
(``pipeline.stop_when_test_rises=false pipeline.keep=last``), reported as ``"<plugin>_all"``.
On this capture the held-out RMSE is dominated by the model mismatch against Mitsuba's
roughplastic and the rule stops after one to three iterations; with nehab's default
``position_weight`` (0.03) that is also near the best geometry (seed 0: ratio 0.49 at the
rule's iteration 1, 0.56 after all 6, where small errors accumulate).

``--mesh bumpy_sphere --seed 1`` gives a second, different capture (large bumps whose hollows
the hull bridges, plus the relief) for checking that a setting is not tuned to the first.

``--poses sfm`` repeats each plugin with poses from structure from motion instead of the true
ones: SIFT needs texture, which the few large material regions of the first capture lack
(SfM registers none of them), so a second capture of the same shape is rendered with a
patchwork of ``--sfm-materials`` materials in ``--sfm-label-cells`` Voronoi cells (with 3
materials in 4000 cells SfM registered only 3 of the 72 photos; with 6 in 12000, all 72), its
``sparse/`` left out,
and ``svflash run init=colmap init.camera_distance=0.35`` (the rig's camera distance, as a
user would measure it, fixing SfM's scale) poses it. To compare with the truth, the SfM frame
is mapped onto the true one by the similarity of the camera centres (Umeyama; its residual
is reported), applied to the initial and final meshes; the held-out views are rendered from
the aligned result. Reported under ``"<plugin>_sfm"`` in the JSON. ``--poses sfm_calibrated``
runs the same SfM with the true intrinsics given and fixed (``init.camera_params=[fx,fy,cx,cy]
init.refine_intrinsics=false``, what a user with ``svflash calibrate`` intrinsics does),
reported as ``"<plugin>_sfm_calibrated"``: it separates the focal/depth ambiguity from the
rest of the pose error.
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

from typing import Optional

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


def camera_centres(model_dir: Path) -> dict:
    from svflash.io.colmap import read_model

    return {name: pose.centre for name, pose in read_model(model_dir).items()}


def sfm_alignment(sfm_model: Path, true_model: Path) -> dict:
    """The similarity taking SfM's frame onto the true one, from the shared photos' camera centres."""
    from svflash.geometry.sfm import similarity_transform

    recovered, truth = camera_centres(sfm_model), camera_centres(true_model)
    names = sorted(set(recovered) & set(truth))
    source = np.stack([recovered[n] for n in names])
    target = np.stack([truth[n] for n in names])
    scale, rotation, shift = similarity_transform(source, target)
    residual = np.linalg.norm(scale * source @ rotation.T + shift - target, axis=1)
    return {"scale": scale, "rotation": rotation, "translation": shift, "photos": len(names),
            "centre_rms_m": float(np.sqrt((residual ** 2).mean())), "centre_max_m": float(residual.max())}


def apply_similarity(points: np.ndarray, alignment: dict) -> np.ndarray:
    """``(N, 3)`` points mapped by ``sfm_alignment``'s similarity."""
    return alignment["scale"] * np.asarray(points) @ alignment["rotation"].T + alignment["translation"]


def aligned_mesh(mesh: dict, alignment: Optional[dict]) -> dict:
    return mesh if alignment is None else {**mesh, "vertices": apply_similarity(mesh["vertices"], alignment)}


def align_result(result: Path, alignment: dict, out: Path) -> Path:
    """A copy of a result directory with its mesh and normals mapped into the true frame."""
    import torch

    from svflash.io.result import load_result, save_result

    state, _ = load_result(result, dtype=torch.float64)
    vertices = torch.as_tensor(apply_similarity(state.vertices.numpy(), alignment))
    normals = None if state.normals is None else state.normals @ torch.as_tensor(alignment["rotation"]).T
    save_result(out, state.replace(vertices=vertices, normals=normals, observations=None))
    return out


def true_intrinsics(model_dir: Path) -> list:
    """``[fx, fy, cx, cy]`` of the first camera of a PINHOLE COLMAP model (what a calibrated user knows)."""
    import pycolmap

    camera = next(iter(pycolmap.Reconstruction(str(model_dir)).cameras.values()))
    return [float(value) for value in camera.params[:4]]


def run_plugin(plugin: str, capture: Path, output: Path, iterations: int, sfm: bool = False,
               camera_distance: float = 0.35, stop_rule: bool = True,
               silhouettes: str = "false", intrinsics: Optional[list] = None) -> tuple[dict, Optional[dict]]:
    """One ``svflash run`` scored against the truth; returns the row and the SfM alignment (or None).
    ``intrinsics`` (SfM only): known ``[fx, fy, cx, cy]``, kept fixed in bundle adjustment."""
    from svflash.api import run
    from svflash.io.result import load_mesh

    init = ["init=colmap", f"init.camera_distance={camera_distance}"] if sfm else ["init=visual_hull"]
    if sfm and intrinsics is not None:
        init += [f"init.camera_params=[{','.join(repr(v) for v in intrinsics)}]", "init.refine_intrinsics=false"]
    tick = time.perf_counter()
    stop = [] if stop_rule else ["pipeline.stop_when_test_rises=false", "pipeline.keep=last"]
    metrics = run(capture, output, [*init, f"geometry={plugin}", f"pipeline.max_iterations={iterations}",
                                    "progress=false", f"geometry.silhouettes={silhouettes}", *stop])
    seconds = time.perf_counter() - tick
    truth = load_mesh(capture / "ground_truth" / "mesh.ply")
    alignment = sfm_alignment(output / "sfm" / "capture" / "sparse" / "0", capture / "true_sparse") if sfm else None
    initial = symmetric_distance(aligned_mesh(load_mesh(output / "init_mesh.ply"), alignment), truth)
    final = symmetric_distance(aligned_mesh(load_mesh(output / "mesh.ply"), alignment), truth)
    stages = {}
    for record in metrics["iterations"]:
        for kind, value in record["seconds"].items():
            stages[kind] = stages.get(kind, 0.0) + value
    return {"plugin": plugin, "initial_mean_distance": initial["mean"], "initial_max_distance": initial["max"],
            "final_mean_distance": final["mean"], "final_max_distance": final["max"],
            "distance_ratio": final["mean"] / initial["mean"], "iterations": len(metrics["iterations"]),
            "best_iteration": metrics["best_iteration"], "stopped": metrics["stopped"], "seconds": seconds,
            "init_seconds": metrics["init"]["seconds"], "stage_seconds": stages,
            "test_psnr_per_iteration": [r.get("test_psnr_db") for r in metrics["iterations"]],
            **({"sfm_registered": metrics["init"].get("sfm_registered"),
                "sfm_unregistered": metrics["init"].get("sfm_unregistered"),
                "sfm_alignment": {k: alignment[k] for k in ("scale", "photos", "centre_rms_m", "centre_max_m")}}
               if sfm else {})}, alignment


def sfm_capture(root: Path, args) -> Path:
    """A textured capture of the same shape without its COLMAP model (poses left to SfM);
    the true model is kept aside as ``true_sparse`` for the comparison only."""
    from mitsuba_capture import render_capture

    textured = root / "capture_textured"
    if not (textured / "sparse").is_dir():
        render_capture(textured, mesh=args.mesh, seed=args.seed, photos=args.photos, resolution=args.resolution, spp=args.spp,
                       relief=args.relief, variant=args.variant, test_photos=args.test_photos, progress=True,
                       label_cells=args.sfm_label_cells, materials=args.sfm_materials)
    capture = root / "capture_sfm"
    if not capture.is_dir():
        capture.mkdir()
        for name in ("images", "masks", "flash.yaml", "capture.yaml", "ground_truth", "test_views"):
            if (textured / name).exists():
                (capture / name).symlink_to((textured / name).resolve())
        (capture / "true_sparse").symlink_to((textured / "sparse" / "0").resolve())
    return capture


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=72)
    parser.add_argument("--test-photos", type=int, default=8)
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--relief", type=float, default=0.0005)
    parser.add_argument("--mesh", default="sphere", help="the shape under the relief: sphere, bumpy_sphere, torus, "
                                                         "twisted_box or a mesh file")
    parser.add_argument("--seed", type=int, default=0, help="relief, materials and cameras")
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--plugins", default="poisson,nehab")
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--variant", default="scalar_rgb")
    parser.add_argument("--poses", default="true,sfm", help="comma-separated: true, sfm (SfM estimates the "
                        "intrinsics), sfm_calibrated (SfM with the true intrinsics fixed, as after svflash calibrate)")
    parser.add_argument("--stop", default="rule,none", help="rule (METHOD.md's stop), none (all iterations) or both")
    parser.add_argument("--silhouettes", default="false", choices=("true", "false"),
                        help="geometry.silhouettes: the uniform silhouette offset after each geometry step")
    parser.add_argument("--sfm-label-cells", type=int, default=12000)
    parser.add_argument("--sfm-materials", type=int, default=6)
    parser.add_argument("--json", default="")
    parser.add_argument("--keep", default="")
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))
    from mitsuba_capture import render_capture

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="svflash_geometry_"))
    capture = root / "capture"
    tick = time.perf_counter()
    stamp = {"mesh": args.mesh, "seed": args.seed, "photos": args.photos, "test_photos": args.test_photos,
             "resolution": args.resolution, "relief": args.relief, "spp": args.spp}
    stamp_path = root / "capture_parameters.json"
    if not (capture / "sparse").is_dir():
        render_capture(capture, mesh=args.mesh, photos=args.photos, resolution=args.resolution, spp=args.spp,
                       relief=args.relief, variant=args.variant, test_photos=args.test_photos, progress=True,
                       seed=args.seed)
        stamp_path.write_text(json.dumps(stamp, indent=1))
    elif stamp_path.is_file() and json.loads(stamp_path.read_text()) != stamp:
        parser.error(f"--keep {root} holds a capture rendered with {stamp_path.read_text()}, not {stamp}: "
                     "use another --keep directory (or delete its capture/)")
    elif not stamp_path.is_file():
        print(f"warning: reusing {capture} without {stamp_path.name}; its render parameters are not checked",
              file=sys.stderr)
    render_seconds = time.perf_counter() - tick
    results = []
    poses = args.poses.split(",")
    rules = args.stop.split(",")
    unknown = set(poses) - {"true", "sfm", "sfm_calibrated"}
    if unknown:
        parser.error(f"--poses {args.poses}: choose from true, sfm, sfm_calibrated")
    variants = [(kind, rule) for kind in [k for k in ("true", "sfm", "sfm_calibrated") if k in poses]
                for rule in [True] * ("rule" in rules) + [False] * ("none" in rules)]
    for kind, stop_rule in variants:
        use_sfm = kind != "true"
        source = sfm_capture(root, args) if use_sfm else capture
        intrinsics = true_intrinsics(source / "true_sparse") if kind == "sfm_calibrated" else None
        for plugin in args.plugins.split(","):
            name = plugin + ("" if kind == "true" else f"_{kind}") + ("" if stop_rule else "_all")
            output = root / f"output_{name}"
            result, alignment = run_plugin(plugin, source, output, args.iterations, sfm=use_sfm,
                                           stop_rule=stop_rule, silhouettes=args.silhouettes, intrinsics=intrinsics)
            result["poses"] = kind
            result["name"] = name
            scored = output if alignment is None else align_result(output, alignment, root / f"aligned_{name}")
            result["held_out_psnr_db"] = held_out_psnr(scored, source / "test_views", scored) \
                if (source / "test_views").is_dir() else None
            results.append(result)
    print(f"capture: {args.mesh} (seed {args.seed}), {args.photos} photos {args.resolution}x{args.resolution}, "
          f"relief {args.relief * 1000:.2f} mm, "
          f"rendered in {render_seconds:.0f} s")
    print(f"{'run':<22} {'init mean/max (mm)':>20} {'final mean/max (mm)':>20} {'ratio':>6} {'PSNR':>7} "
          f"{'iters':>5} {'seconds':>8}")
    for r in results:
        print(f"{r['name']:<22} {r['initial_mean_distance'] * 1e3:>9.4f}/{r['initial_max_distance'] * 1e3:<9.3f} "
              f"{r['final_mean_distance'] * 1e3:>9.4f}/{r['final_max_distance'] * 1e3:<9.3f} {r['distance_ratio']:>6.3f} "
              f"{(r['held_out_psnr_db'] or float('nan')):>7.2f} {r['iterations']:>5} {r['seconds']:>8.0f}")
        print("             seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in r["stage_seconds"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps({
            "capture": {"mesh": args.mesh, "seed": args.seed, "photos": args.photos, "test_photos": args.test_photos,
                        "resolution": args.resolution,
                        "relief_m": args.relief, "render_seconds": render_seconds},
            **{r["name"]: r for r in results}}, indent=1))
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
