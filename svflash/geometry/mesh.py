"""Mesh math: face and vertex normals, edge lengths, neighbour means on torch tensors; the
signed volume, outward orientation and largest connected piece of numpy triangle meshes."""
from __future__ import annotations

from typing import Tuple, overload

import numpy as np
import torch
from torch import Tensor


def safe_normalize(vectors: Tensor, eps: float = 1e-12) -> Tensor:
    """Unit vectors along ``vectors`` ``(..., 3)``; zero vectors stay zero."""
    return vectors / vectors.norm(dim=-1, keepdim=True).clamp_min(eps)


def face_normals(vertices: Tensor, faces: Tensor, unit: bool = True) -> Tensor:
    """``(F, 3)`` normals of the triangles (counter-clockwise = outward).

    Args:
        vertices: ``(P, 3)``.
        faces: ``(F, 3)`` long.
        unit: if False, the cross products are returned (length = twice the area).
    """
    corners = vertices[faces]
    cross = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], dim=-1)
    return safe_normalize(cross) if unit else cross


@overload
def vertex_normals(vertices: Tensor, faces: Tensor, eps: float = 1e-12) -> Tensor: ...


@overload
def vertex_normals(vertices: np.ndarray, faces: np.ndarray, eps: float = 1e-12) -> np.ndarray: ...


def vertex_normals(vertices, faces, eps: float = 1e-12):
    """``(P, 3)`` area-weighted unit vertex normals: at each vertex the sum of its faces' cross
    products (twice the face's area along its normal), divided by its length, or by ``eps``
    where shorter (so a vertex in no face gets zero).

    Tensors give a tensor (any device); numpy arrays give a numpy array computed with numpy,
    which matches the tensor result only to the last bit or two (``np.cross`` and
    ``np.linalg.norm`` round differently from torch). A numpy caller that needs the tensor
    result exactly passes tensors (``torch.as_tensor``) and converts back.
    """
    if isinstance(vertices, np.ndarray):
        corners = vertices[faces]
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals = np.zeros_like(vertices)
        for corner in range(3):
            np.add.at(normals, faces[:, corner], cross)
        return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), eps)
    weighted = face_normals(vertices, faces, unit=False)
    summed = torch.zeros_like(vertices)
    for corner in range(3):
        summed.index_add_(0, faces[:, corner], weighted)
    return safe_normalize(summed, eps)


def mean_edge_length(vertices: Tensor, faces: Tensor) -> float:
    """Mean length of the triangle edges (each edge counted once per face)."""
    corners = vertices[faces]
    edges = corners - corners.roll(1, dims=1)
    return float(edges.norm(dim=-1).mean())


def unique_edges(faces: Tensor) -> Tensor:
    """``(E, 2)`` long: the undirected edges of triangles ``faces`` ``(F, 3)``, each once, ``i < j``."""
    pairs = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    pairs = torch.sort(pairs, dim=1).values
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return torch.unique(pairs, dim=0) if len(pairs) else pairs.reshape(0, 2)


def neighbour_mean(values: Tensor, edges: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted mean of each vertex's neighbours' ``values`` ``(P, D)`` with vertex weights
    ``(P,)``; returns the means ``(P, D)`` (0 where no weight) and the weight sums ``(P,)``."""
    total = torch.zeros_like(values)
    mass = torch.zeros_like(weight)
    for source, target in ((edges[:, 0], edges[:, 1]), (edges[:, 1], edges[:, 0])):
        total.index_add_(0, target, values[source] * weight[source].unsqueeze(-1))
        mass.index_add_(0, target, weight[source])
    return total / mass.clamp_min(1e-300).unsqueeze(-1), mass


def fill_unobserved(values: Tensor, known: Tensor, faces: Tensor, max_rings: int = 10_000) -> Tensor:
    """``values`` ``(P, D)`` with the rows where bool ``known`` ``(P,)`` is False filled ring by
    ring from their known neighbours (each new ring takes the mean of the rings before it);
    rows no known vertex reaches keep their value."""
    values, known = values.clone(), known.clone()
    edges = unique_edges(faces)
    for _ in range(max_rings):
        if bool(known.all()):
            break
        means, mass = neighbour_mean(values, edges, known.to(values.dtype))
        reached = ~known & (mass > 0)
        if not bool(reached.any()):
            break
        values[reached] = means[reached]
        known = known | reached
    return values


# ----------------------------------------------------------------------------------------------
# numpy triangle meshes

def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed triangle mesh (positive when the faces point outward)."""
    corners = np.asarray(vertices, np.float64)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6.0)


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``faces`` with their winding flipped if the mesh's signed volume is negative."""
    faces = np.asarray(faces)
    return faces[:, ::-1].copy() if signed_volume(vertices, faces) < 0 else faces


def largest_piece(vertices: np.ndarray, faces: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The connected piece with the most faces (Poisson can leave small islands)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(vertices),) * 2)
    count, labels = connected_components(graph, directed=False)
    if count <= 1:
        return vertices, faces
    face_labels = labels[faces[:, 0]]
    keep = face_labels == np.bincount(face_labels).argmax()
    faces = faces[keep]
    used = np.unique(faces)
    remap = -np.ones(len(vertices), np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]
