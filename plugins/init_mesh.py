"""``init=mesh``: start from a user's mesh (PLY/OBJ) given in the capture's frame."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from svflash.config import value_range
from svflash.io.result import ResultError, load_mesh
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State
from svflash_plugins.mesh_options import mesh_path_option, subdivisions_option

DEFAULT_NAMES = ("mesh.ply", "mesh.obj")


def find_capture_mesh(capture: Capture, path: str) -> Path:
    """The mesh file to use: ``path`` (relative to the capture directory if not absolute),
    else ``mesh.ply`` / ``mesh.obj`` in the capture directory."""
    root = Path(capture.source) if capture.source else Path.cwd()
    if path:
        candidate = Path(path) if Path(path).is_absolute() else root / path
        if not candidate.is_file() and Path(path).is_file():
            candidate = Path(path)
        if not candidate.is_file():
            raise ResultError(f"init.path={path}: mesh file not found (looked at {candidate})")
        return candidate
    for name in DEFAULT_NAMES:
        if (root / name).is_file():
            return root / name
    raise ResultError(f"{root}: no mesh.ply or mesh.obj for init=mesh; set init.path=FILE "
                      "or choose another init (init=visual_hull)")


def midpoint_subdivide(vertices: np.ndarray, faces: np.ndarray, levels: int):
    import trimesh.remesh

    for _ in range(levels):
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    return vertices, faces


@register("init", "mesh")
class MeshInit(Stage):
    """Start from a mesh file in the capture's frame (default: the capture's mesh.ply)."""

    @dataclass
    class Config:
        path: str = mesh_path_option()
        subdivisions: int = subdivisions_option()
        target_vertices: int = value_range(0, 0, 10_000_000, help="remesh isotropically to about this many "
                                                                  "vertices (0: keep the mesh's)")

    outputs = ("vertices", "faces", "normals", "basis", "weights", "observations", "iteration", "info")

    def __call__(self, capture: Capture, state=None) -> State:
        path = find_capture_mesh(capture, self.cfg.path)
        mesh = load_mesh(path)
        vertices, faces = midpoint_subdivide(mesh["vertices"], mesh["faces"], self.cfg.subdivisions)
        if self.cfg.target_vertices:
            from svflash.geometry.surface import remesh

            vertices, faces = remesh(vertices, faces, self.cfg.target_vertices, "isotropic")
        return State(vertices=torch.as_tensor(vertices, dtype=capture.dtype, device=capture.device),
                     faces=torch.as_tensor(faces, dtype=torch.long, device=capture.device),
                     info={"init_mesh": str(path), "vertices": int(len(vertices)), "faces": int(len(faces))})
