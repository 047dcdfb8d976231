"""The start mesh of the paper's recipe: a coarse screened Poisson surface of oriented points
(a visual hull's vertices or MVS points), its largest piece oriented outward, refined to the
working size.

- ``poisson_refine(vertices, faces, depth, target_vertices, method)`` -> the start mesh of a surface
- ``poisson_start_mesh(points, normals, depth, target_vertices, method)`` -> that of oriented points
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

from svflash.geometry.mesh import largest_piece, orient_outward, vertex_normals
from svflash.geometry.surface import REMESH_METHODS, remesh, screened_poisson

__all__ = ["REFINE_METHODS", "poisson_refine", "poisson_start_mesh"]

REFINE_METHODS = REMESH_METHODS


def poisson_refine(vertices: np.ndarray, faces: np.ndarray, depth: int = 7, target_vertices: int = 40000,
                   method: str = "isotropic", screening: float = 4.0, iterations: int = 6,
                   threads: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """The paper's start mesh: a coarse screened Poisson surface, refined to the working size.

    Args:
        vertices, faces: an outward-oriented surface (e.g. ``svflash.geometry.visual_hull.hull_surface``); its vertices
            with their area-weighted normals are Poisson's oriented points.
        depth: Poisson octree depth (0 skips Poisson and refines the input itself).
        target_vertices: about how many vertices the result should have (0: as Poisson gives).
        method: ``isotropic`` (pymeshlab explicit isotropic remeshing to the edge length of
            ``target_vertices``, up or down), ``loop`` / ``midpoint`` (subdivision, only up,
            levels chosen to come closest to the target), ``none``.
        screening: Poisson's screening weight (pymeshlab ``pointweight``).
        threads: Poisson threads (1 keeps the result bit-for-bit reproducible).
    Returns:
        float64 vertices and int64 faces of one closed, outward-oriented mesh.
    """
    if method not in REFINE_METHODS:
        raise ValueError(f"method={method!r}; choose one of {', '.join(REFINE_METHODS)}")
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if depth > 0:
        return poisson_start_mesh(vertices, vertex_normals(vertices, faces, eps=1e-300), depth, target_vertices, method,
                                  screening, iterations, threads)
    return _refined(vertices, faces, target_vertices, method, iterations)


def poisson_start_mesh(points: np.ndarray, normals: np.ndarray, depth: int = 7, target_vertices: int = 40000,
                       method: str = "isotropic", screening: float = 4.0, iterations: int = 6,
                       threads: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """METHOD.md's start mesh from oriented points ``(N, 3), (N, 3)`` (a hull's vertices or MVS
    points): screened Poisson at ``depth``, its largest piece oriented outward, refined to about
    ``target_vertices`` by ``method`` (as in ``poisson_refine``). Empty faces if Poisson made none."""
    vertices, faces, _ = screened_poisson(points, normals, int(depth), float(screening), threads=int(threads))
    vertices, faces = largest_piece(vertices, faces)
    return _refined(vertices, orient_outward(vertices, faces), target_vertices, method, iterations)


def _refined(vertices: np.ndarray, faces: np.ndarray, target_vertices: int, method: str,
             iterations: int) -> Tuple[np.ndarray, np.ndarray]:
    if method == "none" or target_vertices <= 0 or len(faces) == 0:
        return vertices, faces
    vertices, faces = remesh(vertices, faces, target_vertices, method, iterations)
    return vertices, orient_outward(vertices, faces)
