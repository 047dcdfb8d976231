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

__all__ = ["separating_masks", "informative_masks", "silhouette_offset", "fit_silhouettes", "silhouette_step",
           "uncovered_mask_pixels", "restore_lost_coverage", "points_outside_masks", "contour_faces_beside",
           "cover_mask_edges", "pixel_footprint", "cover_step", "covered_state"]


def separating_masks(masks: Tensor) -> Tensor:
    """``(K,)`` bool: the photos whose mask ``(K, H, W)`` separates object from background
    (neither empty nor 99 % object), from pixel counts (no float copy of the masks)."""
    covered = masks.flatten(1).sum(1, dtype=torch.float64) / max(masks[0].numel(), 1)
    return (covered > 0.0) & (covered < 0.99)


def informative_masks(masks: Tensor) -> bool:
    """Whether ``masks`` ``(K, H, W)`` separate object from background in most photos."""
    return bool(2 * int(separating_masks(masks).sum()) > len(masks))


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


def pixel_footprint(vertices: Tensor, cameras) -> float:
    """The mean size of a pixel on the object (scene units): the cameras' mean distance to the
    centre of ``vertices`` ``(P, 3)`` over their mean focal length (``cameras``: a ``Cameras``)."""
    centre = vertices.detach().mean(0)
    distance = (cameras.centres.to(centre) - centre).norm(dim=-1).mean()
    return float(distance / cameras.intrinsics[:, 0, 0].to(centre).mean())


def cover_step(vertices: Tensor, faces: Tensor, capture, rounds: int, step_pixels: float) -> Tuple[Tensor, dict]:
    """A geometry stage's silhouette cover: :func:`cover_mask_edges` on the capture's (training)
    photos with steps of ``step_pixels`` pixel footprints (:func:`pixel_footprint`), when
    ``rounds`` > 0 and the masks are informative; else the vertices unchanged. Returns vertices
    and facts for the log."""
    if rounds <= 0 or capture.masks is None or not informative_masks(capture.masks):
        return vertices, {"cover_moved": 0}
    step = step_pixels * pixel_footprint(vertices, capture.cameras)
    return cover_mask_edges(vertices, faces, capture.masks, capture.cameras.intrinsics,
                            capture.cameras.world_to_camera, step, rounds=rounds)


def covered_state(capture, state, rounds: int, step_pixels: float):
    """``state`` (a ``State``) with its mesh's silhouettes covering the masks of ``capture``
    (:func:`cover_step`), its ``info`` the cover's facts; ``state`` itself when nothing moved."""
    vertices, facts = cover_step(state.vertices, state.faces, capture, rounds, step_pixels)
    return state if not facts.get("cover_moved") else state.replace(vertices=vertices, info=facts)


def uncovered_mask_pixels(vertices: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor,
                          world_to_camera: Tensor, platform: str = "auto") -> list:
    """Per photo the flat pixel indices (``(n_k,)`` numpy int64, row-major) inside the mask
    that the mesh does not cover (no surface at the pixel's centre).

    ``vertices`` ``(P, 3)``, ``faces`` ``(F, 3)``, ``masks`` ``(K, H, W)`` bool,
    ``intrinsics`` ``(K, 3, 3)``, ``world_to_camera`` ``(K, 4, 4)``.
    """
    from svflash.render.rasterize import Rasterizer

    count, height, width = masks.shape
    uncovered = []
    with Rasterizer(vertices.detach().cpu(), faces.cpu(), width, height, platform, face_ids=False) as raster:
        for k in range(count):
            covered = raster.depth(intrinsics[k], world_to_camera[k]) > 0
            mask = masks[k].cpu().numpy().astype(bool)
            uncovered.append(np.flatnonzero(mask & ~covered))
    return uncovered


def restore_lost_coverage(before: Tensor, after: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor,
                          world_to_camera: Tensor, rounds: int = 3, platform: str = "auto") -> Tuple[Tensor, dict]:
    """``after`` ``(P, 3)`` with the vertices that uncovered mask pixels put back where
    ``before`` ``(P, 3)`` had them (same ``faces``).

    A move along the normals that reaches into a concavity leaves every silhouette covered
    (the concavity's walls still fill it), but one that pulls in a contour, where the surface
    meets the mask's edge, uncovers mask pixels, and no photo then shows that surface again.
    Each round finds, per photo, the mask pixels that ``before`` covers and the current
    vertices do not, and restores the three vertices of each face of ``before`` that covered
    one (the face seen at that pixel's centre); until none is lost or after ``rounds``.
    Returns the vertices and ``{"coverage_restored": vertices put back, "coverage_lost_pixels":
    mask pixels (over all photos) the moves had uncovered, "coverage_rounds": rounds that restored}``.
    """
    from svflash.render.rasterize import Rasterizer

    count, height, width = masks.shape
    positions = after.clone()
    restored = torch.zeros(after.shape[0], dtype=torch.bool, device=after.device)
    faces_np = faces.cpu().numpy()
    first_lost, rounds_run = None, 0
    for _ in range(int(rounds)):
        uncovered = uncovered_mask_pixels(positions, faces, masks, intrinsics, world_to_camera, platform)
        if not any(len(pixels) for pixels in uncovered):
            break
        put_back = np.zeros(after.shape[0], dtype=bool)
        lost_pixels = 0
        with Rasterizer(before.detach().cpu(), faces.cpu(), width, height, platform) as raster:
            for k, pixels in enumerate(uncovered):
                if not len(pixels):
                    continue
                ids, _ = raster.face_ids(intrinsics[k], world_to_camera[k])
                seen = ids.reshape(-1)[pixels]
                seen = seen[seen >= 0]                                   # covered before: lost by the move
                lost_pixels += len(seen)
                put_back[faces_np[seen].reshape(-1)] = True
        first_lost = lost_pixels if first_lost is None else first_lost
        back = torch.as_tensor(put_back, device=after.device) & (positions != before).any(-1)
        if not back.any():
            break
        positions[back] = before[back]
        restored |= back
        rounds_run += 1
    return positions, {"coverage_restored": int(restored.sum()), "coverage_lost_pixels": int(first_lost or 0),
                       "coverage_rounds": rounds_run}


def contour_faces_beside(face_ids: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """The faces (unique, ``(n,)`` int64) seen at the 8 neighbours of ``pixels`` (flat indices into
    ``face_ids`` ``(H, W)``, -1 where no face): for uncovered mask pixels, the faces of the
    silhouette just inside them."""
    height, width = face_ids.shape
    rows, columns = np.divmod(pixels, width)
    seen = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            y, x = rows + dy, columns + dx
            inside = (y >= 0) & (y < height) & (x >= 0) & (x < width)
            seen.append(face_ids[y[inside], x[inside]])
    faces = np.concatenate(seen) if seen else np.zeros(0, dtype=np.int64)
    return np.unique(faces[faces >= 0]).astype(np.int64)


def cover_mask_edges(vertices: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                     step: float, margin: float = 0.5, rounds: int = 4, max_facing: float = 0.5,
                     platform: str = "auto") -> Tuple[Tensor, dict]:
    """``vertices`` ``(P, 3)`` with the contour vertices beside uncovered mask pixels moved out.

    A binary mask of an antialiased photo holds a pixel where the object covers more than half
    of it, so the true outline passes between the centre of the mask's last pixel and that of
    the first background pixel: the mesh's silhouette must reach the first (else a mask pixel is
    left uncovered, and renders background) and may reach the second (``margin`` 1/2 pixel: the
    visual hull's bound, :func:`points_outside_masks`). Each round, per photo, the vertices of
    the faces seen beside its uncovered mask pixels (:func:`contour_faces_beside`) whose normal
    is within ``max_facing`` (the cosine with the viewing ray) of the silhouette plane move out
    along their normals by ``step`` (scene units, e.g. a quarter pixel footprint), a vertex once
    a round whatever the photos asking; moves that leave the hull bound go back. The rounds end
    after ``rounds``, or when a round covers less than 1 % of the uncovered pixels (that round
    is undone). ``faces`` ``(F, 3)``, ``masks`` ``(K, H, W)`` bool, ``intrinsics`` ``(K, 3, 3)``,
    ``world_to_camera`` ``(K, 4, 4)``. Returns the vertices and ``{"cover_moved": vertices moved,
    "cover_uncovered_before": uncovered mask pixels over all photos, "cover_uncovered_after",
    "cover_rounds": rounds kept}``.
    """
    from svflash.geometry.mesh import vertex_normals

    faces_np = faces.cpu().numpy()
    positions, previous = vertices.clone(), None
    counts = []                                   # uncovered pixels over all photos, at each round's start
    kept = 0                                      # rounds whose moves stay
    for round_index in range(int(rounds) + 1):
        seen = _face_ids_and_uncovered(positions, faces, masks, intrinsics, world_to_camera, platform)
        counts.append(sum(len(pixels) for _, pixels in seen))
        if previous is not None:
            if counts[-2] - counts[-1] < 0.01 * counts[-2]:
                positions, counts[-1] = previous, counts[-2]              # that round covered too little: undone
                break
            kept += 1
        if round_index == int(rounds) or counts[-1] == 0:
            break
        normals = vertex_normals(positions, faces)
        push = np.zeros(vertices.shape[0], dtype=bool)
        for k, (ids, pixels) in enumerate(seen):
            if not len(pixels):
                continue
            near = np.unique(faces_np[contour_faces_beside(ids, pixels)].reshape(-1))
            centre = -world_to_camera[k][:3, :3].T @ world_to_camera[k][:3, 3]
            rays = positions[near] - centre.to(positions)
            facing = (normals[near] * rays).sum(-1).abs() / rays.norm(dim=-1).clamp_min(1e-30)
            push[near[(facing <= max_facing).cpu().numpy()]] = True
        chosen = torch.as_tensor(push, device=vertices.device).nonzero()[:, 0]
        trial = positions[chosen] + step * normals[chosen]
        inside = ~points_outside_masks(trial, masks, intrinsics, world_to_camera, margin)
        previous, positions = positions, positions.clone()
        positions[chosen[inside]] = trial[inside]
    moved = (positions != vertices).any(-1)
    return positions, {"cover_moved": int(moved.sum()), "cover_uncovered_before": int(counts[0]),
                       "cover_uncovered_after": int(counts[-1]), "cover_rounds": kept}


def _face_ids_and_uncovered(vertices: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor,
                            world_to_camera: Tensor, platform: str = "auto") -> list:
    """Per photo ``(face ids (H, W) int, -1 where no face; the flat indices of its mask pixels
    that no face covers)``, from one rendering of the mesh (pixel centres)."""
    from svflash.render.rasterize import Rasterizer

    count, height, width = masks.shape
    seen = []
    with Rasterizer(vertices.detach().cpu(), faces.cpu(), width, height, platform) as raster:
        for k in range(count):
            ids, _ = raster.face_ids(intrinsics[k], world_to_camera[k])
            ids = np.asarray(ids).reshape(height, width)
            mask = masks[k].cpu().numpy().astype(bool)
            seen.append((ids, np.flatnonzero(mask & (ids < 0))))
    return seen


def points_outside_masks(points: Tensor, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                         margin: float = 1) -> Tensor:
    """``(N,)`` bool: ``points`` ``(N, 3)`` that some photo frames more than ``margin`` pixels
    outside the object's mask, that is, points outside the visual hull of the ``masks``
    ``(K, H, W)`` grown by ``margin`` pixels (cameras ``intrinsics`` ``(K, 3, 3)``,
    ``world_to_camera`` ``(K, 4, 4)``). The margin keeps the true surface at a silhouette, which
    projects onto the mask's edge, within reach.

    The edge of a mask is where its bilinear value is 1/2 (half way between the centres of its
    last object pixel and its first background pixel). A whole ``margin`` grows the mask by
    that many pixels (a max-pool) and keeps the 1/2 level; a fraction moves the level: the mask
    is grown by ``n = floor(margin + 1/2)`` pixels and a point is outside where the bilinear
    value is below ``1/2 - (margin - n)`` (the level lies ``margin`` pixels out, across an edge
    along a pixel row or column)."""
    import math

    import torch.nn.functional as F

    from svflash.render.observe import project_points, sample_in_frame

    grow = int(math.floor(margin + 0.5))
    level = 0.5 - (margin - grow)                                                   # in (0, 1]
    outside = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    for k in range(len(masks)):
        pixel, depth = project_points(points, intrinsics[k].to(points), world_to_camera[k].to(points))
        mask = masks[k].to(points.dtype)[None, None]
        if grow > 0:
            mask = F.max_pool2d(mask, 2 * grow + 1, stride=1, padding=grow)
        value = sample_in_frame(mask[0], pixel)[:, 0]                               # NaN outside the frame
        outside |= (depth > 0) & (value < level)
    return outside
