"""What a capture holds and what it lacks, before a reconstruction (``svflash check capture=DIR``;
the command: ``svflash.commands.check``).

Reported: the photos (files, size), which have no pose in the COLMAP model, each photo's
exposure (tags, overrides, relative exposure, flash EV), the bracket groups, the fraction of
saturated pixels per photo (inside its mask; in an EXR clipped flat, its pixels at that level),
the EXR files clipped flat (``radiometry.clip_level``) and their level, the flash-to-ambient SNR
``20 log10(||I1 - I2||_F / ||I2||_F)`` of each flash photo I1 with a no-flash photo I2 of the same
pose (``DIR/no_flash/<same stem>.*``, both exposure-normalised), the capture's warnings, and,
once a mesh exists (``mesh=FILE`` or the capture's ``mesh.ply``), the *specular coverage*:

- for every observation of a vertex, θh = the angle between the vertex normal and the half
  vector of its light and view directions; per vertex the minimum and maximum θh;
- a vertex *lacks specular samples* when its minimum θh exceeds ``threshold_deg`` (or it is
  never observed): no photo saw it near the mirror configuration, so its specular lobe is a guess;
- the camera directions that would add them: with a co-located flash, a camera far along the
  vertex normal gives θh ≈ 0, so a direction d covers the lacking vertices whose normal lies
  within ``threshold_deg`` of d; ``directions`` suggestions (unit vectors from the object's
  centre, world frame) are picked greedily, each covering the most uncovered deficit
  (unobserved vertices first), with the fraction of lacking vertices each newly covers and a
  camera position at the capture's median camera distance. (A greedy set cover rather than
  k-means of the lacking normals: when most of the sphere lacks samples, k-means splits it
  into arbitrary equal parts whose centres cover almost nothing.)

Writes ``out/coverage.ply`` (vertex colours: minimum θh, plus a ``min_theta_h_deg`` attribute)
and ``out/coverage.png`` (two views of the vertices coloured by minimum θh, with the suggested
directions). Exit status 0 when nothing is wrong, 1 when the report lists errors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from svflash.config import CommandOptions, output_path

__all__ = ["CheckOptions", "check_capture", "vertex_theta_h_range",
           "suggest_directions", "flash_snr_db", "fibonacci_sphere"]


@dataclass
class CheckOptions(CommandOptions):
    """Options of ``svflash check`` (and the common ``progress``, ``json``: the report as JSON)."""
    capture: str = "???"
    mesh: str = ""
    out: str = output_path("dir")
    threshold_deg: float = field(default=10.0, metadata={"range": (0.0, 90.0)})
    directions: int = field(default=3, metadata={"range": (1, 32)})
    no_flash: str = ""


# ------------------------------------------------------------------------------- pure pieces

def flash_snr_db(flash: np.ndarray, no_flash: np.ndarray) -> float:
    """The paper's flash-to-ambient SNR, ``20 log10(||I1 - I2||_F / ||I2||_F)`` in dB.

    Args:
        flash: ``(H, W, C)`` the flash photo I1; no_flash: ``(H, W, C)`` the same pose without flash I2.
    """
    ambient = float(np.linalg.norm(np.asarray(no_flash, np.float64)))
    signal = float(np.linalg.norm(np.asarray(flash, np.float64) - np.asarray(no_flash, np.float64)))
    if ambient == 0.0:
        return math.inf
    return 20.0 * math.log10(max(signal, 1e-300) / ambient)


def vertex_theta_h_range(vertex: np.ndarray, theta_h: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray,
                                                                                             np.ndarray]:
    """Per-vertex minimum and maximum θh and observation count (inf / -inf / 0 where unobserved).

    Args:
        vertex: ``(N,)`` vertex index of each observation; theta_h: ``(N,)`` degrees.
    Returns:
        ``(P,)`` minimum, ``(P,)`` maximum, ``(P,)`` counts.
    """
    minimum = np.full(num_vertices, np.inf)
    maximum = np.full(num_vertices, -np.inf)
    np.minimum.at(minimum, vertex, theta_h)
    np.maximum.at(maximum, vertex, theta_h)
    return minimum, maximum, np.bincount(vertex, minlength=num_vertices)


def fibonacci_sphere(count: int) -> np.ndarray:
    """``(count, 3)`` nearly uniform unit vectors (a Fibonacci lattice)."""
    index = np.arange(count) + 0.5
    z = 1.0 - 2.0 * index / count
    radius = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    angle = math.pi * (3.0 - math.sqrt(5.0)) * index
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=-1)


def suggest_directions(normals: np.ndarray, minimum: np.ndarray, threshold_deg: float, count: int,
                       centre: np.ndarray, distance: float, candidates: int = 2000,
                       max_vertices: int = 20000) -> List[dict]:
    """Viewing directions (co-located flash) that would give the lacking vertices θh ≈ 0.

    A camera far along direction d with its flash beside it sees a vertex of normal n at
    θh ≈ angle(n, d), so d *covers* the vertices whose normal is within ``threshold_deg`` of d.
    Directions are chosen greedily from ``candidates`` Fibonacci-sphere directions: each time
    the one covering the largest deficit among the still-uncovered lacking vertices, a vertex
    weighing (min θh - threshold) / 90, unobserved vertices 1 (so the unseen side comes first).

    Args:
        normals: ``(P, 3)`` unit vertex normals; minimum: ``(P,)`` min θh in degrees (inf = unobserved).
        centre: ``(3,)`` the object's centre; distance: camera distance for the suggested positions.
    Returns:
        one dict per direction in the order chosen: ``direction`` (unit, world, from the centre),
        ``camera_position``, ``covers`` (fraction of all lacking vertices it newly covers) and
        ``covers_unobserved`` (fraction of the unobserved vertices it newly covers).
    """
    lacking = minimum > threshold_deg
    if not lacking.any():
        return []
    wanted = normals[lacking]
    unobserved = ~np.isfinite(minimum[lacking])
    deficit = np.where(unobserved, 1.0, np.clip((minimum[lacking] - threshold_deg) / 90.0, 1e-3, 1.0))
    sample = np.random.default_rng(0).permutation(len(wanted))[:max_vertices]
    directions = fibonacci_sphere(candidates)
    cos_threshold = math.cos(math.radians(max(threshold_deg, 1e-6)))
    covered = np.zeros(len(wanted), bool)
    suggestions = []
    for _ in range(count):
        remaining = sample[~covered[sample]]
        if len(remaining) == 0:
            break
        reach = wanted[remaining] @ directions.T >= cos_threshold  # (L, D)
        best = directions[int(np.argmax(deficit[remaining] @ reach))]
        newly = (wanted @ best >= cos_threshold) & ~covered
        if not newly.any():
            break
        covered |= newly
        suggestions.append({
            "direction": [float(v) for v in best],
            "camera_position": [float(v) for v in centre + distance * best],
            "covers": float(newly.mean()),
            "covers_unobserved": float((newly & unobserved).sum() / max(int(unobserved.sum()), 1))})
    return suggestions


# ------------------------------------------------------------------------------- the report

def _saturated_fractions(capture) -> Dict[str, float]:
    """Per photo, the fraction of its mask's pixels with zero confidence (every sample clipped)."""
    if capture.confidence is None:
        return {name: 0.0 for name in capture.names}
    fractions = {}
    for k, name in enumerate(capture.names):
        inside = capture.masks[k]
        clipped = (capture.confidence[k] <= 0) & inside
        fractions[name] = float(clipped.sum()) / max(int(inside.sum()), 1)
    return fractions


def _possible_brackets(plan) -> Dict[str, List[str]]:
    """Groups that ``brackets: auto`` would form, when capture.yaml sets no brackets."""
    from svflash.io.radiometry import group_brackets

    if plan.options.brackets:
        return {}
    names = sorted(plan.tags)
    groups = group_brackets(names, [plan.tags[n].timestamp for n in names], [plan.tags[n].exposure_time for n in names],
                            [plan.exposures[n] for n in names], plan.options.bracket_gap_seconds)
    return {group[0]: group for group in groups if len(group) > 1}


def _snr_pairs(plan, capture, no_flash_dir: Path) -> List[dict]:
    """SNR of every flash photo that has a no-flash photo of the same stem in ``no_flash_dir``."""
    from svflash.io.capture import _read_file, is_photo_file
    from svflash.io.exif import read_tags, relative_exposures

    if not no_flash_dir.is_dir():
        return []
    pairs = []
    index = {Path(name).stem: k for k, name in enumerate(capture.names)}
    for path in sorted(p for p in no_flash_dir.iterdir() if is_photo_file(p)):
        k = index.get(path.stem)
        if k is None:
            pairs.append({"no_flash": path.name, "error": f"no photo named {path.stem}.* in images/ to pair with"})
            continue
        image, _ = _read_file(path, plan.options, None)
        if plan.options.exposures:
            exposure = float(plan.options.exposures.get(path.name, 1.0))
        else:
            exposure = float(relative_exposures([path.name], [read_tags(path)], plan.options.exposure_factors,
                                                plan.options_path)[0][0])
        flash = capture.photos[k].permute(1, 2, 0).double().numpy()
        if image.shape != flash.shape:
            pairs.append({"no_flash": path.name, "photo": capture.names[k],
                          "error": f"size {image.shape[1]}x{image.shape[0]} differs from the flash photo's"})
            continue
        mask = capture.masks[k].numpy()[..., None]
        pairs.append({"no_flash": path.name, "photo": capture.names[k],
                      "snr_db": _finite(flash_snr_db(flash * mask, image / exposure * mask))})
    return pairs


def _coverage(capture, mesh: dict, threshold_deg: float, count: int) -> dict:
    """Observe the mesh in every photo and measure the θh range per vertex (see the module docstring)."""
    import torch

    from svflash.brdf import half_vector_angles
    from svflash.geometry.mesh import safe_normalize, vertex_normals
    from svflash.render.observe import observe

    vertices = torch.as_tensor(mesh["vertices"], dtype=capture.dtype)
    faces = torch.as_tensor(mesh["faces"], dtype=torch.long)
    observations = observe(capture, vertices, faces, progress=True)
    normals = mesh.get("normals")
    normals = vertex_normals(vertices, faces).double() if normals is None else \
        safe_normalize(torch.as_tensor(normals, dtype=torch.float64))
    theta_h = np.degrees(half_vector_angles(observations.light.double(), observations.view.double(),
                                            normals[observations.vertex]).theta_h.numpy())
    vertex, normals = observations.vertex.numpy(), normals.numpy()
    minimum, maximum, counts = vertex_theta_h_range(vertex, theta_h, len(normals))
    lacking = minimum > threshold_deg
    centre = 0.5 * (mesh["vertices"].min(0) + mesh["vertices"].max(0))
    distance = float(np.median(np.linalg.norm(capture.cameras.centres.double().numpy() - centre, axis=1)))
    return {"vertices": len(normals), "observations": int(len(vertex)), "unobserved": int((counts == 0).sum()),
            "threshold_deg": threshold_deg, "lacking_fraction": float(lacking.mean()),
            "min_theta_h_deg": minimum, "max_theta_h_deg": maximum, "lacking": lacking, "normals": normals,
            "median_min_theta_h_deg": float(np.median(minimum[np.isfinite(minimum)])) if np.isfinite(minimum).any()
            else None,
            "suggested_directions": suggest_directions(normals, minimum, threshold_deg, count, centre, distance)}


def _theta_colours(minimum: np.ndarray, top: float = 45.0) -> np.ndarray:
    """``(P, 4)`` uint8 RGBA: reversed viridis of min θh / ``top`` (yellow = a near-mirror sample,
    dark blue = none within ``top`` degrees), unobserved vertices grey."""
    from matplotlib import colormaps

    values = np.clip(np.where(np.isfinite(minimum), minimum, top) / top, 0, 1)
    colours = (colormaps["viridis_r"](values) * 255).round().astype(np.uint8)
    colours[~np.isfinite(minimum)] = (128, 128, 128, 255)
    return colours


def write_coverage_ply(path: Path, mesh: dict, minimum: np.ndarray, maximum: np.ndarray) -> None:
    """A PLY with vertex colours by minimum θh and the ``min_theta_h_deg`` / ``max_theta_h_deg``
    attributes (-1 where unobserved)."""
    import trimesh

    shape = trimesh.Trimesh(mesh["vertices"], mesh["faces"], process=False, vertex_colors=_theta_colours(minimum))
    for name, values in (("min_theta_h_deg", minimum), ("max_theta_h_deg", maximum)):
        shape.vertex_attributes[name] = np.where(np.isfinite(values), values, -1.0).astype(np.float32)
    from svflash.io.outputs import atomic_path

    with atomic_path(path) as temporary:
        shape.export(str(temporary))


def write_coverage_png(path: Path, mesh: dict, coverage: dict, top: float = 45.0) -> None:
    """Two opposite views of the vertices coloured by minimum θh, with the suggested directions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = mesh["vertices"]
    minimum = coverage["min_theta_h_deg"]
    centre = 0.5 * (points.min(0) + points.max(0))
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    figure = plt.figure(figsize=(10, 5))
    for column, azimuth in enumerate((30, 210)):
        axes = figure.add_subplot(1, 2, column + 1, projection="3d")
        seen = np.isfinite(minimum)
        scatter = axes.scatter(*points[seen].T, c=minimum[seen], cmap="viridis_r", vmin=0, vmax=top, s=4)
        axes.scatter(*points[~seen].T, color="0.6", s=4, label="unobserved")
        for suggestion in coverage["suggested_directions"]:
            tip = centre + 1.6 * radius * np.array(suggestion["direction"])
            axes.plot(*np.stack([centre, tip]).T, color="red", linewidth=2)
            axes.text(*tip, f"{suggestion['covers']:.0%}", color="red")
        axes.view_init(elev=20, azim=azimuth)
        axes.set_title(f"azimuth {azimuth}°")
        for axis, middle in zip("xyz", centre):
            getattr(axes, f"set_{axis}lim")(middle - 1.7 * radius, middle + 1.7 * radius)
        axes.set_box_aspect((1, 1, 1))
    figure.colorbar(scatter, ax=figure.axes, shrink=0.6, label="min θh (degrees)")
    figure.suptitle(f"specular coverage: {coverage['lacking_fraction']:.0%} of vertices have no sample with "
                    f"θh ≤ {coverage['threshold_deg']:g}° (grey: never observed)\nred: suggested camera directions "
                    "(fraction of the lacking vertices each would cover)")
    from svflash.io.outputs import atomic_path

    try:
        with atomic_path(path) as temporary:
            figure.savefig(temporary, dpi=100)
    finally:
        plt.close(figure)


def check_capture(options: CheckOptions) -> tuple[dict, Optional[dict]]:
    """The report (JSON-ready) of ``svflash check``, and the per-vertex coverage arrays
    (``min_theta_h_deg``, ``max_theta_h_deg``, ``lacking``, ``normals``; None without a mesh);
    writes the coverage files when a mesh exists."""
    import torch

    from svflash.errors import UserError
    from svflash.geometry.auto_masks import suspicious_masks
    from svflash.io.capture import CaptureError, load_capture, plan_capture
    from svflash.io.colmap import ColmapError, find_model_dir, read_model
    from svflash.io.outputs import check_output_path
    from svflash.io.result import load_mesh

    root = Path(options.capture)
    if not root.is_dir():
        raise CaptureError(f"capture={root}: no such directory")
    if options.mesh and not Path(options.mesh).is_file():
        raise CaptureError(f"mesh={options.mesh}: no such file; give a mesh (.ply/.obj), e.g. a run's OUTPUT/mesh.ply")
    mesh_path = Path(options.mesh) if options.mesh else root / "mesh.ply"
    out = Path(options.out) if options.out else root / "check"
    if mesh_path.is_file() and not options.out:
        problem = check_output_path(out, "dir", "out")
        if problem:
            raise CaptureError(f"{problem} (the default out= of `svflash check` is inside the capture: pass out=DIR "
                               "for the coverage maps)")
    report: dict = {"capture": str(root), "errors": [], "warnings": []}
    plan = plan_capture(root, report["errors"])  # what cannot be planned is listed, the rest still checked
    report["files"] = sum(len(files) for files in plan.groups.values())
    report["photos"] = len(plan.groups)
    report["brackets"] = {name: [f.name for f in files] for name, files in plan.groups.items() if len(files) > 1}
    report["possible_brackets"] = _possible_brackets(plan)
    if report["possible_brackets"]:
        report["warnings"].append(f"{len(report['possible_brackets'])} groups of photos look like exposure brackets "
                                  "(consecutive names, timestamps together, different exposures) but are loaded as "
                                  "separate photos; set `brackets: auto` in capture.yaml to merge them")
    report["exposures"] = {name: {"relative_exposure": plan.exposures[name], "flash_gain": plan.flash_gain[name],
                                  **plan.tags[name].as_dict()} for name in plan.exposures}
    planned = not report["errors"]
    unregistered, posed = [], False
    try:
        model_dir = find_model_dir(root)
        if model_dir is None:
            report["errors"].append(f"{root}: no COLMAP model in sparse/0")
        else:
            poses = read_model(model_dir)
            unregistered = [name for name, files in plan.groups.items() if not any(f.name in poses for f in files)]
            posed = bool(plan.groups) and not unregistered
    except ColmapError as error:
        report["errors"].append(str(error))
    report["unregistered"] = unregistered
    if unregistered:
        report["errors"].append(f"{len(unregistered)} photos have no pose: {', '.join(unregistered[:10])}")
    capture, coverage = None, None
    if posed:
        try:
            capture = load_capture(root, dtype=torch.float64, progress=True, plan=plan)
        except UserError as error:
            report["errors"].append(str(error))
    report["warnings"] += plan.notes
    if not (root / "masks").exists() and not any((root / name).is_file() for name in ("mesh.ply", "mesh.obj")):
        report["warnings"].append(f"{root / 'masks'}: none; `svflash run` (init=auto) will make them from the "
                                  f"flash-lit photos into OUTPUT/masks, or run `svflash masks capture={root}` to "
                                  "make and look at them first")
    try:
        # masks that look wrong (as svflash masks flags them); where load_capture ran, it has reported the
        # missing, unreadable and empty ones (as errors or warnings)
        report["warnings"] += suspicious_masks(root, plan=plan, loaded=posed)
    except UserError as error:
        report["errors"].append(str(error))
    if capture is not None:
        report["size"] = [capture.cameras.width, capture.cameras.height]
        report["saturated_fraction"] = _saturated_fractions(capture)
        report["clipped_exr"] = dict(sorted(plan.clipped.items()))  # file -> level it is flat at: saturated there
        no_flash_dir = Path(options.no_flash) if options.no_flash else root / "no_flash"
        report["flash_snr"] = _snr_pairs(plan, capture, no_flash_dir)
        if mesh_path.is_file() and not planned:
            report["warnings"].append("specular coverage not measured: fix the errors above first")
        elif mesh_path.is_file():
            try:
                mesh = load_mesh(mesh_path)
            except UserError as error:
                report["errors"].append(str(error))
                return report, None
            coverage = _coverage(capture, mesh, options.threshold_deg, options.directions)
            write_coverage_ply(out / "coverage.ply", mesh, coverage["min_theta_h_deg"], coverage["max_theta_h_deg"])
            write_coverage_png(out / "coverage.png", mesh, coverage)
            report["coverage"] = {key: value for key, value in coverage.items()
                                  if key not in ("min_theta_h_deg", "max_theta_h_deg", "lacking", "normals")}
            report["coverage"].update(mesh=str(mesh_path), ply=str(out / "coverage.ply"), png=str(out / "coverage.png"))
    return report, coverage


def _finite(value: float) -> Optional[float]:
    return value if math.isfinite(value) else None

