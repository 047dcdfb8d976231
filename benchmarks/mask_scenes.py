"""Flash captures in a dim room, rendered by Mitsuba 3, for ``svflash masks`` (automatic object masks).

    python benchmarks/mask_scenes.py [--group tuned|looked_at|held_out|all] [--photos 12] [--resolution 128]
        [--variant llvm_ad_rgb|scalar_rgb] [--keep DIR] [--json FILE]

or ``render_mask_scene(out, SCENES[name])`` from Python (tests/geometry/test_auto_masks.py). Each scene: an
object about 10 cm across at the origin, seen by ``svflash.synth.orbit_cameras`` at about 40 cm, lit only by
each camera's flash (a Mitsuba ``point`` light 2 cm right of the lens: 1/d^2 falloff), inside a room whose
floor, walls and ceiling (textured diffuse, ``room`` metres from the object) are lit by the same flash: dim,
never black. Writes the capture format (``images/``, ``sparse/0`` with the true poses and a sparse point
cloud, ``flash.yaml``, ``capture.yaml``) and ``ground_truth/``: ``masks/NAME.png`` (pixel-centre coverage of
the object alone), ``mesh.ply`` (the true mesh) and ``scene.json``. No ``masks/``: that is what is measured.

The sparse model is what SfM would give: points on the object and on the room's surfaces, each with a track
of the views that see it (in the frame, facing, not occluded; keypoints with 0.3 px noise).

``bad`` views append photos a user should be told about: ``away`` (the camera looks 70 degrees away from
the object: a frame without it) and ``border`` (the object half out of the frame). Their true masks are
written too (empty for ``away``).

The main program renders each scene of ``--group``, runs ``svflash masks`` on it and prints, per scene, the
mean and lowest IoU of the automatic masks against the true ones and the visual-hull ratio: the symmetric
mean surface distance to the true mesh of the hull carved from the automatic masks over that of the hull
carved from the true masks (same grid). ``tuned`` scenes were used to choose the defaults of
``svflash.geometry.auto_masks``; ``looked_at`` ones were held out, measured, then used to revise it;
``held_out`` ones were made after that revision and measured once.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
import mitsuba_capture as mc  # noqa: E402  (the benchmarks' shared Mitsuba helpers)

__all__ = ["SCENES", "GROUPS", "room_texture", "render_mask_scene", "evaluate", "hull_distance", "main"]

DISTANCE = 0.4          # camera distance, metres
FOV_DEGREES = 30.0
SIZE = 0.1              # object diameter, metres
KEYPOINT_NOISE = 0.3    # pixels
FLASH_OFFSET = (0.01, 0.0, 0.0)  # the flash 1 cm right of the lens (a phone's); a scene's "flash" overrides it

# name -> spec. shape: svflash.synth shape; textures: room texture kinds (floor, walls, ceiling cycle
# through them); room: half-size of the room around the object (m); albedo: the room's albedo range;
# object_albedo: scale of the object's diffuse colours; exposure: flash intensity factor (1: a white
# Lambertian facing the flash at the object's nearest point has radiance ~1.25); format: exr, png16 or
# png8 (sRGB); noise: Gaussian noise, a fraction of 1.0.
SCENES: Dict[str, dict] = {
    # tuned: chose the defaults of svflash.geometry.auto_masks.MaskSettings
    "bumpy_blobs": {"group": "tuned", "shape": "bumpy_sphere", "textures": ["blobs", "checker"], "room": 1.2,
                    "albedo": [0.05, 0.8], "object_albedo": 1.0, "exposure": 1.0, "format": "exr", "noise": 0.002,
                    "seed": 0},
    "box_stripes": {"group": "tuned", "shape": "twisted_box", "textures": ["stripes", "blobs"], "room": 1.0,
                    "albedo": [0.05, 0.9], "object_albedo": 0.8, "exposure": 1.0, "format": "png16", "noise": 0.003,
                    "seed": 1},
    # looked_at: held out at first, measured once, then looked into: the revision that followed (a threshold
    # kept near the object's flash-lit core instead of raised above the room; only small holes filled) was
    # chosen on them too
    "torus_tiles": {"group": "looked_at", "shape": "torus", "textures": ["tiles", "checker"], "room": 1.1,
                    "albedo": [0.05, 0.9], "object_albedo": 1.0, "exposure": 0.5, "format": "png16", "noise": 0.004,
                    "seed": 2},
    "dark_sphere_noise": {"group": "looked_at", "shape": "sphere", "textures": ["noise", "tiles"], "room": 0.9,
                          "albedo": [0.1, 0.9], "object_albedo": 0.35, "exposure": 2.0, "format": "png8",
                          "noise": 0.004, "seed": 3},
    "bumpy_stripes_bright": {"group": "looked_at", "shape": "bumpy_sphere", "textures": ["stripes", "noise"],
                             "room": 1.0, "albedo": [0.1, 0.95], "object_albedo": 0.6, "exposure": 4.0,
                             "format": "png8", "noise": 0.003, "seed": 4},
    # held_out: made after the revision, measured once
    "torus_blobs_exr": {"group": "held_out", "shape": "torus", "textures": ["blobs", "stripes"], "room": 1.3,
                        "albedo": [0.05, 0.7], "object_albedo": 0.7, "exposure": 1.5, "format": "exr",
                        "noise": 0.003, "seed": 7},
    "box_checker_dim": {"group": "held_out", "shape": "twisted_box", "textures": ["checker", "noise"], "room": 1.4,
                        "albedo": [0.05, 0.8], "object_albedo": 1.0, "exposure": 0.7, "format": "png16",
                        "noise": 0.003, "seed": 8},
    "sphere_tiles_png8": {"group": "held_out", "shape": "sphere", "textures": ["tiles", "blobs"], "room": 1.2,
                          "albedo": [0.05, 0.85], "object_albedo": 0.6, "exposure": 1.0, "format": "png8",
                          "noise": 0.003, "seed": 9},
}
GROUPS = ("tuned", "looked_at", "held_out")


# ------------------------------------------------------------------------------------------ room

def room_texture(kind: str, seed: int, albedo: Sequence[float], size: int = 256) -> np.ndarray:
    """``(size, size, 3)`` float32 albedo in ``albedo`` [low, high]: ``blobs`` (smooth colour noise),
    ``checker`` (tinted checkers), ``stripes`` (wood-like bands), ``tiles`` (random colour tiles with
    grout), ``noise`` (fine, high-frequency colour noise)."""
    from scipy.ndimage import gaussian_filter

    generator = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    tint = generator.uniform(0.5, 1.0, size=3)
    if kind == "blobs":
        values = gaussian_filter(generator.uniform(size=(size, size, 3)), (5, 5, 0))
    elif kind == "checker":
        cells = generator.integers(6, 14)
        values = (((np.floor(x * cells) + np.floor(y * cells)) % 2)[..., None] * tint)
    elif kind == "stripes":
        angle = generator.uniform(0, math.pi)
        phase = (x * math.cos(angle) + y * math.sin(angle)) * generator.uniform(8, 20)
        values = (0.5 + 0.5 * np.sin(2 * math.pi * phase + 2 * np.sin(7 * y)))[..., None] * tint
    elif kind == "tiles":
        cells = int(generator.integers(5, 10))
        colours = generator.uniform(size=(cells, cells, 3))
        values = colours[np.minimum((y * cells).astype(int), cells - 1), np.minimum((x * cells).astype(int), cells - 1)]
        grout = (np.abs((x * cells) % 1 - 0.5) > 0.45) | (np.abs((y * cells) % 1 - 0.5) > 0.45)
        values = np.where(grout[..., None], 0.9, values)
    elif kind == "noise":
        values = gaussian_filter(generator.uniform(size=(size, size, 3)), (0.7, 0.7, 0))
    else:
        raise ValueError(f"unknown room texture {kind!r}")
    values = (values - values.min()) / max(float(values.max() - values.min()), 1e-9)
    low, high = albedo
    return np.ascontiguousarray((low + (high - low) * values).astype(np.float32))


def _rectangle(centre, normal, tangent, half: Sequence[float]) -> np.ndarray:
    """Mitsuba ``rectangle`` ``to_world``: the [-1, 1]^2 square centred at ``centre``, facing ``normal``."""
    normal, tangent = np.asarray(normal, float), np.asarray(tangent, float)
    matrix = np.eye(4)
    matrix[:3, 0] = tangent * half[0]
    matrix[:3, 1] = np.cross(normal, tangent) * half[1]
    matrix[:3, 2] = normal
    matrix[:3, 3] = centre
    return matrix


def room_faces(half: float) -> List[np.ndarray]:
    """The six inward-facing faces (floor, ceiling, four walls) of a room around the object: ``half``
    metres to each wall and to the floor, ``1.25 * half`` to the ceiling; ``to_world`` matrices."""
    floor, ceiling = -half, 1.25 * half
    middle, height = 0.5 * (floor + ceiling), 0.5 * (ceiling - floor)
    return [_rectangle((0, 0, floor), (0, 0, 1), (1, 0, 0), (half, half)),
            _rectangle((0, 0, ceiling), (0, 0, -1), (1, 0, 0), (half, half)),
            _rectangle((-half, 0, middle), (1, 0, 0), (0, 1, 0), (half, height)),
            _rectangle((half, 0, middle), (-1, 0, 0), (0, -1, 0), (half, height)),
            _rectangle((0, -half, middle), (0, 1, 0), (-1, 0, 0), (half, height)),
            _rectangle((0, half, middle), (0, -1, 0), (1, 0, 0), (half, height))]


def _room_triangles(matrices: Sequence[np.ndarray]):
    corners = np.array([[-1, -1, 0, 1], [1, -1, 0, 1], [1, 1, 0, 1], [-1, 1, 0, 1]], float)
    vertices = np.concatenate([(corners @ m.T)[:, :3] for m in matrices])
    faces = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * i for i in range(len(matrices))])
    return vertices, faces


# --------------------------------------------------------------------------------------- cameras

def _bad_views(kinds: Sequence[str], seed: int, resolution: int):
    """World-to-camera poses ``(B, 4, 4)`` of the ``bad`` views: ``away`` looks 70 degrees off the object,
    ``border`` puts the object's centre near the frame's edge."""
    from svflash.synth import look_at

    generator = np.random.default_rng(seed + 11)
    poses = []
    for index, kind in enumerate(kinds):
        azimuth = generator.uniform(0, 2 * math.pi)
        centre = DISTANCE * np.array([math.cos(azimuth), math.sin(azimuth), 0.3])
        forward = -centre / np.linalg.norm(centre)
        side = np.cross(forward, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        turn = math.radians(70.0 if kind == "away" else 0.75 * FOV_DEGREES / 2)
        if kind not in ("away", "border"):
            raise ValueError(f"unknown bad view {kind!r}; use away or border")
        target = centre + (math.cos(turn) * forward + math.sin(turn) * side)
        poses.append(look_at(centre, target, np.array([0.0, 0.0, 1.0])))
    return np.array(poses).reshape(-1, 4, 4)


# ---------------------------------------------------------------------------------------- render

def _object_parts(spec: dict):
    vertices, faces, normals = mc.prepare_geometry(spec["shape"], 0.0, spec["seed"], subdivisions=4)
    labels = mc.material_labels(vertices[faces].mean(axis=1), 3, spec["seed"])
    materials = mc.random_materials(3, spec["seed"])
    for material in materials:
        material["diffuse_reflectance"] = [v * spec["object_albedo"] for v in material["diffuse_reflectance"]]
    parts = mc.split_by_label(vertices, faces, normals, labels)
    return vertices, faces, [(*parts[label], mc.roughplastic_bsdf(materials[label])) for label in sorted(parts)]


def _visible_tracks(points: np.ndarray, normals: np.ndarray, intrinsics: np.ndarray, poses: np.ndarray,
                    width: int, height: int, blockers) -> List[List[tuple]]:
    """Per point, ``(view, x, y)`` of the views that see it: in the frame, facing the camera, not occluded by
    ``blockers`` (a trimesh); ``x, y`` the pixel position (centres at +0.5)."""
    from svflash.types import camera_centres

    intersector = blockers.ray
    tracks: List[List[tuple]] = [[] for _ in range(len(points))]
    for view in range(len(poses)):
        camera = points @ poses[view][:3, :3].T + poses[view][:3, 3]
        pixels = camera @ intrinsics[view].T
        pixels = pixels[:, :2] / np.maximum(pixels[:, 2:], 1e-9)
        centre = camera_centres(poses[view])
        towards = centre - points
        distance = np.linalg.norm(towards, axis=1)
        towards /= distance[:, None]
        candidates = np.flatnonzero((camera[:, 2] > 0.01) & (pixels[:, 0] >= 0) & (pixels[:, 0] < width)
                                    & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
                                    & ((normals * towards).sum(1) > 0.1))
        if len(candidates) == 0:
            continue
        origins = points[candidates] + towards[candidates] * 1e-4
        # the first surface on the way to the camera blocks the view if it is nearer than the camera
        locations, ray_index, _ = intersector.intersects_location(origins, towards[candidates], multiple_hits=False)
        blocked = np.zeros(len(candidates), bool)
        if len(ray_index):
            nearer = np.linalg.norm(locations - origins[ray_index], axis=1) < distance[candidates][ray_index] - 1e-3
            blocked[ray_index[nearer]] = True
        for local, index in enumerate(candidates):
            if not blocked[local]:
                tracks[index].append((view, float(pixels[index, 0]), float(pixels[index, 1])))
    return tracks


def _write_sparse_model(directory: Path, names: Sequence[str], intrinsics: np.ndarray, poses: np.ndarray,
                        width: int, height: int, points: np.ndarray, tracks: List[List[tuple]], seed: int) -> int:
    """``sparse/0`` (text) with PINHOLE cameras, the poses, keypoints and the points whose track has >= 2
    views; returns the number of points written."""
    import pycolmap

    generator = np.random.default_rng(seed + 17)
    keypoints: List[List[tuple]] = [[] for _ in names]
    elements = []
    for point, track in zip(points, tracks):
        if len(track) < 2:
            continue
        entry = []
        for view, x, y in track:
            noise = generator.normal(scale=KEYPOINT_NOISE, size=2)
            keypoints[view].append((x + noise[0], y + noise[1]))
            entry.append((view, len(keypoints[view]) - 1))
        elements.append((point, entry))
    reconstruction = pycolmap.Reconstruction()
    for index, name in enumerate(names):
        k = intrinsics[index]
        camera = pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                                 params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], camera_id=index + 1)
        reconstruction.add_camera_with_trivial_rig(camera)
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(poses[index][:3, :3]), poses[index][:3, 3])
        image = pycolmap.Image(name=str(name), keypoints=np.array(keypoints[index], np.float64).reshape(-1, 2),
                               camera_id=index + 1, image_id=index + 1)
        reconstruction.add_image_with_trivial_frame(image, rigid)
    for point, entry in elements:
        track = pycolmap.Track()
        for view, keypoint in entry:
            track.add_element(view + 1, keypoint)
        reconstruction.add_point3D(np.asarray(point, np.float64), track, np.zeros(3, np.uint8))
    model = directory / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    reconstruction.write_text(str(model))
    return len(elements)


def _write_photo(path: Path, image: np.ndarray, fmt: str) -> None:
    from svflash.io.images import write_exr, write_png

    if fmt == "exr":
        write_exr(path.with_suffix(".exr"), image)
    else:
        write_png(path.with_suffix(".png"), image, srgb=True, bits=16 if fmt == "png16" else 8)


def render_mask_scene(out, spec: dict, photos: int = 12, resolution: int = 128, spp: int = 8,
                      variant: Optional[str] = None, bad: Sequence[str] = (), object_points: int = 200,
                      wall_points: int = 3000) -> dict:
    """Render ``spec`` (a ``SCENES`` entry) into ``out`` (see the module docstring); returns a summary.

    ``variant``: Mitsuba's; None: llvm_ad_rgb where it loads, else scalar_rgb.
    """
    import trimesh
    import yaml

    from svflash.io.images import write_png
    from svflash.synth import orbit_cameras, view_names

    start = time.perf_counter()
    mi = _mitsuba(variant)
    out = Path(out)
    vertices, faces, parts = _object_parts(spec)
    walls = room_faces(spec["room"])
    kinds = spec["textures"]
    room = {f"room_{i}": {"type": "rectangle", "to_world": mi.ScalarTransform4f(matrix.tolist()),
                          "bsdf": {"type": "diffuse", "reflectance": {
                              "type": "bitmap", "raw": True, "filter_type": "bilinear",
                              "bitmap": mi.Bitmap(room_texture(kinds[i % len(kinds)], spec["seed"] * 10 + i,
                                                               spec["albedo"]))}}}
            for i, matrix in enumerate(walls)}
    intensity = mc.well_exposed_intensity(DISTANCE, SIZE) * spec["exposure"]
    scene = mc.build_scene(parts, intensity=[intensity] * 3, extra=room)
    alone = mc.build_scene(parts, intensity=[intensity] * 3)
    cameras = orbit_cameras(photos, DISTANCE, resolution, FOV_DEGREES, spec["seed"])
    intrinsics, poses = cameras.intrinsics.numpy(), cameras.world_to_camera.numpy()
    if bad:
        poses = np.concatenate([poses, _bad_views(bad, spec["seed"], resolution)])
        intrinsics = np.concatenate([intrinsics, np.repeat(intrinsics[:1], len(bad), 0)])
    names = view_names(len(poses))
    generator = np.random.default_rng(spec["seed"] + 23)
    extension = ".exr" if spec["format"] == "exr" else ".png"
    true_masks = []
    flash = spec.get("flash", FLASH_OFFSET)
    for index, image, _ in mc.render_views(scene, intrinsics, poses, resolution, resolution, spp, flash,
                                           seed=spec["seed"]):
        image = np.clip(image + generator.normal(scale=spec["noise"], size=image.shape), 0.0, None).astype(np.float32)
        _write_photo(out / "images" / f"{names[index]}{extension}", image, spec["format"])
        centres = mi.load_dict(mc.sensor_dict(intrinsics[index], poses[index], resolution, resolution, 1, jitter=False))
        coverage = mc.render_coverage(alone, centres)
        true_masks.append(coverage)
        write_png(out / "ground_truth" / "masks" / f"{names[index]}.png", coverage.astype(float), srgb=False)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    room_vertices, room_faces_ = _room_triangles(walls)
    blockers = trimesh.Trimesh(np.concatenate([vertices, room_vertices]),
                               np.concatenate([faces, room_faces_ + len(vertices)]), process=False)
    surface_points, object_faces = trimesh.sample.sample_surface(mesh, object_points, seed=spec["seed"])
    room_mesh = trimesh.Trimesh(room_vertices, room_faces_, process=False)
    room_points, wall_faces = trimesh.sample.sample_surface(room_mesh, wall_points,
                                                            seed=spec["seed"] + 1)
    points = np.concatenate([surface_points, room_points])
    normals = np.concatenate([mesh.face_normals[object_faces], room_mesh.face_normals[wall_faces]])
    tracks = _visible_tracks(points, normals, intrinsics, poses, resolution, resolution, blockers)
    count = _write_sparse_model(out, [f"{n}{extension}" for n in names], intrinsics, poses, resolution, resolution,
                                points, tracks, spec["seed"])
    mc.write_capture_files(out, intensity, flash)
    (out / "capture.yaml").write_text(yaml.safe_dump({"units": "m", "colour_space": "linear" if spec["format"] == "exr"
                                                      else "srgb"}))
    mesh.export(str(out / "ground_truth" / "mesh.ply"))
    summary = {"spec": spec, "photos": len(names), "bad": list(bad), "resolution": resolution, "spp": spp,
               "variant": mi.variant(), "sparse_points": count,
               "object_points": int(sum(len(t) >= 2 for t in tracks[:len(surface_points)])),
               "true_area_fraction": [float(m.mean()) for m in true_masks],
               "seconds": time.perf_counter() - start}
    (out / "ground_truth" / "scene.json").write_text(json.dumps(summary, indent=1))
    return summary


def _mitsuba(variant: Optional[str]):
    if variant is not None:
        return mc.use_variant(variant)
    try:
        return mc.use_variant("llvm_ad_rgb")
    except (RuntimeError, ImportError, OSError):
        return mc.use_variant("scalar_rgb")


# -------------------------------------------------------------------------------------- measure

def hull_distance(masks, intrinsics, poses, true_vertices: np.ndarray, true_faces: np.ndarray,
                  resolution: int = 128, smoothing: float = 0.5) -> float:
    """Symmetric mean surface distance (metres) between the visual hull of ``masks`` ``(K, H, W)`` and the
    true mesh: the mean of (hull vertices -> true surface) and (true surface samples -> hull), carved on a
    fixed box (the true mesh's bounds grown by 30%) so that two mask sets share one grid; ``resolution``
    and ``smoothing`` are init=visual_hull's defaults."""
    import torch
    import trimesh

    from svflash.geometry.visual_hull import carve, hull_surface

    low, high = true_vertices.min(0), true_vertices.max(0)
    pad = 0.3 * (high - low)
    bounds = torch.as_tensor(np.stack([low - pad, high + pad]))
    grid = carve(torch.as_tensor(np.asarray(masks, bool)), torch.as_tensor(intrinsics), torch.as_tensor(poses),
                 bounds=bounds, resolution=resolution)
    vertices, faces = hull_surface(grid, sigma=smoothing)
    truth = trimesh.Trimesh(true_vertices, true_faces, process=False)
    hull = trimesh.Trimesh(vertices, faces, process=False)
    samples, _ = trimesh.sample.sample_surface(truth, 4000, seed=0)
    forward = trimesh.proximity.closest_point(truth, vertices)[1].mean()
    backward = trimesh.proximity.closest_point(hull, samples)[1].mean()
    return float(0.5 * (forward + backward))


def evaluate(capture, masks_dir=None, photos: Optional[int] = None) -> dict:
    """Automatic masks (``masks_dir``, default ``capture/masks``) against ``capture/ground_truth``: per photo
    IoU, and the hull ratio over the first ``photos`` (the good views; default all)."""
    from svflash.io.colmap import read_model
    from svflash.io.images import read_mask
    from svflash.io.result import load_mesh

    capture = Path(capture)
    masks_dir = Path(masks_dir) if masks_dir else capture / "masks"
    truth_dir = capture / "ground_truth" / "masks"
    names = sorted(p.stem for p in truth_dir.glob("*.png"))[:photos]
    poses = read_model(capture / "sparse" / "0")
    by_stem = {Path(name).stem: pose for name, pose in poses.items()}
    truth = np.stack([read_mask(truth_dir / f"{n}.png") for n in names])
    auto = np.stack([read_mask(masks_dir / f"{n}.png") for n in names])
    union = (truth | auto).sum((1, 2))
    iou = np.where(union > 0, (truth & auto).sum((1, 2)) / np.maximum(union, 1), 1.0)
    intrinsics = np.stack([by_stem[n].intrinsics for n in names])
    extrinsics = np.stack([by_stem[n].world_to_camera for n in names])
    mesh = load_mesh(capture / "ground_truth" / "mesh.ply")
    true_distance = hull_distance(truth, intrinsics, extrinsics, mesh["vertices"], mesh["faces"])
    auto_distance = hull_distance(auto, intrinsics, extrinsics, mesh["vertices"], mesh["faces"])
    return {"iou": [float(v) for v in iou], "mean_iou": float(iou.mean()), "min_iou": float(iou.min()),
            "hull_distance_true_masks": true_distance, "hull_distance_auto_masks": auto_distance,
            "hull_ratio": auto_distance / true_distance}


def main(argv: Optional[Sequence[str]] = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--group", default="all", choices=[*GROUPS, "all"])
    parser.add_argument("--photos", type=int, default=12)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--variant", default=None)
    parser.add_argument("--keep", default="", help="render the scenes into this folder (kept)")
    parser.add_argument("--json", default="")
    parser.add_argument("--option", action="append", default=[], help="KEY=VALUE passed to svflash masks")
    args = parser.parse_args(argv)
    from svflash.commands.masks import command_masks

    results = {}
    with tempfile.TemporaryDirectory() as temporary:
        root = Path(args.keep or temporary)
        for name, spec in SCENES.items():
            if args.group != "all" and spec["group"] != args.group:
                continue
            directory = root / name
            if not (directory / "ground_truth" / "scene.json").is_file():
                render_mask_scene(directory, spec, args.photos, args.resolution, variant=args.variant)
            tick = time.perf_counter()
            command_masks([f"capture={directory}", "overwrite=true", "progress=false", *args.option])
            seconds = time.perf_counter() - tick
            summary = json.loads((directory / "masks" / "masks.json").read_text())
            flagged = [e["photo"] for e in summary["photos"][:args.photos] if e["flags"]]
            results[name] = {"group": spec["group"], **evaluate(directory, photos=args.photos), "seconds": seconds,
                             "flagged": flagged}
            row = results[name]
            print(f"{name:<22} {spec['group']:<9} mean IoU {row['mean_iou']:.4f}  min {row['min_iou']:.4f}  "
                  f"hull ratio {row['hull_ratio']:.3f} ({row['hull_distance_auto_masks'] * 1000:.2f} mm vs "
                  f"{row['hull_distance_true_masks'] * 1000:.2f} mm)  {len(flagged)} flagged  {seconds:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
