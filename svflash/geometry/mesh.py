"""Mesh math on torch tensors: face and vertex normals, edge lengths."""
from __future__ import annotations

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


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """``(P, 3)`` area-weighted unit vertex normals."""
    weighted = face_normals(vertices, faces, unit=False)
    summed = torch.zeros_like(vertices)
    for corner in range(3):
        summed.index_add_(0, faces[:, corner], weighted)
    return safe_normalize(summed)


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
