"""Synthetic flash captures rendered by Mitsuba 3, an independent renderer, with ground truth.

    pip install mitsuba            # 3.9.x; scalar_rgb works as installed
    apt-get install libllvm19      # only for --variant llvm_ad_rgb (LLVM 14/15 do not work); the script
                                   # sets DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so

    python benchmarks/mitsuba_capture.py --out DIR [--mesh bumpy_sphere|sphere|torus|twisted_box|FILE]
        [--photos 24] [--test-photos 0] [--resolution 256] [--spp 64] [--materials 3] [--seed 0]
        [--relief 0.0] [--label-cells 0] [--variant scalar_rgb|llvm_ad_rgb] [--json FILE]

or ``render_capture(out, ...)`` from Python. Writes the svflash capture format (README,
"The capture directory"): ``images/view_000.exr`` (linear float32), ``masks/view_000.png``,
``sparse/0/`` (COLMAP), ``flash.yaml``, ``capture.yaml``, ``mesh.ply`` (the true mesh, for
``init=mesh``), and ``ground_truth/`` with ``mesh.ply`` (true vertices and vertex normals),
``materials.json`` (the Mitsuba BSDF parameters and their svflash equivalents) and
``labels.npy`` (``(P,)`` per-vertex material label). ``--test-photos T`` adds T held-out
views (another camera seed) under ``DIR/test_views/`` in the same format.

The scene: the mesh of ``svflash.synth.load_synth_mesh`` (about 10 cm across, metres),
optionally with fine relief (``--relief H``: bumps and ridges of height H metres along the
vertex normals, wavelength ``RELIEF_WAVELENGTH``, after uniform subdivision to resolve them);
a piecewise-constant SVBRDF, one Mitsuba ``roughplastic`` (GGX) per material region; the
cameras of ``svflash.synth.orbit_cameras``; each photo lit only by its flash, a Mitsuba
``point`` light 2 cm to the right of the camera. The integrator is ``path`` with
``max_depth=2``: direct light only, no interreflection, as svflash's own model (Mitsuba's
shadows remain; svflash's renderer has none, which matters only where the 2 cm flash offset
casts one). Masks are pixel-centre coverage, from a second 1-sample render with an
unjittered stratified sampler and a depth AOV (the same pixels svflash's rasteriser covers).
On 2 CPUs a 24-photo 256x256 64 spp capture takes 30-40 s with scalar_rgb, ~9 s with llvm_ad_rgb.

Conventions (verified by ``tests/test_mitsuba_capture.py``):

- Mitsuba's camera looks along +z of its frame with +x to the LEFT of the image and +y up;
  OpenCV's has +x right, +y down. So Mitsuba ``to_world`` = OpenCV camera-to-world times
  ``diag(-1, -1, 1, 1)`` (a half turn about the optical axis; no mirroring).
- The ``point`` emitter's ``intensity`` is radiant intensity in W/sr, the capture format's
  ``intensity``: irradiance at distance d is intensity / d^2.
- ``roughplastic``'s diffuse part is not ``diffuse_reflectance / pi``: it is scaled by the
  rough interface's transmittances in and out, 1/eta^2 and the internal reflections, a factor
  that depends on ``alpha`` (at normal incidence, ior 1.5: 0.91 at alpha 0.1, 0.79 at 0.2,
  0.61 at 0.4) and falls 10-15% more by 60 deg incidence; its specular part is
  ``specular_reflectance * F_dielectric * D * G / (4 cos cos)`` with F(0) = 0.04 at ior 1.5.
  ``materials.json`` records both, evaluated with Mitsuba's own BSDF, as ``svflash_equivalent``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["VARIANTS", "RELIEF_WAVELENGTH", "use_variant", "opencv_to_mitsuba_to_world", "horizontal_fov_degrees",
           "flash_world_position", "well_exposed_intensity", "relief_heights", "subdivide_to_edge", "add_relief",
           "material_labels", "random_materials", "roughplastic_bsdf", "svflash_equivalent", "split_by_label",
           "mitsuba_mesh", "sensor_dict", "build_scene", "render_radiance", "render_coverage", "set_point_light",
           "prepare_geometry", "render_views", "write_views", "render_capture", "main"]

VARIANTS = ("scalar_rgb", "llvm_ad_rgb")
LLVM_LIBRARY = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"
SIZE = 0.1                      # object diameter, metres
DISTANCE = 0.35                 # camera distance from the object's centre, metres
FOV_DEGREES = 30.0
FLASH_OFFSET = (0.02, 0.0, 0.0)  # flash in the camera frame (OpenCV axes), metres
SUBDIVISIONS = 5                # as `svflash synth`
RELIEF_WAVELENGTH = 0.008       # metres; relief needs a mean edge <= wavelength / 8
TEST_SEED_OFFSET = 1000         # held-out views use orbit_cameras(seed + this)
OPENCV_TO_MITSUBA_CAMERA = np.diag([-1.0, -1.0, 1.0, 1.0])


# ----------------------------------------------------------------------------------- Mitsuba

def use_variant(variant: str = "scalar_rgb"):
    """Import Mitsuba and select ``variant``; returns the ``mitsuba`` module.

    For ``llvm_ad_rgb`` sets ``DRJIT_LIBLLVM_PATH`` to Debian's LLVM 19 unless already set.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant={variant!r}; choose one of {', '.join(VARIANTS)}")
    if variant.startswith("llvm") and "DRJIT_LIBLLVM_PATH" not in os.environ and Path(LLVM_LIBRARY).exists():
        os.environ["DRJIT_LIBLLVM_PATH"] = LLVM_LIBRARY
    import mitsuba as mi

    if mi.variant() != variant:
        try:
            mi.set_variant(variant)
        except Exception as error:
            raise RuntimeError(f"Mitsuba variant {variant} is unavailable ({error}); for llvm_ad_rgb install "
                               f"libllvm19 and set DRJIT_LIBLLVM_PATH={LLVM_LIBRARY}") from error
    return mi


def opencv_to_mitsuba_to_world(world_to_camera: np.ndarray) -> np.ndarray:
    """Mitsuba sensor ``to_world`` ``(4, 4)`` from an OpenCV world-to-camera pose ``(4, 4)``.

    OpenCV camera axes are x right, y down, z forward; Mitsuba's are x left, y up, z forward.
    """
    camera_to_world = np.linalg.inv(np.asarray(world_to_camera, dtype=np.float64))
    return camera_to_world @ OPENCV_TO_MITSUBA_CAMERA


def horizontal_fov_degrees(intrinsics: np.ndarray, width: int, height: int) -> float:
    """Mitsuba's ``fov`` (along x) of a pinhole ``(3, 3)``; square pixels and a centred principal point only."""
    k = np.asarray(intrinsics, dtype=np.float64)
    if not math.isclose(k[0, 0], k[1, 1], rel_tol=1e-6):
        raise ValueError(f"fx={k[0, 0]} and fy={k[1, 1]} differ; Mitsuba's perspective sensor has square pixels")
    if not (math.isclose(k[0, 2], width / 2, abs_tol=1e-6) and math.isclose(k[1, 2], height / 2, abs_tol=1e-6)):
        raise ValueError(f"principal point ({k[0, 2]}, {k[1, 2]}) is not the image centre "
                         f"({width / 2}, {height / 2})")
    return math.degrees(2.0 * math.atan(0.5 * width / k[0, 0]))


def sensor_dict(intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int, height: int, spp: int,
                jitter: bool = True) -> dict:
    """A Mitsuba perspective sensor matching an OpenCV camera: box filter, rgb float32 film.

    ``jitter=False`` with ``spp=1`` samples exactly the pixel centres (for coverage masks).
    """
    import mitsuba as mi

    sampler = {"type": "independent", "sample_count": int(spp)} if jitter else \
        {"type": "stratified", "sample_count": int(spp), "jitter": False}
    return {"type": "perspective", "fov": horizontal_fov_degrees(intrinsics, width, height), "fov_axis": "x",
            "near_clip": 1e-3, "far_clip": 100.0,
            "to_world": mi.ScalarTransform4f(opencv_to_mitsuba_to_world(world_to_camera).tolist()),
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": "box"},
                     "pixel_format": "rgb", "component_format": "float32", "file_format": "openexr"},
            "sampler": sampler}


def mitsuba_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, bsdf: dict,
                 attributes: Optional[Dict[str, np.ndarray]] = None):
    """An in-memory Mitsuba mesh with vertex ``(V, 3)``, faces ``(F, 3)``, vertex normals ``(V, 3)``
    and per-vertex ``attributes`` ({name: (V,) or (V, K)}, for ``mesh_attribute`` textures)."""
    import mitsuba as mi

    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    mesh = mi.Mesh(name, len(vertices), len(faces), has_vertex_normals=True, props=props)
    for attribute, values in (attributes or {}).items():
        values = np.asarray(values, np.float32)
        mesh.add_attribute(attribute, 1 if values.ndim == 1 else values.shape[1], values.ravel())
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.ascontiguousarray(vertices, dtype=np.float32).ravel()
    params["faces"] = np.ascontiguousarray(faces, dtype=np.uint32).ravel()
    params["vertex_normals"] = np.ascontiguousarray(normals, dtype=np.float32).ravel()
    params.update()
    return mesh


def build_scene(parts: Sequence[Tuple[np.ndarray, np.ndarray, np.ndarray, dict]], light_position=(0.0, 0.0, 1.0),
                intensity: Sequence[float] = (1.0, 1.0, 1.0), max_depth: int = 2, extra: Optional[dict] = None):
    """A Mitsuba scene of meshes ``(vertices, faces, normals, bsdf dict)``, one point light named ``flash``.

    No environment light; ``path`` integrator with ``max_depth`` (2 = direct light only).
    """
    import mitsuba as mi

    scene = {"type": "scene", "integrator": {"type": "path", "max_depth": int(max_depth)},
             "flash": {"type": "point", "position": [float(v) for v in light_position],
                       "intensity": {"type": "rgb", "value": [float(v) for v in intensity]}}}
    for index, (vertices, faces, normals, bsdf) in enumerate(parts):
        scene[f"part_{index}"] = mitsuba_mesh(f"part_{index}", vertices, faces, normals, bsdf)
    scene.update(extra or {})
    return mi.load_dict(scene)


def set_point_light(scene, position: Sequence[float]) -> None:
    """Move the scene's ``flash`` point light to world ``position`` (3,)."""
    import mitsuba as mi

    params = mi.traverse(scene)
    params["flash.position"] = mi.Point3f(*[float(v) for v in position])
    params.update()


def render_radiance(scene, sensor, seed: int = 0) -> np.ndarray:
    """Linear radiance ``(H, W, 3)`` float32 of ``scene`` seen by a loaded ``sensor``."""
    import mitsuba as mi

    return np.array(mi.render(scene, sensor=sensor, seed=int(seed)), dtype=np.float32)


_COVERAGE_INTEGRATOR = {}


def render_coverage(scene, sensor) -> np.ndarray:
    """Bool ``(H, W)``: whether the ray through each pixel centre hits a shape (``sensor`` with 1 spp, no jitter)."""
    import mitsuba as mi

    variant = mi.variant()
    if variant not in _COVERAGE_INTEGRATOR:
        _COVERAGE_INTEGRATOR[variant] = mi.load_dict({"type": "aov", "aovs": "depth:depth"})
    depth = np.array(mi.render(scene, sensor=sensor, integrator=_COVERAGE_INTEGRATOR[variant]))
    return depth[..., 0] > 0


# ------------------------------------------------------------------------------- cameras, flash

def flash_world_position(world_to_camera: np.ndarray, offset: Sequence[float] = FLASH_OFFSET) -> np.ndarray:
    """The flash ``(3,)`` in the world frame: camera centre + R^T offset (offset in OpenCV camera axes)."""
    pose = np.asarray(world_to_camera, dtype=np.float64)
    rotation, translation = pose[:3, :3], pose[:3, 3]
    return rotation.T @ (np.asarray(offset, dtype=np.float64) - translation)


def well_exposed_intensity(distance: float = DISTANCE, size: float = SIZE, target: float = 1.25) -> float:
    """Radiant intensity (W/sr) at which a white Lambertian facing the flash at the object's nearest
    point (``distance - size / 2`` away) has radiance ``target``: I = target * pi * d^2."""
    return target * math.pi * (distance - 0.5 * size) ** 2


# ------------------------------------------------------------------------------------- geometry

def relief_heights(points: np.ndarray, height: float, seed: int,
                   wavelength: float = RELIEF_WAVELENGTH) -> np.ndarray:
    """``(P,)`` in [0, height]: the mean of three plane waves of ``wavelength`` in random directions
    (an egg-crate of bumps and ridges) at ``points`` ``(P, 3)``."""
    generator = np.random.default_rng(seed + 7)
    directions = generator.normal(size=(3, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    phases = generator.uniform(0, 2 * np.pi, size=3)
    waves = 0.5 + 0.5 * np.cos(2 * np.pi * points @ directions.T / wavelength + phases)
    return height * waves.mean(axis=1)


def subdivide_to_edge(vertices: np.ndarray, faces: np.ndarray, mean_edge: float,
                      max_faces: int = 2_000_000) -> Tuple[np.ndarray, np.ndarray]:
    """Uniform 4-way midpoint subdivision until the mean edge is at most ``mean_edge`` (watertight, no
    T-junctions); stops before exceeding ``max_faces``."""
    import trimesh

    while len(faces) * 4 <= max_faces:
        edges = vertices[faces] - vertices[np.roll(faces, 1, axis=1)]
        if np.linalg.norm(edges, axis=-1).mean() <= mean_edge:
            break
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def unit_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(P, 3)`` area-weighted unit vertex normals, exactly svflash's ``vertex_normals``."""
    import torch

    from svflash.geometry.mesh import vertex_normals

    return vertex_normals(torch.as_tensor(vertices, dtype=torch.float64),
                          torch.as_tensor(faces, dtype=torch.long)).numpy()


def add_relief(vertices: np.ndarray, faces: np.ndarray, height: float, seed: int,
               wavelength: float = RELIEF_WAVELENGTH) -> Tuple[np.ndarray, np.ndarray]:
    """Subdivide to a mean edge of ``wavelength / 8`` and push vertices out along their normals by
    :func:`relief_heights`; returns new vertices ``(P', 3)`` and faces ``(F', 3)``."""
    vertices, faces = subdivide_to_edge(vertices, faces, wavelength / 8)
    normals = unit_vertex_normals(vertices, faces)
    return vertices + normals * relief_heights(vertices, height, seed, wavelength)[:, None], faces


def prepare_geometry(mesh: str = "bumpy_sphere", relief: float = 0.0, seed: int = 0,
                     subdivisions: int = SUBDIVISIONS) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true mesh: vertices ``(P, 3)`` (metres, ~10 cm across), faces ``(F, 3)``, unit normals ``(P, 3)``."""
    from svflash.synth import load_synth_mesh

    vertices, faces = load_synth_mesh(mesh, size=SIZE, subdivisions=subdivisions)
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if relief > 0:
        vertices, faces = add_relief(vertices, faces, relief, seed)
    return vertices, faces, unit_vertex_normals(vertices, faces)


# ------------------------------------------------------------------------------------ materials

def material_labels(points: np.ndarray, count: int, seed: int, cells: int = 0) -> np.ndarray:
    """``(N,)`` int label in ``0..count-1`` of ``points`` ``(N, 3)``.

    ``cells`` = 0: the argmax of ``count`` random smooth sinusoidal fields of the point
    (normalised by the object's size), so regions are a few smooth blobs. ``cells`` > 0: a
    random label per cell of the Voronoi diagram of ``cells`` random sites in the object's
    bounding cube: an irregular patchwork (cells of about SIZE / cells^(1/3)), texture that
    SIFT can match, still one of the ``count`` materials everywhere.
    """
    if count <= 1:
        return np.zeros(len(points), dtype=np.int64)
    generator = np.random.default_rng(seed + 5)
    if cells > 0:
        from scipy.spatial import cKDTree

        sites = generator.uniform(-0.6 * SIZE, 0.6 * SIZE, size=(cells, 3))
        site_labels = generator.integers(0, count, size=cells)
        return site_labels[cKDTree(sites).query(points)[1]].astype(np.int64)
    frequencies = generator.normal(size=(count, 3)) * 3.0 / (0.5 * SIZE)
    phases = generator.uniform(0, 2 * np.pi, size=count)
    return np.argmax(np.sin(points @ frequencies.T + phases), axis=1).astype(np.int64)


def random_materials(count: int, seed: int) -> List[dict]:
    """``count`` roughplastic parameter sets: spread hues, GGX ``alpha`` 0.1-0.4, specular scale 0.4-1.0."""
    generator = np.random.default_rng(seed + 3)
    hues = (generator.uniform(0, 1) + np.arange(count) / max(count, 1)) % 1.0
    alphas = np.geomspace(0.1, 0.4, count) if count > 1 else np.array([0.2])
    alphas = generator.permutation(alphas)
    materials = []
    for index in range(count):
        phases = 2 * math.pi * (hues[index] + np.array([0, 1 / 3, 2 / 3]))
        colour = 0.15 + 0.6 * (0.5 + 0.5 * np.cos(phases))
        materials.append({"label": index, "type": "roughplastic", "distribution": "ggx", "alpha": float(alphas[index]),
                          "diffuse_reflectance": [float(v) for v in colour],
                          "specular_reflectance": float(generator.uniform(0.4, 1.0)),
                          "int_ior": 1.5, "ext_ior": 1.0, "nonlinear": False})
    return materials


def roughplastic_bsdf(material: dict) -> dict:
    """The Mitsuba BSDF dict of a :func:`random_materials` entry."""
    return {"type": "roughplastic", "distribution": material["distribution"], "alpha": material["alpha"],
            "int_ior": material["int_ior"], "ext_ior": material["ext_ior"], "nonlinear": material["nonlinear"],
            "diffuse_reflectance": {"type": "rgb", "value": material["diffuse_reflectance"]},
            "specular_reflectance": material["specular_reflectance"]}


def svflash_equivalent(material: dict) -> dict:
    """What Mitsuba's own BSDF gives, in svflash's terms: Lambertian-equivalent albedo ``pi f_diffuse / cos``
    (light and view at normal incidence, and both at 60 deg), and ``rho_s F`` at normal incidence
    (svflash's ``specular`` scale of a GGX NDF with this ``alpha``)."""
    import mitsuba as mi

    bsdf = mi.load_dict(roughplastic_bsdf(material))
    interaction = mi.SurfaceInteraction3f()
    interaction.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    context = mi.BSDFContext()
    context.type_mask = mi.BSDFFlags.DiffuseReflection

    def albedo(theta: float) -> List[float]:
        interaction.wi = mi.Vector3f(math.sin(theta), 0, math.cos(theta))
        out = mi.Vector3f(-math.sin(theta), 0, math.cos(theta))
        value = np.array(bsdf.eval(context, interaction, out), dtype=np.float64).ravel()
        return [float(v) for v in value * math.pi / math.cos(theta)]

    normal_fresnel = ((material["int_ior"] - material["ext_ior"]) / (material["int_ior"] + material["ext_ior"])) ** 2
    return {"diffuse": albedo(0.0), "diffuse_at_60deg": albedo(math.radians(60)),
            "specular": [material["specular_reflectance"] * normal_fresnel] * 3, "roughness": material["alpha"],
            "ndf": "ggx", "fresnel_at_normal": normal_fresnel,
            "note": "specular part = specular_reflectance * F_dielectric(ior) * D_ggx * G_smith / (4 cos_i cos_o)"}


def split_by_label(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                   face_labels: np.ndarray) -> Dict[int, Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per-label sub-meshes ``{label: (vertices (V, 3), faces (F, 3), normals (V, 3))}`` reindexed; normals
    are the whole mesh's, so shading stays smooth across material borders."""
    parts = {}
    for label in np.unique(face_labels):
        chosen = faces[face_labels == label]
        used, inverse = np.unique(chosen, return_inverse=True)
        parts[int(label)] = (vertices[used], inverse.reshape(-1, 3), normals[used])
    return parts


# ------------------------------------------------------------------------------------ rendering

def render_views(scene, intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int, height: int, spp: int,
                 flash_offset: Sequence[float] = FLASH_OFFSET, seed: int = 0, progress: bool = False):
    """Yield ``(index, radiance (H, W, 3) float32, coverage (H, W) bool)`` for K cameras
    (``intrinsics (K, 3, 3)``, ``world_to_camera (K, 4, 4)``), each lit by its own flash."""
    import mitsuba as mi
    from tqdm.auto import tqdm

    for index in tqdm(range(len(world_to_camera)), desc="mitsuba", disable=not progress, leave=False):
        set_point_light(scene, flash_world_position(world_to_camera[index], flash_offset))
        sensor = mi.load_dict(sensor_dict(intrinsics[index], world_to_camera[index], width, height, spp))
        centres = mi.load_dict(sensor_dict(intrinsics[index], world_to_camera[index], width, height, 1, jitter=False))
        yield index, render_radiance(scene, sensor, seed * 100_003 + index), render_coverage(scene, centres)


def write_views(directory: Path, names: Sequence[str], images: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int, height: int) -> None:
    """``images/NAME.exr``, ``masks/NAME.png`` and ``sparse/0/`` for views ``names``."""
    from svflash.io.colmap import write_model
    from svflash.io.images import write_exr, write_png

    for name, image, mask in zip(names, images, masks):
        write_exr(directory / "images" / f"{name}.exr", image)
        write_png(directory / "masks" / f"{name}.png", mask.astype(float), srgb=False)
    write_model(directory / "sparse" / "0", [f"{name}.exr" for name in names], intrinsics, world_to_camera,
                width, height)


def write_capture_files(directory: Path, intensity: float, flash_offset: Sequence[float] = FLASH_OFFSET) -> None:
    """``flash.yaml`` and ``capture.yaml`` (metres, linear)."""
    import yaml

    directory.mkdir(parents=True, exist_ok=True)
    (directory / "flash.yaml").write_text(yaml.safe_dump({"position": [float(v) for v in flash_offset],
                                                          "intensity": [float(intensity)] * 3}))
    (directory / "capture.yaml").write_text(yaml.safe_dump({"units": "m", "colour_space": "linear"}))


def radiance_statistics(images: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> dict:
    """Percentiles (1, 5, 50, 95, 99, max) of radiance samples (H, W, 3 images) inside the (H, W) masks, the
    fraction of masked pixels with a channel at or above 1 (clipped in an 8/16-bit photo) and the fraction
    of samples in [0.05, 0.8]."""
    values = np.concatenate([image[mask].ravel() for image, mask in zip(images, masks)]) if images else np.zeros(1)
    pixels = np.concatenate([image[mask].max(-1) for image, mask in zip(images, masks)]) if images else np.zeros(1)
    if values.size == 0:
        values = pixels = np.zeros(1)
    levels = (1, 5, 50, 95, 99)
    stats = {f"p{q}": float(v) for q, v in zip(levels, np.percentile(values, levels))}
    stats["max"] = float(values.max())
    stats["clipped_fraction"] = float((pixels >= 1.0).mean())
    stats["fraction_in_0.05_0.8"] = float(((values >= 0.05) & (values <= 0.8)).mean())
    return stats


def render_capture(out, mesh: str = "bumpy_sphere", photos: int = 24, resolution: int = 256, spp: int = 64,
                   materials: int = 3, seed: int = 0, relief: float = 0.0, variant: str = "scalar_rgb",
                   progress: bool = True, test_photos: int = 0, label_cells: int = 0) -> dict:
    """Render a capture with Mitsuba into ``out`` (see the module docstring); returns a summary dict."""
    import torch

    from svflash.io.result import save_mesh
    from svflash.synth import orbit_cameras, view_names

    if photos < 1 or resolution < 1 or spp < 1 or materials < 1 or test_photos < 0 or relief < 0:
        raise ValueError("photos, resolution, spp and materials must be positive; test_photos and relief >= 0")
    mi = use_variant(variant)
    start = time.perf_counter()
    out = Path(out)
    vertices, faces, normals = prepare_geometry(mesh, relief, seed)
    vertex_labels = material_labels(vertices, materials, seed, label_cells)
    face_labels = material_labels(vertices[faces].mean(axis=1), materials, seed, label_cells)
    material_list = random_materials(materials, seed)
    parts = split_by_label(vertices, faces, normals, face_labels)
    intensity = well_exposed_intensity()
    scene = build_scene([(*parts[label], roughplastic_bsdf(material_list[label])) for label in sorted(parts)],
                        intensity=[intensity] * 3)
    geometry_seconds = time.perf_counter() - start

    views = {"": orbit_cameras(photos, DISTANCE, resolution, FOV_DEGREES, seed)}
    if test_photos:
        views["test_views"] = orbit_cameras(test_photos, DISTANCE, resolution, FOV_DEGREES, seed + TEST_SEED_OFFSET)
    train_images, train_masks, render_seconds = [], [], 0.0
    for subdirectory, cameras in views.items():
        intrinsics = cameras.intrinsics.numpy()
        poses = cameras.world_to_camera.numpy()
        tick = time.perf_counter()
        images, masks = [], []
        view_seed = seed if not subdirectory else seed + TEST_SEED_OFFSET
        for _, image, mask in render_views(scene, intrinsics, poses, resolution, resolution, spp, seed=view_seed,
                                           progress=progress):
            images.append(image)
            masks.append(mask)
        if not subdirectory:
            render_seconds = time.perf_counter() - tick
            train_images, train_masks = images, masks
        directory = out / subdirectory if subdirectory else out
        write_views(directory, view_names(len(images)), images, masks, intrinsics, poses, resolution, resolution)
        write_capture_files(directory, intensity)

    vertices_t, faces_t = torch.as_tensor(vertices), torch.as_tensor(faces)
    save_mesh(out / "mesh.ply", vertices_t, faces_t)
    save_mesh(out / "ground_truth" / "mesh.ply", vertices_t, faces_t, normals=torch.as_tensor(normals))
    np.save(out / "ground_truth" / "labels.npy", vertex_labels)
    document = {"format": "svflash-mitsuba-materials", "version": 1, "renderer": f"mitsuba {mi.__version__}",
                "variant": variant, "integrator": {"type": "path", "max_depth": 2}, "spp": spp,
                "flash": {"type": "point", "position_camera_frame": list(FLASH_OFFSET),
                          "intensity_w_per_sr": [intensity] * 3},
                "labels": "labels.npy: per-vertex material label (faces were labelled at their centroids)",
                "materials": [dict(material, svflash_equivalent=svflash_equivalent(material))
                              for material in material_list]}
    (out / "ground_truth" / "materials.json").write_text(json.dumps(document, indent=1))
    total = time.perf_counter() - start
    return {"out": str(out), "mesh": mesh, "photos": photos, "test_photos": test_photos, "resolution": resolution,
            "spp": spp, "variant": variant, "materials": materials, "label_cells": label_cells,
            "relief_m": relief,
            "relief_wavelength_m": RELIEF_WAVELENGTH if relief > 0 else None,
            "vertices": int(len(vertices)), "faces": int(len(faces)), "intensity_w_per_sr": intensity,
            "seconds": total, "geometry_seconds": geometry_seconds, "render_seconds": render_seconds,
            "seconds_per_photo": render_seconds / photos, "cpu_count": os.cpu_count(),
            "radiance": radiance_statistics(train_images, train_masks),
            "coverage_fraction": float(np.mean([m.mean() for m in train_masks]))}


def summary_rows(summary: dict) -> List[Tuple[str, str]]:
    """Two-column rows of the summary table."""
    radiance = summary["radiance"]
    return [("photos (+ held out)", f"{summary['photos']} (+{summary['test_photos']})"),
            ("resolution, spp", f"{summary['resolution']}x{summary['resolution']}, {summary['spp']}"),
            ("variant", summary["variant"]),
            ("mesh vertices / faces", f"{summary['vertices']} / {summary['faces']}"),
            ("seconds total / per photo", f"{summary['seconds']:.1f} / {summary['seconds_per_photo']:.2f}"),
            ("flash intensity W/sr", f"{summary['intensity_w_per_sr']:.4f}"),
            ("radiance p1 / p50 / p99 / max",
             " / ".join(f"{radiance[k]:.3f}" for k in ("p1", "p50", "p99", "max"))),
            ("clipped fraction (>= 1)", f"{radiance['clipped_fraction']:.4f}"),
            ("radiance in [0.05, 0.8]", f"{radiance['fraction_in_0.05_0.8']:.3f}"),
            ("object coverage", f"{summary['coverage_fraction']:.3f}")]


def main(argv: Optional[Sequence[str]] = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--mesh", default="bumpy_sphere")
    parser.add_argument("--photos", type=int, default=24)
    parser.add_argument("--test-photos", type=int, default=0)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--materials", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--relief", type=float, default=0.0)
    parser.add_argument("--variant", default="scalar_rgb", choices=VARIANTS)
    parser.add_argument("--label-cells", type=int, default=0,
                        help="0: a few large material regions; N: a patchwork of N Voronoi cells SfM can match")
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv)
    summary = render_capture(args.out, mesh=args.mesh, photos=args.photos, resolution=args.resolution, spp=args.spp,
                             materials=args.materials, seed=args.seed, relief=args.relief, variant=args.variant,
                             test_photos=args.test_photos, label_cells=args.label_cells)
    rows = summary_rows(summary)
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
