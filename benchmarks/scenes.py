"""Benchmark scenes rendered by Mitsuba 3 (an independent renderer): shapes with concavities,
conductors with coloured Fresnel, glossy and rough plastics, textured colour under a coat,
softly blended, with held-out views and views under an unseen light.

    python benchmarks/scenes.py --scene NAME --out DIR [--resolution 512] [--spp 64]
        [--photos 72] [--test-photos 8] [--light-photos 8] [--variant llvm_ad_rgb|scalar_rgb]
    python benchmarks/scenes.py --list

or ``render_scene(out, scene_spec(NAME), ...)`` from Python. ``NAME`` is a catalogue entry
(``SCENES``, ``--list`` prints them) or ``random:SEED`` (a scene drawn at random from the same
shapes and materials; the benchmarks keep a group of those apart from tuning).

Writes, in the svflash capture format (README, "The capture directory"):

- ``DIR/``: ``images/view_000.exr`` (linear float32), ``masks/``, ``sparse/0/`` (COLMAP, true
  poses), ``flash.yaml`` (flash 2 cm right of the lens), ``capture.yaml``. No mesh: a run starts
  as a user's would (``init=auto`` picks the visual hull).
- ``DIR/test_views/``: ``--test-photos`` other views (another camera seed), lit by their flash.
- ``DIR/light_views/``: ``--light-photos`` other views lit by a point light 15 cm from the camera
  (in a random direction across the optical axis), not by the flash; ``lights.json`` gives
  each view's light in svflash render's per-image format (world frame).
- ``DIR/ground_truth/``: ``mesh.ply`` (true vertices and normals, as rendered: the shape
  subdivided to ``edge``), ``working_mesh.ply`` (the same surface remeshed to about
  ``WORKING_VERTICES`` vertices, the size of svflash's own meshes, for runs from the true
  geometry that compare reflectance at the pipeline's vertex density), ``scene.json`` (the spec,
  each material's Mitsuba BSDF, the render settings), ``material_weights.npy`` ``(P, M)``
  (each vertex's blend of the M materials) and ``colours.npy`` ``(P, 3)`` (the texture colour
  at each vertex, for textured materials).

Materials (``material_bsdf``): ``conductor`` (Mitsuba ``roughconductor``, GGX, a named metal:
coloured F0 and Fresnel), ``plastic`` (``roughplastic``, GGX, constant colour), ``textured``
(``principled`` with a per-vertex base colour: blobs of many hues ``texture_size`` across,
optionally a uniform clear coat). Materials are blended by ``blendbsdf`` with per-vertex
weights (``region_weights``: smooth random blobs or a band, with a soft edge). Mesh
attributes carry the colours and weights, so the mesh is subdivided to ``edge`` (default
0.5 mm) for the texture to be resolved. The integrator is ``path`` with ``max_depth=2`` (direct
light only; shadows of the off-axis light are rendered).
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import mitsuba_capture as mc  # noqa: E402  (the benchmarks' shared Mitsuba helpers)

__all__ = ["SHAPES", "SCENES", "MESH_FILES", "scene_spec", "random_scene", "load_shape", "blob_colours",
           "region_weights", "material_bsdf", "blended_bsdf", "offset_light_positions", "render_scene", "main"]

SHARED_MESHES = HERE.parent.parent / "shared" / "data" / "meshes"
# file, the axis that is up in the file (turned to +z), licence note
MESH_FILES = {"bunny": ("stanford-bunny.obj", "y"), "spot": ("spot.obj", "y"), "nefertiti": ("nefertiti.obj", "z")}
SHAPES = ("sphere", "bumpy_sphere", "torus", "ridged_torus", "twisted_box", *MESH_FILES)
LIGHT_OFFSET = 0.15      # metres between the camera and the unseen light
LIGHT_SEED_OFFSET = 2000  # light views use orbit_cameras(seed + this)
WORKING_VERTICES = 40000  # svflash's default target_vertices


# ------------------------------------------------------------------------------------ shapes

def _turn_up_to_z(vertices: np.ndarray, up: str) -> np.ndarray:
    """Rotate so the file's ``up`` axis (x, y or z) becomes +z (a proper rotation)."""
    if up == "z":
        return vertices
    if up == "y":   # (x, y, z) -> (x, -z, y)
        return np.stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]], axis=-1)
    if up == "x":   # (x, y, z) -> (-z, y, x)
        return np.stack([-vertices[:, 2], vertices[:, 1], vertices[:, 0]], axis=-1)
    raise ValueError(f"up={up!r}; choose x, y or z")


def _watertight_file_mesh(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """A mesh file with duplicate vertices merged and holes closed (pymeshlab), faces outward."""
    import pymeshlab

    from svflash.geometry.mesh import orient_outward

    meshes = pymeshlab.MeshSet()
    meshes.load_new_mesh(str(path))
    meshes.meshing_remove_duplicate_vertices()
    meshes.meshing_remove_unreferenced_vertices()
    meshes.meshing_close_holes(maxholesize=100000, selfintersection=False)
    mesh = meshes.current_mesh()
    vertices, faces = np.asarray(mesh.vertex_matrix(), np.float64), np.asarray(mesh.face_matrix(), np.int64)
    return vertices, orient_outward(vertices, faces)


def _ridged_torus(subdivisions: int = 5) -> Tuple[np.ndarray, np.ndarray]:
    """A torus whose tube swells in 14 ridges around the ring (grooves between them are concave)."""
    import trimesh

    mesh = trimesh.creation.torus(major_radius=0.7, minor_radius=0.3, major_sections=48 * subdivisions,
                                  minor_sections=16 * subdivisions)
    vertices = np.asarray(mesh.vertices, np.float64)
    ring = np.arctan2(vertices[:, 1], vertices[:, 0])
    axis = np.stack([np.cos(ring), np.sin(ring), np.zeros_like(ring)], axis=-1) * 0.7
    tube = vertices - axis
    scale = 1.0 + 0.18 * np.cos(14 * ring)
    return axis + tube * scale[:, None], np.asarray(mesh.faces, np.int64)


def load_shape(name: str, size: float = mc.SIZE) -> Tuple[np.ndarray, np.ndarray]:
    """A shape of ``SHAPES``, centred, +z up, scaled to diameter ``size`` (metres)."""
    from svflash.synth import PROCEDURAL_SHAPES, procedural_mesh

    if name in MESH_FILES:
        file_name, up = MESH_FILES[name]
        path = SHARED_MESHES / file_name
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the shared mesh {name!r} is missing (see ../shared/data/SOURCES.md)")
        vertices, faces = _watertight_file_mesh(path)
        vertices = _turn_up_to_z(vertices, up)
    elif name == "ridged_torus":
        vertices, faces = _ridged_torus()
    elif name in PROCEDURAL_SHAPES:
        vertices, faces = procedural_mesh(name, 5)
    else:
        raise ValueError(f"unknown shape {name!r}; choose one of {', '.join(SHAPES)}")
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    radius = np.linalg.norm(vertices - centre, axis=1).max()
    return (vertices - centre) * (0.5 * size / radius), faces


def scene_geometry(spec: dict) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true mesh of a scene: vertices ``(P, 3)``, faces ``(F, 3)``, unit normals ``(P, 3)``:
    the shape, subdivided to the spec's ``edge`` (metres), with ``relief`` (metres) added."""
    vertices, faces = load_shape(spec["shape"])
    relief = float(spec.get("relief", 0.0))
    if relief > 0:
        vertices, faces = mc.add_relief(vertices, faces, relief, spec["seed"])
    vertices, faces = mc.subdivide_to_edge(vertices, faces, float(spec.get("edge", 0.0005)))
    return vertices, faces, mc.unit_vertex_normals(vertices, faces)


# ------------------------------------------------------------------------------- fields on the surface

def _hsv_to_rgb(hue: np.ndarray, saturation: np.ndarray, value: np.ndarray) -> np.ndarray:
    """``(N, 3)`` RGB of hue, saturation, value in [0, 1]."""
    k = (np.arange(3)[None] * (-1.0 / 3.0) + hue[:, None] * 1.0 + 1.0) % 1.0
    rgb = np.clip(np.abs(k * 6.0 - 3.0) - 1.0, 0.0, 1.0)
    return value[:, None] * (1.0 - saturation[:, None] + saturation[:, None] * rgb)


def blob_colours(points: np.ndarray, seed: int, blob_size: float, saturation: Tuple[float, float] = (0.4, 0.9),
                 value: Tuple[float, float] = (0.25, 0.85)) -> np.ndarray:
    """``(P, 3)`` base colours: random blobs about ``blob_size`` across (metres), of many hues.

    Sites are scattered in the bounding box at one per ``blob_size``³; each point mixes the
    colours of its three nearest sites with Gaussian weights of width ``blob_size / 3``
    (soft edges a fraction of a blob wide).
    """
    from scipy.spatial import cKDTree

    generator = np.random.default_rng(seed + 11)
    low, high = points.min(0) - blob_size, points.max(0) + blob_size
    count = int(np.prod((high - low) / blob_size)) + 1
    sites = generator.uniform(low, high, size=(count, 3))
    colours = _hsv_to_rgb(generator.uniform(0, 1, count), generator.uniform(*saturation, count),
                          generator.uniform(*value, count))
    distance, index = cKDTree(sites).query(points, k=3)
    weights = np.exp(-(distance - distance[:, :1]) ** 2 / (2 * (blob_size / 3) ** 2))
    weights /= weights.sum(1, keepdims=True)
    return np.einsum("pk,pkc->pc", weights, colours[index])


def region_weights(points: np.ndarray, count: int, seed: int, kind: str = "blobs", softness: float = 0.002,
                   band_width: float = 0.015) -> np.ndarray:
    """``(P, count)`` soft material weights on the surface (rows sum to 1).

    ``blobs``: the softmax of ``count`` smooth random fields (a few regions across the object),
    sharp enough that the borders are about ``softness`` metres wide. ``band``: material
    ``count - 1`` on a band of ``band_width`` around the object's middle (|z| small), the
    others as blobs elsewhere.
    """
    if count == 1:
        return np.ones((len(points), 1))
    generator = np.random.default_rng(seed + 5)
    size = float(np.linalg.norm(points.max(0) - points.min(0)))
    frequencies = generator.normal(size=(count, 3)) * 3.0 / (0.5 * size)
    phases = generator.uniform(0, 2 * np.pi, size=count)
    fields = np.sin(points @ frequencies.T + phases)          # slopes ~ 3 / (size / 2) per metre
    sharpness = 1.0 / (softness * 3.0 / (0.5 * size))
    if kind == "band":
        inside = np.clip(0.5 + (0.5 * band_width - np.abs(points[:, 2])) / softness, 0.0, 1.0)
        others = region_weights(points, count - 1, seed, "blobs", softness)
        return np.concatenate([others * (1.0 - inside[:, None]), inside[:, None]], axis=1)
    if kind != "blobs":
        raise ValueError(f"regions={kind!r}; choose blobs or band")
    logits = sharpness * fields
    weights = np.exp(logits - logits.max(1, keepdims=True))
    return weights / weights.sum(1, keepdims=True)


# ------------------------------------------------------------------------------------ materials

def material_bsdf(material: dict, colour_attribute: Optional[str] = None) -> dict:
    """The Mitsuba BSDF dict of one material spec (see the module docstring)."""
    kind = material["kind"]
    if kind == "conductor":
        return {"type": "roughconductor", "distribution": "ggx", "alpha": float(material["alpha"]),
                "material": material["metal"]}
    if kind == "plastic":
        return {"type": "roughplastic", "distribution": "ggx", "alpha": float(material["alpha"]),
                "int_ior": 1.5, "ext_ior": 1.0, "nonlinear": False,
                "diffuse_reflectance": {"type": "rgb", "value": [float(v) for v in material["colour"]]},
                "specular_reflectance": float(material.get("specular", 1.0))}
    if kind == "textured":
        if colour_attribute is None:
            raise ValueError("a textured material needs a colour attribute")
        bsdf = {"type": "principled", "base_color": {"type": "mesh_attribute", "name": colour_attribute},
                "roughness": float(material["roughness"]), "specular": float(material.get("specular", 0.5)),
                "metallic": 0.0}
        if material.get("coat", 0.0) > 0:
            bsdf.update(clearcoat=float(material["coat"]), clearcoat_gloss=float(material.get("coat_gloss", 0.9)))
        return bsdf
    raise ValueError(f"material kind {kind!r}; choose conductor, plastic or textured")


def blended_bsdf(bsdfs: Sequence[dict], weight_attributes: Sequence[str]) -> dict:
    """Nested ``blendbsdf`` of ``M`` BSDFs: ``weight_attributes[m]`` (M - 1 of them) name the
    per-vertex weight of materials m+1.. against material m (``blend_weight_attributes``)."""
    if len(bsdfs) == 1:
        return bsdfs[0]
    return {"type": "blendbsdf", "weight": {"type": "mesh_attribute", "name": weight_attributes[0]},
            "bsdf_0": bsdfs[0], "bsdf_1": blended_bsdf(bsdfs[1:], weight_attributes[1:])}


def blend_weight_attributes(weights: np.ndarray) -> List[np.ndarray]:
    """The M - 1 ``(P,)`` nested blend factors of ``(P, M)`` weights: factor m is the share of
    materials m+1.. among materials m.. (0 where those are all zero)."""
    remaining = np.cumsum(weights[:, ::-1], axis=1)[:, ::-1]   # (P, M): sum of weights m..
    factors = []
    for m in range(weights.shape[1] - 1):
        total = remaining[:, m]
        factors.append(np.divide(remaining[:, m + 1], total, out=np.zeros_like(total), where=total > 1e-12))
    return factors


# ------------------------------------------------------------------------------------ catalogue

SCENES: Dict[str, dict] = {
    # geometry benchmark (issue 12): a rough conductor with coloured Fresnel, a glossy plastic and
    # a textured rough plastic, softly blended, with 0.5 mm relief; the shape and seed vary
    "concave": {"shape": "bunny", "seed": 0, "relief": 0.0005, "regions": "blobs", "softness": 0.003,
                "materials": [{"kind": "conductor", "metal": "Cu", "alpha": 0.25},
                              {"kind": "plastic", "colour": [0.55, 0.06, 0.05], "alpha": 0.08},
                              {"kind": "textured", "roughness": 0.55, "texture_size": 0.004,
                               "saturation": [0.2, 0.6], "value": [0.45, 0.85]}]},
    # reflectance benchmark (issue 13), development group
    "torus_coat": {"shape": "ridged_torus", "seed": 0, "relief": 0.0, "regions": "band", "softness": 0.001,
                   "materials": [{"kind": "textured", "roughness": 0.5, "texture_size": 0.003, "coat": 1.0,
                                  "coat_gloss": 0.9},
                                 {"kind": "conductor", "metal": "Au", "alpha": 0.15}]},
    "bunny_mix": {"shape": "bunny", "seed": 0, "relief": 0.0005, "regions": "blobs", "softness": 0.003,
                  "materials": [{"kind": "plastic", "colour": [0.6, 0.05, 0.04], "alpha": 0.08},
                                {"kind": "conductor", "metal": "Cu", "alpha": 0.3},
                                {"kind": "textured", "roughness": 0.6, "texture_size": 0.004,
                                 "saturation": [0.05, 0.3], "value": [0.6, 0.9]}]},
    "sphere_metals": {"shape": "bumpy_sphere", "seed": 0, "relief": 0.0, "regions": "blobs", "softness": 0.002,
                      "materials": [{"kind": "conductor", "metal": "Au", "alpha": 0.12},
                                    {"kind": "conductor", "metal": "Ag", "alpha": 0.35},
                                    {"kind": "plastic", "colour": [0.08, 0.15, 0.5], "alpha": 0.2}]},
}
METALS = ("Cu", "Au", "Ag", "Al", "Cr")


def random_scene(seed: int) -> dict:
    """A scene drawn from the catalogue's shapes and material kinds with random parameters."""
    generator = np.random.default_rng(10_000 + seed)
    shape = str(generator.choice(SHAPES))
    count = int(generator.integers(2, 4))
    materials = []
    for _ in range(count):
        kind = str(generator.choice(["conductor", "plastic", "textured"]))
        if kind == "conductor":
            materials.append({"kind": kind, "metal": str(generator.choice(METALS)),
                              "alpha": float(np.round(generator.uniform(0.08, 0.4), 3))})
        elif kind == "plastic":
            hue, sat, val = generator.uniform(0, 1), generator.uniform(0.2, 0.9), generator.uniform(0.15, 0.8)
            materials.append({"kind": kind, "alpha": float(np.round(generator.uniform(0.05, 0.4), 3)),
                              "colour": [float(v) for v in _hsv_to_rgb(np.array([hue]), np.array([sat]),
                                                                       np.array([val]))[0]]})
        else:
            materials.append({"kind": kind, "roughness": float(np.round(generator.uniform(0.3, 0.8), 3)),
                              "texture_size": float(np.round(generator.uniform(0.002, 0.008), 4)),
                              "coat": float(generator.choice([0.0, 1.0])),
                              "coat_gloss": float(np.round(generator.uniform(0.7, 0.95), 3))})
    return {"shape": shape, "seed": 10_000 + seed, "relief": float(generator.choice([0.0, 0.0003, 0.0005])),
            "regions": str(generator.choice(["blobs", "band"])),
            "softness": float(np.round(generator.uniform(0.001, 0.004), 4)), "materials": materials}


def scene_spec(name: str, shape: Optional[str] = None, seed: Optional[int] = None) -> dict:
    """The spec of a catalogue scene or ``random:SEED``; ``shape`` / ``seed`` override the entry's."""
    if name.startswith("random:"):
        spec = random_scene(int(name.split(":", 1)[1]))
    elif name in SCENES:
        spec = copy.deepcopy(SCENES[name])
    else:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)} or random:SEED")
    if shape is not None:
        spec["shape"] = shape
    if seed is not None:
        spec["seed"] = int(seed)
    spec["name"] = name
    return spec


# ------------------------------------------------------------------------------------ rendering

def offset_light_positions(world_to_camera: np.ndarray, seed: int, offset: float = LIGHT_OFFSET) -> np.ndarray:
    """``(K, 3)`` world positions of lights ``offset`` metres from each camera centre, in a random
    direction perpendicular to its optical axis."""
    generator = np.random.default_rng(seed + 17)
    angles = generator.uniform(0, 2 * np.pi, size=len(world_to_camera))
    local = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=-1) * offset
    return np.stack([mc.flash_world_position(pose, point) for pose, point in zip(world_to_camera, local)])


def build_mitsuba_scene(spec: dict, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray):
    """The loaded Mitsuba scene (one point light ``flash``) and the ground-truth fields of ``spec``."""
    import mitsuba as mi

    materials = spec["materials"]
    weights = region_weights(vertices, len(materials), spec["seed"], spec.get("regions", "blobs"),
                             float(spec.get("softness", 0.002)))
    colours = np.zeros_like(vertices)
    attributes, bsdfs = {}, []
    for index, material in enumerate(materials):
        name = None
        if material["kind"] == "textured":
            name = f"vertex_colour_{index}"
            colour = blob_colours(vertices, spec["seed"] + 31 * index, float(material["texture_size"]),
                                  tuple(material.get("saturation", (0.4, 0.9))),
                                  tuple(material.get("value", (0.25, 0.85))))
            attributes[name] = colour
            colours += weights[:, index:index + 1] * colour
        bsdfs.append(material_bsdf(material, name))
    factor_names = [f"vertex_blend_{m}" for m in range(len(materials) - 1)]
    attributes.update(dict(zip(factor_names, blend_weight_attributes(weights))))
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 2},
                          "flash": {"type": "point", "position": [0.0, 0.0, 1.0],
                                    "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
                          "object": mc.mitsuba_mesh("object", vertices, faces, normals,
                                                    blended_bsdf(bsdfs, factor_names), attributes)})
    return scene, {"weights": weights, "colours": colours, "bsdfs": bsdfs}


def set_light(scene, position: Sequence[float], intensity: float) -> None:
    import mitsuba as mi

    params = mi.traverse(scene)
    params["flash.position"] = mi.Point3f(*[float(v) for v in position])
    params["flash.intensity.value"] = mi.Color3f(float(intensity), float(intensity), float(intensity))
    params.update()


def _render_set(scene, cameras, lights: np.ndarray, intensity: float, spp: int, seed: int, label: str,
                progress: bool) -> Tuple[List[np.ndarray], List[np.ndarray]]:
    """Radiance ``(H, W, 3)`` and pixel-centre coverage ``(H, W)`` of each camera, lit by ``lights[k]``."""
    import mitsuba as mi
    from tqdm.auto import tqdm

    intrinsics, poses = cameras.intrinsics.numpy(), cameras.world_to_camera.numpy()
    width, height = cameras.width, cameras.height
    images, masks = [], []
    for k in tqdm(range(len(poses)), desc=f"mitsuba {label}", disable=not progress, leave=False):
        set_light(scene, lights[k], intensity)
        sensor = mi.load_dict(mc.sensor_dict(intrinsics[k], poses[k], width, height, spp))
        centres = mi.load_dict(mc.sensor_dict(intrinsics[k], poses[k], width, height, 1, jitter=False))
        images.append(mc.render_radiance(scene, sensor, seed * 100_003 + k))
        masks.append(mc.render_coverage(scene, centres))
    return images, masks


def render_scene(out, spec: dict, photos: int = 72, test_photos: int = 8, light_photos: int = 8,
                 resolution: int = 512, spp: int = 64, variant: str = "llvm_ad_rgb", progress: bool = True) -> dict:
    """Render the scene ``spec`` into ``out`` (see the module docstring); returns a summary dict."""
    import torch

    from svflash.io.result import save_mesh
    from svflash.synth import orbit_cameras, view_names

    if min(photos, resolution, spp) < 1 or min(test_photos, light_photos) < 0:
        raise ValueError("photos, resolution and spp must be positive; test_photos and light_photos >= 0")
    mi = mc.use_variant(variant)
    start = time.perf_counter()
    out = Path(out)
    vertices, faces, normals = scene_geometry(spec)
    scene, truth = build_mitsuba_scene(spec, vertices, faces, normals)
    intensity = mc.well_exposed_intensity()
    seed = int(spec["seed"])
    sets = {"": (photos, seed, "flash"), "test_views": (test_photos, seed + mc.TEST_SEED_OFFSET, "flash"),
            "light_views": (light_photos, seed + LIGHT_SEED_OFFSET, "offset")}
    statistics = {}
    for subdirectory, (count, camera_seed, lighting) in sets.items():
        if count == 0:
            continue
        cameras = orbit_cameras(count, mc.DISTANCE, resolution, mc.FOV_DEGREES, camera_seed)
        poses = cameras.world_to_camera.numpy()
        lights = np.stack([mc.flash_world_position(pose) for pose in poses]) if lighting == "flash" else \
            offset_light_positions(poses, camera_seed)
        images, masks = _render_set(scene, cameras, lights, intensity, spp, camera_seed, subdirectory or "train",
                                    progress)
        directory = out / subdirectory if subdirectory else out
        names = view_names(count)
        mc.write_views(directory, names, images, masks, cameras.intrinsics.numpy(), poses, resolution, resolution)
        mc.write_capture_files(directory, intensity)
        if lighting == "offset":
            (directory / "lights.json").write_text(json.dumps(
                {f"{name}.exr": {"position": [float(v) for v in light], "intensity": [intensity] * 3}
                 for name, light in zip(names, lights)}, indent=1))
        statistics[subdirectory or "train"] = mc.radiance_statistics(images, masks)
    truth_dir = out / "ground_truth"
    save_mesh(truth_dir / "mesh.ply", torch.as_tensor(vertices), torch.as_tensor(faces),
              normals=torch.as_tensor(normals))
    from svflash.geometry.surface import remesh

    working_vertices, working_faces = remesh(vertices, faces, WORKING_VERTICES, "isotropic")
    save_mesh(truth_dir / "working_mesh.ply", torch.as_tensor(working_vertices), torch.as_tensor(working_faces))
    np.save(truth_dir / "material_weights.npy", truth["weights"].astype(np.float32))
    np.save(truth_dir / "colours.npy", truth["colours"].astype(np.float32))
    settings = {"photos": photos, "test_photos": test_photos, "light_photos": light_photos,
                "resolution": resolution, "spp": spp, "variant": variant}
    document = {"format": "svflash-benchmark-scene", "version": 1, "renderer": f"mitsuba {mi.__version__}",
                "spec": spec, "render": settings, "integrator": {"type": "path", "max_depth": 2},
                "flash": {"position_camera_frame": list(mc.FLASH_OFFSET), "intensity_w_per_sr": intensity},
                "light_views": {"offset_m": LIGHT_OFFSET, "lights": "light_views/lights.json"},
                "bsdfs": truth["bsdfs"]}
    (truth_dir / "scene.json").write_text(json.dumps(document, indent=1))
    return {"out": str(out), "spec": spec, **settings, "vertices": int(len(vertices)), "faces": int(len(faces)),
            "seconds": time.perf_counter() - start, "radiance": statistics}


def main(argv: Optional[Sequence[str]] = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="concave")
    parser.add_argument("--shape", default=None, help=f"override the scene's shape: {', '.join(SHAPES)}")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--out", default="")
    parser.add_argument("--photos", type=int, default=72)
    parser.add_argument("--test-photos", type=int, default=8)
    parser.add_argument("--light-photos", type=int, default=8)
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--variant", default="llvm_ad_rgb", choices=mc.VARIANTS)
    parser.add_argument("--list", action="store_true", help="print the catalogue and exit")
    args = parser.parse_args(argv)
    if args.list:
        for name, spec in SCENES.items():
            print(f"{name:<14} {spec['shape']:<13} " + ", ".join(m["kind"] for m in spec["materials"]))
        return {}
    if not args.out:
        parser.error("--out DIR is required")
    summary = render_scene(args.out, scene_spec(args.scene, args.shape, args.seed), args.photos, args.test_photos,
                           args.light_photos, args.resolution, args.spp, args.variant)
    print(json.dumps({k: v for k, v in summary.items() if k != "radiance"}, indent=1))
    return summary


if __name__ == "__main__":
    main()
