"""Surface reconstruction and comparison with pymeshlab; per-vertex field transfer.

- ``screened_poisson``: oriented points (positions + normals) -> watertight mesh
  (Kazhdan & Hoppe 2013, pymeshlab), with the reconstruction density per vertex;
- ``trim_low_density``: drop surface that no input point supports;
- ``closest_point_transfer``: carry per-vertex fields of one mesh onto another's vertices by
  barycentric interpolation at the closest surface point;
- ``hausdorff``: mean / max / RMS distance from one mesh's vertices to another's surface.
"""
from __future__ import annotations

import math
from typing import Dict

import numpy as np

__all__ = ["screened_poisson", "trim_low_density", "remesh", "closest_point_transfer", "hausdorff", "REMESH_METHODS"]

REMESH_METHODS = ("isotropic", "loop", "midpoint", "none")


def screened_poisson(points: np.ndarray, normals: np.ndarray, depth: int = 9, screening: float = 1.0,
                     samples_per_node: float = 1.5, threads: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Screened Poisson surface of oriented points.

    Args:
        points, normals: ``(P, 3)``; normals need not be unit (they are normalised).
        depth: octree depth (9-10 for a working mesh, 7 for a coarse start).
        screening: the screening weight α (pymeshlab ``pointweight``): how strongly the
            surface is held to the input positions against the normals' gradient field.
    Returns:
        vertices ``(V, 3)``, faces ``(F, 3)`` and per-vertex density ``(V,)``.
    """
    import pymeshlab

    unit = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, np.float64),
                                     v_normals_matrix=np.asarray(unit, np.float64)))
    mesh_set.generate_surface_reconstruction_screened_poisson(depth=depth, pointweight=screening,
                                                              samplespernode=samples_per_node, preclean=True,
                                                              threads=threads)
    result = mesh_set.current_mesh()
    vertices = np.asarray(result.vertex_matrix(), np.float64)
    faces = np.asarray(result.face_matrix(), np.int64)
    density = np.asarray(result.vertex_scalar_array(), np.float64) if result.has_vertex_scalar() \
        else np.ones(len(vertices))
    return vertices, faces, density


def trim_low_density(vertices: np.ndarray, faces: np.ndarray, density: np.ndarray,
                     relative_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Remove faces with a vertex of density below ``relative_threshold`` × median density,
    then unused vertices. Returns the trimmed ``(vertices, faces)``."""
    if relative_threshold <= 0:
        return vertices, faces
    keep_vertex = density >= relative_threshold * np.median(density)
    kept_faces = faces[keep_vertex[faces].all(axis=1)]
    used = np.unique(kept_faces)
    remap = -np.ones(len(vertices), np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[kept_faces]


def remesh(vertices: np.ndarray, faces: np.ndarray, target_vertices: int, method: str = "isotropic",
           iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A mesh of about ``target_vertices`` vertices on the same surface (pymeshlab).

    ``isotropic``: explicit isotropic remeshing to the edge length that many vertices of
    equilateral triangles would have (up or down; vertices are projected back onto the input
    surface); ``loop`` / ``midpoint``: subdivision, only up, levels chosen to come closest to
    the target in log scale; ``none``: unchanged. Returns float64 vertices, int64 faces.
    """
    import pymeshlab

    if method not in REMESH_METHODS:
        raise ValueError(f"method={method!r}; choose one of {', '.join(REMESH_METHODS)}")
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if method == "none" or target_vertices <= 0 or len(faces) == 0:
        return vertices, faces
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
    if method == "isotropic":
        corners = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]),
                                    axis=1).sum()
        # a closed mesh of equilateral triangles of edge e has ~ 2 A / (sqrt(3) e^2) vertices
        edge = math.sqrt(2.0 * area / (math.sqrt(3.0) * target_vertices))
        mesh_set.meshing_isotropic_explicit_remeshing(iterations=int(iterations),
                                                      targetlen=pymeshlab.PureValue(edge),
                                                      maxsurfdist=pymeshlab.PureValue(edge))
    else:
        levels = 0
        while len(vertices) * 4 ** (levels + 1) <= target_vertices * 2:   # nearest in log scale
            levels += 1
        if levels:
            name = "meshing_surface_subdivision_loop" if method == "loop" else "meshing_surface_subdivision_midpoint"
            getattr(mesh_set, name)(iterations=levels, threshold=pymeshlab.PercentageValue(0))
    result = mesh_set.current_mesh()
    vertices = np.asarray(result.vertex_matrix(), np.float64)
    faces = np.asarray(result.face_matrix(), np.int64)
    return vertices, faces


def closest_point_transfer(source_vertices: np.ndarray, source_faces: np.ndarray,
                           fields: Dict[str, np.ndarray], targets: np.ndarray) -> Dict[str, np.ndarray]:
    """Per-vertex fields of the source mesh, at the closest source surface point of each target.

    Args:
        source_vertices ``(P, 3)``, source_faces ``(F, 3)``, fields name -> ``(P, D)``,
        targets ``(Q, 3)``.
    Returns:
        name -> ``(Q, D)`` barycentric interpolation of the field on the closest triangle.
    """
    import trimesh

    mesh = trimesh.Trimesh(source_vertices, source_faces, process=False)
    closest, _, triangle = trimesh.proximity.closest_point(mesh, targets)
    corners = mesh.triangles[triangle]
    bary = trimesh.triangles.points_to_barycentric(corners, closest)
    bary = np.clip(bary, 0.0, None)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    out = {}
    for name, values in fields.items():
        corner_values = values[source_faces[triangle]]  # (Q, 3, D)
        out[name] = (corner_values * bary[:, :, None]).sum(axis=1)
    return out


def hausdorff(sampled_vertices: np.ndarray, sampled_faces: np.ndarray, target_vertices: np.ndarray,
              target_faces: np.ndarray) -> Dict[str, float]:
    """Distances from the first mesh's vertices to the second mesh's surface (pymeshlab
    ``get_hausdorff_distance``): ``mean``, ``max``, ``rms``, ``min``."""
    import pymeshlab

    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(np.asarray(sampled_vertices, np.float64), np.asarray(sampled_faces, np.int32)))
    mesh_set.add_mesh(pymeshlab.Mesh(np.asarray(target_vertices, np.float64), np.asarray(target_faces, np.int32)))
    extent = float(np.linalg.norm(np.ptp(np.concatenate([sampled_vertices, target_vertices]), axis=0)))
    result = mesh_set.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplevert=True, sampleface=False,
                                             samplenum=len(sampled_vertices),
                                             maxdist=pymeshlab.PureValue(extent))
    return {key: float(result[key]) for key in ("mean", "max", "RMS", "min")}
