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
