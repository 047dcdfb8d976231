"""Geometry refinement on Mitsuba 3 captures: concave shapes, and the convex relief sphere.

    python benchmarks/geometry.py [--mesh bunny|spot|nefertiti|sphere|legacy_sphere] [--seed 0]
        [--inits visual_hull,mvs] [--plugins poisson,nehab] [--iterations 6] [--true-mesh true]
        [--photos 72] [--test-photos 8] [--light-photos 8] [--resolution 512] [--spp 64]
        [--relief 0.0005] [--variant llvm_ad_rgb|scalar_rgb] [--poses true,sfm,sfm_calibrated]
        [--stop rule,none] [--silhouettes false] [--override KEY=VALUE ...] [--json FILE] [--keep DIR]

``--mesh bunny|spot|nefertiti|sphere`` renders ``benchmarks/scenes.py``'s ``concave`` scene on
that shape (``--seed`` draws its materials, relief and cameras): a rough copper (coloured
Fresnel), a glossy plastic (GGX alpha 0.08) and a textured rough plastic, softly blended,
with ``--relief`` (0.5 mm) bumps; 72 train photos, 8 held-out views with their flash and 8
views under a point light 15 cm from the camera. ``--mesh legacy_sphere`` is the earlier
convex benchmark (benchmarks/mitsuba_capture.py: a 10 cm sphere, three rough plastics,
0.5 mm relief; the visual hull is already within 0.045 mm of it).

For each ``--inits`` start (``visual_hull``, or ``mvs``: stereo guided by the hull) and each
geometry plugin (``--plugins``; ``nehab+photometric`` is ``geometry=nehab
geometry.photometric=true``, ``nehab+no_photometric`` sets it false), ``svflash run`` alternates
observe -> brdf -> weights -> normals -> geometry
until the test RMSE rises or ``--iterations``. ``--true-mesh true`` adds the same stages from
the true mesh with the geometry fixed (``init=mesh geometry=none``), the reflectance's own
limit. Reported per run (JSON key ``<init>_<plugin>``):

- ``initial_mean_distance``, ``final_mean_distance`` (symmetric mean of both directions'
  vertex-to-surface distances to the true mesh, pymeshlab) and ``distance_ratio`` = final /
  the visual hull's mean distance (``hull_mean_distance``, the same for every run);
- ``held_out_psnr_db`` (linear, peak = the photos' 99th percentile) and
  ``test_display_psnr_db`` (clip to [0, 1], gamma 1/2.2) on the held-out views,
  ``light_display_psnr_db`` / ``light_linear_psnr_db`` under the unseen light (shadows cast
  by the reconstruction), ``true_mesh_psnr_db`` (the true-mesh run's display PSNR) and
  ``geometry_gap_db`` (it minus this run's);
- iterations until the stop, seconds per stage and in total.
Targets (issue 12): distance_ratio <= 0.5 and geometry gap <= 1.5 dB on concave shapes; a
whole run <= 10 minutes (72 photos of 512x512, 2 CPU cores).

``--stop rule`` is METHOD.md's loop (stop when the held-out RMSE rises, keep the best
iteration); ``--stop none`` runs all ``--iterations`` and keeps the last, reported as
``"<init>_<plugin>_all"``.

``--poses sfm`` repeats each run with poses from structure from motion
(``svflash run init=colmap init.camera_distance=0.35``) on the same photos without their
COLMAP model (the legacy sphere is rendered again as a patchwork of ``--sfm-materials``
materials in ``--sfm-label-cells`` Voronoi cells, which SIFT can match); the SfM frame is
mapped onto the true one by the similarity of the camera centres (Umeyama; its residual is
reported) for the distances and the held-out renders. ``--poses sfm_calibrated`` gives SfM
the true intrinsics, fixed (``init.camera_params=[fx,fy,cx,cy] init.refine_intrinsics=false``).
"""
from __future__ import annotations

import argparse
import json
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


def view_scores(result: Path, capture: Path, renders: Optional[Path] = None) -> dict:
    """Display and linear PSNR of a result on the capture's held-out and unseen-light views."""
    import torch
    from scoring import score_views

    from svflash.io.result import load_result

    state, _ = load_result(result, dtype=torch.float64)
    row = {}
    for label, views in (("test", capture / "test_views"), ("light", capture / "light_views")):
        if views.is_dir():
            scores = score_views(state, views, None if renders is None else renders / label)
            row.update({f"{label}_{key}": value for key, value in scores.items() if key not in ("views", "pixels")})
    if "test_linear_psnr_db" in row:
        row["held_out_psnr_db"] = row["test_linear_psnr_db"]
    return row


def camera_centres(model_dir: Path) -> dict:
    """``{photo name: (3,) camera centre}`` of a COLMAP model (``CameraPose.centre``, i.e.
    ``svflash.types.camera_centres`` of its pose)."""
    from svflash.io.colmap import read_model

    return {name: pose.centre for name, pose in read_model(model_dir).items()}


def sfm_alignment(sfm_model: Path, true_model: Path) -> dict:
    """The similarity taking SfM's frame onto the true one, from the shared photos' camera centres."""
    from svflash.geometry.similarity import similarity_transform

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


def run_plugin(plugin: str, capture: Path, output: Path, iterations: int, init: str = "visual_hull",
               sfm: bool = False, camera_distance: float = 0.35, stop_rule: bool = True,
               silhouettes: str = "false", intrinsics: Optional[list] = None,
               overrides: Optional[list] = None) -> tuple[dict, Optional[dict]]:
    """One ``svflash run`` scored against the truth; returns the row and the SfM alignment (or None).
    ``init``: visual_hull, mvs, or mesh (the true mesh, with ``plugin`` none). ``intrinsics``
    (SfM only): known ``[fx, fy, cx, cy]``, kept fixed in bundle adjustment."""
    from svflash.api import run
    from svflash.io.result import load_mesh

    if sfm:
        arguments = ["init=colmap", f"init.camera_distance={camera_distance}"]
        if intrinsics is not None:
            arguments += [f"init.camera_params=[{','.join(repr(v) for v in intrinsics)}]",
                          "init.refine_intrinsics=false"]
    elif init == "mesh":
        from reflectance_scenes import true_mesh

        arguments = ["init=mesh", f"init.path={true_mesh(capture)}"]
    else:
        arguments = [f"init={init}"]
    tick = time.perf_counter()
    stop = [] if stop_rule else ["pipeline.stop_when_test_rises=false", "pipeline.keep=last"]
    name, *switches = plugin.split("+")  # "nehab+photometric": geometry.photometric=true; "+no_photometric": false
    geometry = [f"geometry={name}"] + ([f"geometry.silhouettes={silhouettes}"] if name != "none" else []) + \
        [f"geometry.{switch[3:]}=false" if switch.startswith("no_") else f"geometry.{switch}=true"
         for switch in switches]
    metrics = run(capture, output, [*arguments, *geometry, f"pipeline.max_iterations={iterations}",
                                    "progress=false", *stop, *(overrides or [])])
    seconds = time.perf_counter() - tick
    truth = load_mesh(capture / "ground_truth" / "mesh.ply")
    alignment = sfm_alignment(output / "sfm" / "capture" / "sparse" / "0", capture / "true_sparse") if sfm else None
    initial = symmetric_distance(aligned_mesh(load_mesh(output / "init_mesh.ply"), alignment), truth)
    final = symmetric_distance(aligned_mesh(load_mesh(output / "mesh.ply"), alignment), truth)
    stages = {"init": metrics["init"]["seconds"]}
    for record in metrics["iterations"]:
        for kind, value in record["seconds"].items():
            stages[kind] = stages.get(kind, 0.0) + value
    return {"init": init if not sfm else "colmap", "plugin": plugin, "initial_mean_distance": initial["mean"],
            "initial_max_distance": initial["max"], "final_mean_distance": final["mean"],
            "final_max_distance": final["max"], "iterations": len(metrics["iterations"]),
            "best_iteration": metrics["best_iteration"], "stopped": metrics["stopped"], "seconds": seconds,
            "init_seconds": metrics["init"]["seconds"], "stage_seconds": stages,
            "init_info": {k: v for k, v in metrics["init"].items() if isinstance(v, (int, float, str))},
            "test_psnr_per_iteration": [r.get("test_psnr_db") for r in metrics["iterations"]],
            **({"sfm_registered": metrics["init"].get("sfm_registered"),
                "sfm_unregistered": metrics["init"].get("sfm_unregistered"),
                "sfm_alignment": {k: alignment[k] for k in ("scale", "photos", "centre_rms_m", "centre_max_m")}}
               if sfm else {})}, alignment


def render_legacy(capture: Path, args, label_cells: int = 0, materials: int = 3) -> None:
    """The earlier convex benchmark's capture (mitsuba_capture: sphere, rough plastics, relief)."""
    from mitsuba_capture import render_capture

    render_capture(capture, mesh="sphere", photos=args.photos, resolution=args.resolution, spp=args.spp,
                   relief=args.relief, variant=args.variant, test_photos=args.test_photos, progress=True,
                   seed=args.seed, label_cells=label_cells, materials=materials)
    (capture / "mesh.ply").unlink(missing_ok=True)   # a user's capture has no mesh: init=auto must not find one


def render_capture_for(capture: Path, args) -> None:
    """Render ``--mesh``'s capture into ``capture``."""
    if args.mesh == "legacy_sphere":
        render_legacy(capture, args)
        return
    from scenes import render_scene, scene_spec

    spec = scene_spec("concave", shape=args.mesh, seed=args.seed)
    spec["relief"] = args.relief
    render_scene(capture, spec, photos=args.photos, test_photos=args.test_photos, light_photos=args.light_photos,
                 resolution=args.resolution, spp=args.spp, variant=args.variant)


def sfm_capture(root: Path, args) -> Path:
    """The capture without its COLMAP model (poses left to SfM); the true model is kept aside
    as ``true_sparse`` for the comparison only. The legacy sphere is re-rendered as a textured
    patchwork first (its few large material regions give SIFT nothing to match)."""
    source = root / "capture"
    if args.mesh == "legacy_sphere":
        source = root / "capture_textured"
        if not (source / "sparse").is_dir():
            render_legacy(source, args, args.sfm_label_cells, args.sfm_materials)
    capture = root / "capture_sfm"
    if not capture.is_dir():
        capture.mkdir()
        for name in ("images", "masks", "flash.yaml", "capture.yaml", "ground_truth", "test_views", "light_views"):
            if (source / name).exists():
                (capture / name).symlink_to((source / name).resolve())
        (capture / "true_sparse").symlink_to((source / "sparse" / "0").resolve())
    return capture


def print_table(results: list, args, render_seconds: float) -> None:
    print(f"capture: {args.mesh} (seed {args.seed}), {args.photos} photos {args.resolution}x{args.resolution}, "
          f"relief {args.relief * 1000:.2f} mm, rendered in {render_seconds:.0f} s")
    print(f"{'run':<26} {'init mean/max (mm)':>20} {'final mean/max (mm)':>20} {'ratio':>6} {'test dB':>8} "
          f"{'(lin)':>6} {'light dB':>8} {'gap dB':>7} {'iters':>5} {'seconds':>8}")
    for r in results:
        print(f"{r['name']:<26} {r['initial_mean_distance'] * 1e3:>9.4f}/{r['initial_max_distance'] * 1e3:<9.3f} "
              f"{r['final_mean_distance'] * 1e3:>9.4f}/{r['final_max_distance'] * 1e3:<9.3f} "
              f"{r['distance_ratio']:>6.3f} {r.get('test_display_psnr_db', float('nan')):>8.2f} "
              f"{r.get('held_out_psnr_db') or float('nan'):>6.2f} {r.get('light_display_psnr_db', float('nan')):>8.2f} "
              f"{r.get('geometry_gap_db', float('nan')):>7.2f} {r['iterations']:>5} {r['seconds']:>8.0f}")
        print("             seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in r["stage_seconds"].items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default="bunny", help="bunny, spot, nefertiti, sphere (the concave scene's "
                        "materials on that shape) or legacy_sphere (the earlier convex benchmark)")
    parser.add_argument("--seed", type=int, default=0, help="relief, materials and cameras")
    parser.add_argument("--photos", type=int, default=72)
    parser.add_argument("--test-photos", type=int, default=8)
    parser.add_argument("--light-photos", type=int, default=8)
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--relief", type=float, default=0.0005)
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--inits", default="visual_hull,mvs", help="comma-separated starts: visual_hull, mvs")
    parser.add_argument("--plugins", default="poisson,nehab+no_photometric,nehab",
                        help="geometry stages; PLUGIN+KEY sets geometry.KEY=true (nehab+photometric), "
                             "PLUGIN+no_KEY sets it false")
    parser.add_argument("--true-mesh", default="true", choices=("true", "false"),
                        help="also run from the true mesh with the geometry fixed (true_mesh_psnr_db)")
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--variant", default="llvm_ad_rgb")
    parser.add_argument("--poses", default="true", help="comma-separated: true, sfm (SfM estimates the "
                        "intrinsics), sfm_calibrated (SfM with the true intrinsics fixed, as after svflash calibrate)")
    parser.add_argument("--stop", default="rule", help="rule (METHOD.md's stop), none (all iterations) or both")
    parser.add_argument("--silhouettes", default="false", choices=("true", "false"),
                        help="geometry.silhouettes: the uniform silhouette offset after each geometry step")
    parser.add_argument("--sfm-label-cells", type=int, default=12000)
    parser.add_argument("--sfm-materials", type=int, default=6)
    parser.add_argument("--override", action="append", default=[], help="extra svflash run KEY=VALUE")
    parser.add_argument("--json", default="")
    parser.add_argument("--keep", default="")
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="svflash_geometry_"))
    capture = root / "capture"
    tick = time.perf_counter()
    stamp = {"mesh": args.mesh, "seed": args.seed, "photos": args.photos, "test_photos": args.test_photos,
             "light_photos": args.light_photos, "resolution": args.resolution, "relief": args.relief, "spp": args.spp}
    stamp_path = root / "capture_parameters.json"
    if not (capture / "sparse").is_dir():
        render_capture_for(capture, args)
        stamp_path.write_text(json.dumps(stamp, indent=1))
    elif stamp_path.is_file() and json.loads(stamp_path.read_text()) != stamp:
        parser.error(f"--keep {root} holds a capture rendered with {stamp_path.read_text()}, not {stamp}: "
                     "use another --keep directory (or delete its capture/)")
    elif not stamp_path.is_file():
        print(f"warning: reusing {capture} without {stamp_path.name}; its render parameters are not checked",
              file=sys.stderr)
    render_seconds = time.perf_counter() - tick
    from svflash.io.result import load_mesh

    hull = None
    results = []
    poses = args.poses.split(",")
    rules = args.stop.split(",")
    unknown = set(poses) - {"true", "sfm", "sfm_calibrated"}
    if unknown:
        parser.error(f"--poses {args.poses}: choose from true, sfm, sfm_calibrated")
    true_mesh_row = None
    if args.true_mesh == "true" and "true" in poses:
        output = root / "output_true_mesh"
        true_mesh_row, _ = run_plugin("none", capture, output, args.iterations, init="mesh",
                                      overrides=args.override)
        true_mesh_row.update(view_scores(output, capture), name="true_mesh")
    variants = [(kind, rule) for kind in [k for k in ("true", "sfm", "sfm_calibrated") if k in poses]
                for rule in [True] * ("rule" in rules) + [False] * ("none" in rules)]
    for kind, stop_rule in variants:
        use_sfm = kind != "true"
        source = sfm_capture(root, args) if use_sfm else capture
        intrinsics = true_intrinsics(source / "true_sparse") if kind == "sfm_calibrated" else None
        for init in (["colmap"] if use_sfm else args.inits.split(",")):
            for plugin in args.plugins.split(","):
                name = f"{init}_{plugin}" + ("" if kind == "true" else f"_{kind}") + ("" if stop_rule else "_all")
                output = root / f"output_{name}"
                result, alignment = run_plugin(plugin, source, output, args.iterations, init=init, sfm=use_sfm,
                                               stop_rule=stop_rule, silhouettes=args.silhouettes,
                                               intrinsics=intrinsics, overrides=args.override)
                result.update(poses=kind, name=name)
                scored = output if alignment is None else align_result(output, alignment, root / f"aligned_{name}")
                result.update(view_scores(scored, source, root / f"renders_{name}"))
                if init == "visual_hull" and not use_sfm:
                    hull = result["initial_mean_distance"]
                results.append(result)
    if hull is None:
        import torch

        from svflash.io.capture import load_capture
        from svflash.registry import get_stage

        state = get_stage("init", "visual_hull")()(load_capture(capture, dtype=torch.float64), None)
        hull = symmetric_distance({"vertices": state.vertices.numpy(), "faces": state.faces.numpy()},
                                  load_mesh(capture / "ground_truth" / "mesh.ply"))["mean"]
    for result in results:
        result["hull_mean_distance"] = hull
        result["distance_ratio"] = result["final_mean_distance"] / hull
        if true_mesh_row is not None and "test_display_psnr_db" in result:
            result["true_mesh_psnr_db"] = true_mesh_row["test_display_psnr_db"]
            result["geometry_gap_db"] = true_mesh_row["test_display_psnr_db"] - result["test_display_psnr_db"]
    if true_mesh_row is not None:
        true_mesh_row.update(hull_mean_distance=hull, distance_ratio=true_mesh_row["final_mean_distance"] / hull)
    print_table(results + ([true_mesh_row] if true_mesh_row else []), args, render_seconds)
    if args.json:
        Path(args.json).write_text(json.dumps({
            "capture": {"mesh": args.mesh, "seed": args.seed, "photos": args.photos, "test_photos": args.test_photos,
                        "light_photos": args.light_photos, "resolution": args.resolution, "relief_m": args.relief,
                        "render_seconds": render_seconds, "hull_mean_distance": hull},
            **({"true_mesh": true_mesh_row} if true_mesh_row else {}),
            **{r["name"]: r for r in results}}, indent=1, default=str))
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
