"""Synthetic flash captures with known ground truth, in the capture directory format.

``make_capture`` renders a mesh with a ground-truth SVBRDF (B analytic GGX bases tabulated
into the package's basis form, spatially varying weights) from cameras on a sphere around
the object, each lit by its own flash, adds noise, optionally writes exposure brackets
with clipping, and writes ``ground_truth/`` (mesh.ply + basis.json) beside the capture.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

import numpy as np
import torch
import yaml

from svflash.config import CommandOptions, choices, output_path, switch, value_range
from svflash.geometry.mesh import vertex_normals
from svflash.types import Cameras, Capture, Flash, State

__all__ = ["SynthOptions", "procedural_mesh", "load_synth_mesh", "ground_truth_state", "orbit_cameras", "view_names",
           "make_capture", "PROCEDURAL_SHAPES"]

PROCEDURAL_SHAPES = ("sphere", "bumpy_sphere", "torus", "twisted_box")


@dataclass
class SynthOptions(CommandOptions):
    """Options of ``svflash synth`` (also its ``key=value`` arguments; ranges checked before any work;
    the common ``progress`` and ``json``: the summary of what was written)."""
    mesh: str = "bumpy_sphere"
    out: str = output_path("dir", "???")
    num_photos: int = value_range(24, 1, 100000)
    resolution: int = value_range(256, 8, 8192)
    num_basis: int = value_range(3, 1, 64)
    size: float = field(default=0.1, metadata={"positive": True})
    distance: float = field(default=0.35, metadata={"positive": True})
    fov_degrees: float = value_range(30.0, 1.0, 170.0)
    flash_offset: List[float] = field(default_factory=lambda: [0.02, 0.0, 0.0],
                                      metadata={"length": 3, "range": (None, None)})
    flash_intensity: float = field(default=0.06, metadata={"positive": True})
    noise: float = value_range(0.005, 0.0, None)
    exposures: List[float] = field(default_factory=lambda: [1.0], metadata={"positive": True, "min_length": 1})
    format: str = choices("exr", "png16", "png8")
    subdivisions: int = value_range(5, 0, 7)
    seed: int = 0
    half: bool = False
    overwrite: bool = switch(False, help="replace the capture or result already in out= (its images/, masks/, "
                                         "sparse/, ground_truth/ and mesh.ply); else refuse, and write nothing")

SYNTH_OUTPUTS = ("images", "masks", "sparse", "ground_truth", "mesh.ply", "flash.yaml", "capture.yaml")


def procedural_mesh(shape: str, subdivisions: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """A unit-radius procedural mesh: vertices ``(P, 3)`` and faces ``(F, 3)``."""
    import trimesh

    if shape in ("sphere", "bumpy_sphere"):
        mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
        vertices = np.asarray(mesh.vertices)
        if shape == "bumpy_sphere":
            x, y, z = vertices.T
            radius = 1.0 + 0.06 * np.sin(5 * x) * np.sin(5 * y) * np.sin(5 * z) + 0.03 * np.cos(9 * z)
            vertices = vertices * radius[:, None]
        return vertices, np.asarray(mesh.faces)
    if shape == "torus":
        mesh = trimesh.creation.torus(major_radius=0.7, minor_radius=0.3, major_sections=24 * subdivisions,
                                      minor_sections=12 * subdivisions)
        return np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if shape == "twisted_box":
        mesh = trimesh.creation.box(extents=(1.2, 1.2, 1.6))
        mesh = mesh.subdivide_to_size(0.05 * 2 ** (5 - subdivisions))
        vertices = np.asarray(mesh.vertices)
        angle = 0.6 * vertices[:, 2]
        c, s = np.cos(angle), np.sin(angle)
        vertices = np.stack([c * vertices[:, 0] - s * vertices[:, 1], s * vertices[:, 0] + c * vertices[:, 1],
                             vertices[:, 2]], axis=-1)
        return vertices, np.asarray(mesh.faces)
    raise ValueError(f"unknown procedural shape {shape!r}; choose one of {', '.join(PROCEDURAL_SHAPES)} "
                     "or give a mesh file path")


def load_synth_mesh(name: str, size: float, subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """A procedural shape or a mesh file, centred and scaled to diameter ``size``."""
    if name in PROCEDURAL_SHAPES:
        vertices, faces = procedural_mesh(name, subdivisions)
    else:
        from svflash.config import ConfigError
        from svflash.io.result import load_mesh
        if not Path(name).exists():
            raise ConfigError(f"mesh={name}: neither a built-in shape ({', '.join(PROCEDURAL_SHAPES)}) nor a mesh file")
        mesh = load_mesh(name)
        vertices, faces = mesh["vertices"], mesh["faces"]
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    radius = np.linalg.norm(vertices - centre, axis=1).max()
    return (vertices - centre) * (0.5 * size / radius), faces


def ground_truth_state(vertices: np.ndarray, faces: np.ndarray, num_basis: int, seed: int,
                       dtype=torch.float64) -> State:
    """A State with a random but plausible SVBRDF: GGX bases and smooth weights."""
    from svflash.brdf import make_basis

    generator = np.random.default_rng(seed)
    hue = generator.uniform(0, 1, size=num_basis)
    diffuse = 0.15 + 0.55 * np.stack([0.5 + 0.5 * np.cos(2 * np.pi * (hue + s)) for s in (0, 1 / 3, 2 / 3)], -1)
    specular = generator.uniform(0.05, 0.4, size=(num_basis, 1)) * np.ones((1, 3))
    roughness = np.geomspace(0.12, 0.45, num_basis) if num_basis > 1 else np.array([0.25])
    basis = make_basis(torch.as_tensor(diffuse, dtype=dtype), torch.as_tensor(specular, dtype=dtype),
                       torch.as_tensor(roughness, dtype=dtype))
    points = vertices / np.abs(vertices).max()
    frequencies = generator.normal(size=(num_basis, 3)) * 3.0
    phases = generator.uniform(0, 2 * np.pi, size=num_basis)
    logits = 4.0 * np.sin(points @ frequencies.T + phases)
    weights = np.exp(logits - logits.max(1, keepdims=True))
    weights /= weights.sum(1, keepdims=True)
    vertices_t = torch.as_tensor(vertices, dtype=dtype)
    faces_t = torch.as_tensor(faces, dtype=torch.long)
    return State(vertices=vertices_t, faces=faces_t, normals=vertex_normals(vertices_t, faces_t), basis=basis,
                 weights=torch.as_tensor(weights, dtype=dtype))


def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera matrix of a camera at ``centre`` looking at ``target``."""
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = -rotation @ centre
    return pose


def orbit_cameras(count: int, distance: float, resolution: int, fov_degrees: float, seed: int) -> Cameras:
    """Hand-held-like cameras: a jittered Fibonacci sphere (no views from far below), random roll."""
    generator = np.random.default_rng(seed + 1)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    poses = []
    for k in range(count):
        z = 0.9 - 1.5 * (k + 0.5) / count
        radius = math.sqrt(max(0.0, 1 - z * z))
        theta = golden * k
        direction = np.array([radius * math.cos(theta), radius * math.sin(theta), z])
        direction += generator.normal(scale=0.03, size=3)
        direction /= np.linalg.norm(direction)
        centre = direction * distance * generator.uniform(0.95, 1.05)
        roll = generator.uniform(-0.3, 0.3)
        up = np.array([math.sin(roll), 0.0, math.cos(roll)])
        target = generator.normal(scale=0.003, size=3)
        poses.append(look_at(centre, target, up))
    focal = 0.5 * resolution / math.tan(math.radians(fov_degrees) / 2)
    intrinsics = np.array([[focal, 0, resolution / 2], [0, focal, resolution / 2], [0, 0, 1.0]])
    return Cameras(torch.as_tensor(np.repeat(intrinsics[None], count, 0)), torch.as_tensor(np.stack(poses)),
                   resolution, resolution)


def view_names(count: int) -> List[str]:
    """The photo stems of a synthetic capture: ``view_000``, ``view_001``, ..."""
    return [f"view_{k:03d}" for k in range(count)]


def _make_room(out: Path, overwrite: bool) -> None:
    """Refuse an ``out`` that holds a capture or a result (a mix of old and new photos would
    follow), unless ``overwrite``: then remove what a synthetic capture writes (``SYNTH_OUTPUTS``)."""
    import shutil

    from svflash.io.outputs import capture_folder_around, inputs_held_by, refuse_writing_over_inputs

    inside = capture_folder_around(out) is not None                  # never into a capture's images/ etc.
    if inside or not overwrite:
        refuse_writing_over_inputs(out, "out", or_else="" if inside else "pass overwrite=true to replace it")
        return
    if inputs_held_by(out) is None:
        return
    for name in SYNTH_OUTPUTS:
        target = out / name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()


def make_capture(options: SynthOptions, progress: bool = True) -> dict:
    """Write a synthetic capture to ``options.out``; returns a summary dict."""
    from svflash.config import validate_fields
    from svflash.io.colmap import write_model
    from svflash.io.images import write_exr, write_png
    from svflash.io.outputs import write_text_atomic
    from svflash.io.result import save_mesh, save_result
    from svflash.progress import progress_bar
    from svflash.render.rasterize import Rasterizer
    from svflash.render.shade import flash_light, render_view

    validate_fields(options)
    out = Path(options.out)
    _make_room(out, options.overwrite)
    vertices, faces = load_synth_mesh(options.mesh, options.size, options.subdivisions)
    state = ground_truth_state(vertices, faces, options.num_basis, options.seed)
    cameras = orbit_cameras(options.num_photos, options.distance, options.resolution, options.fov_degrees,
                            options.seed)
    count = options.num_photos
    flash = Flash(torch.tensor(options.flash_offset, dtype=torch.float64).expand(count, 3).clone(),
                  torch.full((count, 3), options.flash_intensity, dtype=torch.float64))
    names = view_names(count)
    blank = torch.zeros(count, 3, options.resolution, options.resolution, dtype=torch.float64)
    capture = Capture(names=tuple(names), photos=blank, masks=blank[:, 0] > 0, cameras=cameras, flash=flash,
                      train=torch.ones(count, dtype=torch.bool), units="m")
    generator = torch.Generator().manual_seed(options.seed + 2)
    exposures = sorted(options.exposures, reverse=True)
    suffix = ".exr" if options.format == "exr" else ".png"
    file_names, exposure_of, brackets = [], {}, {}
    clipped = 0.0
    with Rasterizer(state.vertices, state.faces, options.resolution, options.resolution) as raster:
        for k in progress_bar(range(count), "rendering synthetic photos", progress, leave=True):
            image, covered = render_view(state, cameras.intrinsics[k], cameras.world_to_camera[k],
                                         options.resolution, options.resolution, flash_light(capture, k),
                                         rasterizer=raster)
            noise = torch.randn(image.shape, generator=generator, dtype=image.dtype)
            noisy = (image + options.noise * image.clamp_min(0).sqrt() * noise).clamp_min(0.0)
            photo = noisy.permute(1, 2, 0).numpy()
            write_png(out / "masks" / f"{names[k]}.png", covered.numpy().astype(np.float64), srgb=False)
            members = []
            for e, exposure in enumerate(exposures):
                name = f"{names[k]}{suffix}" if len(exposures) == 1 else f"{names[k]}_e{e}{suffix}"
                members.append(name)
                exposure_of[name] = float(exposure)
                exposed = photo * exposure
                clipped = max(clipped, float((exposed.max(-1) >= 1.0).mean()))
                if options.format == "exr":
                    data = exposed.astype(np.float16 if options.half else np.float32)
                    write_exr(out / "images" / name, data)
                else:
                    write_png(out / "images" / name, exposed, srgb=options.format == "png8",
                              bits=16 if options.format == "png16" else 8)
            file_names.append(members[0])
            if len(members) > 1:
                brackets[names[k]] = members
    write_model(out / "sparse" / "0", file_names, cameras.intrinsics.numpy(), cameras.world_to_camera.numpy(),
                options.resolution, options.resolution)
    write_text_atomic(out / "flash.yaml", yaml.safe_dump({"position": [float(v) for v in options.flash_offset],
                                                    "intensity": [float(options.flash_intensity)] * 3}))
    capture_yaml = {"units": "m", "colour_space": "srgb" if options.format == "png8" else "linear"}
    if len(exposures) > 1 or exposures[0] != 1.0:
        capture_yaml["exposures"] = exposure_of
    if brackets:
        capture_yaml["brackets"] = brackets
    write_text_atomic(out / "capture.yaml", yaml.safe_dump(capture_yaml))
    save_mesh(out / "mesh.ply", state.vertices, state.faces)  # the given mesh for init=mesh
    save_result(out / "ground_truth", state)
    return {"out": str(out), "photos": count, "vertices": int(len(vertices)), "faces": int(len(faces)),
            "num_basis": options.num_basis, "max_clipped_fraction": clipped, "format": options.format,
            "exposures": exposures}
