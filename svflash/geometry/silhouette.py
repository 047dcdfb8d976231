"""Silhouette consistency: a uniform offset of the mesh along its normals that makes its
rendered silhouettes cover as much as the masks do.

Normals cannot see a uniform offset (a sphere grown by ε has the same normals), yet the
start mesh has one: the visual hull's smoothing, Poisson at depth 7 and remeshing shrink a
convex object (on the 10 cm sphere of benchmarks/geometry.py by 0.02 mm on average, 40% of
its mean distance to the truth), and the normal-driven geometry steps keep it. The masks do
see it: with the mesh covering A_mesh pixels of a photo whose mask covers A_mask, and N
boundary pixels, the mean outward offset of its outline is about (A_mask − A_mesh) / N pixels,
i.e. that times z / f in scene units at the object's depth z. The offset is the median over
the photos, applied along the area-weighted vertex normals, re-measured a few times (the
pixel-count perimeter is only proportional to the true length, so a few fixed-point steps
settle it). Silhouettes constrain only the outline, so this corrects the uniform part and
nothing else.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
from torch import Tensor

__all__ = ["informative_masks", "silhouette_offset", "fit_silhouettes", "silhouette_step"]


def informative_masks(masks: Tensor) -> bool:
    """Whether ``masks`` ``(K, H, W)`` separate object from background in most photos."""
    covered = masks.flatten(1).float().mean(1)
    return bool(((covered > 0.0) & (covered < 0.99)).float().mean() > 0.5)


def _boundary_pixels(covered: np.ndarray) -> int:
    inner = covered.copy()
    inner[1:, :] &= covered[:-1, :]
    inner[:-1, :] &= covered[1:, :]
    inner[:, 1:] &= covered[:, :-1]
    inner[:, :-1] &= covered[:, 1:]
    return int((covered & ~inner).sum())


def silhouette_offset(vertices: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                      views: int = 16) -> Tuple[float, int]:
    """Median over up to ``views`` evenly spaced photos of the outward offset (scene units)
    that would make the mesh's silhouette cover the mask's area; and the photos used.

    ``vertices`` ``(P, 3)``, ``faces`` ``(F, 3)``, ``masks`` ``(K, H, W)`` bool,
    ``intrinsics`` ``(K, 3, 3)``, ``world_to_camera`` ``(K, 4, 4)``.
    """
    from svflash.render.rasterize import Rasterizer

    count, height, width = masks.shape
    chosen = np.unique(np.linspace(0, count - 1, min(views, count)).round().astype(int))
    centre = vertices.detach().double().mean(0).cpu().numpy()
    offsets = []
    with Rasterizer(vertices.detach().cpu(), faces.cpu(), width, height, face_ids=False) as raster:
        for k in chosen:
            depth = raster.depth(intrinsics[k], world_to_camera[k])
            covered = depth > 0
            boundary = _boundary_pixels(covered)
            mask = masks[k].cpu().numpy().astype(bool)
            if boundary == 0 or covered.all() or not mask.any():
                continue
            pose = world_to_camera[k].detach().double().cpu().numpy()
            z = float((pose[:3, :3] @ centre + pose[:3, 3])[2])
            focal = float(intrinsics[k, 0, 0] + intrinsics[k, 1, 1]) / 2
            offsets.append((int(mask.sum()) - int(covered.sum())) / boundary * z / focal)
    return (float(np.median(offsets)) if offsets else 0.0), len(offsets)


def fit_silhouettes(vertices: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                    iterations: int = 3, views: int = 16, max_offset: float = float("inf")) -> Tuple[Tensor, dict]:
    """``vertices`` moved along their normals by the silhouette offset, re-measured
    ``iterations`` times; total offset clamped to ``max_offset``. Returns the new vertices and
    ``{"silhouette_offset": total, "silhouette_views": n}``."""
    from svflash.geometry.mesh import vertex_normals

    normals = vertex_normals(vertices, faces)
    total, used = 0.0, 0
    for _ in range(iterations):
        step, used = silhouette_offset(vertices + total * normals, faces, masks, intrinsics, world_to_camera, views)
        total = float(np.clip(total + step, -max_offset, max_offset))
        if used == 0:
            break
    return vertices + total * normals, {"silhouette_offset": total, "silhouette_views": used}


def silhouette_step(vertices: Tensor, faces: Tensor, capture, enabled: bool = True) -> Tuple[Tensor, dict]:
    """The geometry stages' last step: ``fit_silhouettes`` on the capture's (training) photos
    when ``enabled`` and the masks are informative, the offset clamped to two mean edge
    lengths; else the vertices unchanged. Returns vertices and facts for the log."""
    from svflash.geometry.mesh import mean_edge_length

    if not enabled or capture.masks is None or not informative_masks(capture.masks):
        return vertices, {"silhouette_offset": 0.0, "silhouette_views": 0}
    return fit_silhouettes(vertices, faces, capture.masks, capture.cameras.intrinsics,
                           capture.cameras.world_to_camera, max_offset=2.0 * mean_edge_length(vertices, faces))
