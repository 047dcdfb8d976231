"""Baking per-vertex fields into atlas textures.

Faces are rasterised in UV space by a vectorised numpy triangle fill (no library here fills
float attributes in UV space: pyrender's colour passes are 8-bit): a texel belongs to the
face that contains its centre, and takes the barycentric interpolation of the face's corner
values. Texels outside every chart are then filled, ``dilation`` rings deep, with the mean of
their filled 8-neighbours, so bilinear and mip-mapped lookups near chart edges do not bleed
the background in.

Tangent frames follow glTF: the tangent points along +u, the bitangent ``cross(n, t)·w``
along the image's up (−v, glTF's normal-map +Y), and a tangent-space normal map stores the
shading normal in the frame a renderer rebuilds from the interpolated vertex normal, tangent
and bitangent (the inverse of ``normalize(TBN · n_ts)``).
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = ["rasterize_uv", "interpolate", "dilate", "vertex_tangents", "tangent_space", "CHUNK_TEXELS"]

CHUNK_TEXELS = 1 << 22  # candidate texels per batch of faces


def _face_boxes(corners: np.ndarray, width: int, height: int):
    """Texel index ranges ``(F,)`` x0, x1, y0, y1 (inclusive) of the centres each face may hold."""
    low = np.ceil(corners.min(axis=1) - 1e-9).astype(np.int64)
    high = np.floor(corners.max(axis=1) + 1e-9).astype(np.int64)
    x0, y0 = np.maximum(low[:, 0], 0), np.maximum(low[:, 1], 0)
    x1, y1 = np.minimum(high[:, 0], width - 1), np.minimum(high[:, 1], height - 1)
    return x0, x1, y0, y1


def _fill_faces(corners: np.ndarray, face_ids: np.ndarray, width: int, height: int, face_map: np.ndarray,
                bary_map: np.ndarray) -> None:
    """Write the texels whose centres lie in the given faces (corners ``(n, 3, 2)`` in texel
    units, centres at integers) into ``face_map (H, W)`` and ``bary_map (H, W, 3)``."""
    x0, x1, y0, y1 = _face_boxes(corners, width, height)
    box_width = np.maximum(x1 - x0 + 1, 0)
    counts = box_width * np.maximum(y1 - y0 + 1, 0)
    owner = np.repeat(np.arange(len(corners)), counts)
    if len(owner) == 0:
        return
    offset = np.arange(len(owner)) - np.repeat(np.cumsum(counts) - counts, counts)
    xs = x0[owner] + offset % box_width[owner]
    ys = y0[owner] + offset // box_width[owner]
    a, b, c = (corners[owner, k] for k in range(3))
    point = np.stack([xs, ys], axis=-1).astype(np.float64)

    def edge(p, q, r):  # twice the signed area of (p, q, r)
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])

    area = edge(a, b, c)
    safe = np.where(np.abs(area) > 1e-20, area, 1.0)
    bary = np.stack([edge(b, c, point), edge(c, a, point), edge(a, b, point)], axis=-1) / safe[:, None]
    inside = (np.abs(area) > 1e-20) & (bary >= -1e-9).all(axis=-1)
    face_map[ys[inside], xs[inside]] = face_ids[owner[inside]]
    bary_map[ys[inside], xs[inside]] = np.clip(bary[inside], 0.0, 1.0)


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, width: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
    """Which face covers each texel centre, and where.

    Args:
        uvs: ``(V, 2)`` in [0, 1] (glTF convention, v down); faces: ``(F, 3)``.
    Returns:
        face index ``(H, W)`` int64 (-1 = no face) and barycentrics ``(H, W, 3)`` float64.
    """
    corners = uvs[faces] * np.array([width, height], np.float64) - 0.5  # texel centres at integers
    face_map = np.full((height, width), -1, np.int64)
    bary_map = np.zeros((height, width, 3), np.float64)
    x0, x1, y0, y1 = _face_boxes(corners, width, height)
    counts = np.maximum(x1 - x0 + 1, 0) * np.maximum(y1 - y0 + 1, 0)
    start = 0
    cumulative = np.cumsum(counts)
    while start < len(faces):
        stop = int(np.searchsorted(cumulative, (cumulative[start - 1] if start else 0) + CHUNK_TEXELS, "right"))
        stop = max(stop, start + 1)
        ids = np.arange(start, min(stop, len(faces)))
        _fill_faces(corners[ids], ids, width, height, face_map, bary_map)
        start = stop
    return face_map, bary_map


def interpolate(values: np.ndarray, faces: np.ndarray, face_map: np.ndarray, bary_map: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex ``values (V, K)`` -> ``(H, W, K)`` (0 off charts)."""
    image = np.zeros(face_map.shape + values.shape[1:], np.float64)
    covered = face_map >= 0
    corner_ids = faces[face_map[covered]]  # (n, 3)
    bary = bary_map[covered]
    image[covered] = sum(bary[:, k, None] * values[corner_ids[:, k]] for k in range(3))
    return image


def dilate(image: np.ndarray, covered: np.ndarray, texels: int) -> np.ndarray:
    """Fill ``texels`` rings of uncovered texels around ``covered (H, W)`` in ``image (H, W, K)``
    with the mean of their covered 8-neighbours."""
    from scipy.ndimage import convolve

    image = image.copy()
    covered = covered.copy()
    kernel = np.ones((3, 3))
    for _ in range(texels):
        count = convolve(covered.astype(np.float64), kernel, mode="constant")
        grow = (~covered) & (count > 0)
        if not grow.any():
            break
        rows, columns = np.nonzero(grow)
        total = np.zeros((len(rows),) + image.shape[2:])
        for dy in (-1, 0, 1):  # sum the covered 8-neighbours of the growing texels only
            for dx in (-1, 0, 1):
                y = np.clip(rows + dy, 0, image.shape[0] - 1)
                x = np.clip(columns + dx, 0, image.shape[1] - 1)
                inside = (rows + dy == y) & (columns + dx == x) & covered[y, x]
                total += np.where(inside[:, None], image[y, x], 0.0)
        image[rows, columns] = total / count[rows, columns, None]
        covered |= grow
    return image


def _normalize(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-20)


def vertex_tangents(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """glTF vertex tangents ``(V, 4)``: xyz unit, orthogonal to ``normals (V, 3)``, along +u;
    w = ±1 so that ``cross(n, t)·w`` points up the image (−v).

    Per face ``t = ∂p/∂u`` and ``b = ∂p/∂(1 - v)`` from the UV derivatives (weighted by the
    face's size), summed at the vertices, then Gram-Schmidt against the normal.
    """
    up_uvs = np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], axis=-1)
    p0, p1, p2 = (vertices[faces[:, k]] for k in range(3))
    t0, t1, t2 = (up_uvs[faces[:, k]] for k in range(3))
    edge1, edge2 = p1 - p0, p2 - p0
    duv1, duv2 = t1 - t0, t2 - t0
    determinant = duv1[:, 0] * duv2[:, 1] - duv2[:, 0] * duv1[:, 1]
    sign = np.where(determinant < 0, -1.0, 1.0)  # keep the face's magnitude (area weighting)
    face_tangent = (edge1 * duv2[:, 1:2] - edge2 * duv1[:, 1:2]) * sign[:, None]
    face_bitangent = (edge2 * duv1[:, 0:1] - edge1 * duv2[:, 0:1]) * sign[:, None]
    tangent = np.zeros_like(vertices)
    bitangent = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(tangent, faces[:, k], face_tangent)
        np.add.at(bitangent, faces[:, k], face_bitangent)
    normals = _normalize(normals)
    tangent = tangent - normals * (normals * tangent).sum(-1, keepdims=True)
    fallback = np.cross(normals, np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    degenerate = np.linalg.norm(tangent, axis=-1) < 1e-12
    tangent = _normalize(np.where(degenerate[:, None], fallback, tangent))
    handedness = np.where((np.cross(normals, tangent) * bitangent).sum(-1) < 0, -1.0, 1.0)
    return np.concatenate([tangent, handedness[:, None]], axis=-1)


def tangent_space(shading: np.ndarray, normal: np.ndarray, tangent: np.ndarray, bitangent: np.ndarray) -> np.ndarray:
    """Tangent-space unit normals ``(N, 3)`` with ``normalize(T t + B b + N n) = shading``.

    Args:
        shading: ``(N, 3)`` target normals; normal, tangent, bitangent: ``(N, 3)`` the
            renderer's interpolated frame (normalised here, not re-orthogonalised).
    """
    frame = np.stack([_normalize(tangent), _normalize(bitangent), _normalize(normal)], axis=-1)  # columns
    solved = np.linalg.solve(frame, _normalize(shading)[..., None])[..., 0]
    solved = _normalize(solved)
    return np.where(solved[:, 2:3] < 0, _normalize(solved * [1.0, 1.0, 0.0] + [0, 0, 1e-3]), solved)
