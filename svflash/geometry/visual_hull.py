"""The visual hull of object masks: voxel carving, marching cubes, screened Poisson.

A point of space is *inside* the hull when it projects inside the object's mask in every
photo whose image it projects into (photos that do not see it do not carve it), and at
least ``min_views`` photos see it.

The carving evaluates, at every voxel centre, a signed distance estimate to the hull in
world units (negative inside): in photo k, the signed pixel distance of the projection to
the mask boundary (a Euclidean distance transform of the mask, bilinearly interpolated)
times depth / focal length, which is the lateral distance to the silhouette cone; the hull
is the intersection of the cones, so its field is the maximum over the photos. Occupancy is
``field < 0``; marching cubes runs on the (optionally Gaussian-smoothed) field, which puts
the surface between voxel centres with sub-voxel accuracy. Voxels far from the surface are
settled on a coarse grid first, so only a narrow band around the surface is evaluated at
full resolution.

Pure functions on tensors and arrays:

- ``carve(masks, intrinsics, world_to_camera, bounds, resolution, min_views)`` -> ``HullGrid``
- ``estimate_bounds(masks, intrinsics, world_to_camera)`` -> ``(2, 3)`` box around the hull
- ``remove_small_components(grid, fraction)`` -> ``HullGrid`` without the small pieces
- ``hull_surface(grid, sigma)`` -> marching-cubes ``(vertices, faces)``, oriented outward
- ``poisson_refine(vertices, faces, depth, target_vertices, method)`` -> the paper's start mesh
- ``signed_volume(vertices, faces)``, ``orient_outward(vertices, faces)``
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from svflash.errors import UserError

__all__ = ["VisualHullError", "HullGrid", "mask_distance_maps", "estimate_bounds", "carve",
           "remove_small_components", "hull_surface", "poisson_refine", "signed_volume", "orient_outward",
           "REFINE_METHODS"]

REFINE_METHODS = ("isotropic", "loop", "midpoint", "none")
_BAND_VOXELS = 4.0          # the field is clamped to +-4 voxels (enough for the smoothing)
_MAX_PAIRS = 1 << 22        # voxel x photo pairs evaluated at once (~4M: ~200 MB of temporaries)
_FAR = 1e6                  # the signed pixel distance of a mask with no boundary (all True / all False)


class VisualHullError(UserError, ValueError):
    """The masks cannot make a visual hull (none, too few, empty or whole-image hull)."""


class HullGrid(NamedTuple):
    """A carved voxel grid. Voxel ``(i, j, l)`` has its centre at ``origin + voxel_size * (i, j, l)``.

    Attributes:
        occupancy: ``(X, Y, Z)`` bool, True inside the hull.
        field: ``(X, Y, Z)`` float32 signed distance estimate to the hull surface in world
            units (negative inside), clamped to +-4 voxels.
        views: ``(X, Y, Z)`` int16 number of photos whose image the voxel centre projects
            into (exact in the narrow band around the surface; elsewhere that of the coarse
            voxel it lies in).
        origin: ``(3,)`` float64 centre of voxel ``(0, 0, 0)``.
        voxel_size: edge length of a voxel.
        bounds: ``(2, 3)`` float64 box that was carved (min corner, max corner).
    """
    occupancy: Tensor
    field: Tensor
    views: Tensor
    origin: Tensor
    voxel_size: float
    bounds: Tensor

    @property
    def shape(self) -> Tuple[int, int, int]:
        return tuple(self.occupancy.shape)

    def touches_boundary(self) -> Tuple[bool, bool, bool, bool, bool, bool]:
        """Whether occupied voxels lie on each face of the grid (-x, +x, -y, +y, -z, +z)."""
        occ = self.occupancy
        return (bool(occ[0].any()), bool(occ[-1].any()), bool(occ[:, 0].any()), bool(occ[:, -1].any()),
                bool(occ[:, :, 0].any()), bool(occ[:, :, -1].any()))


# ----------------------------------------------------------------------------------------------
# cameras and masks

def _check_inputs(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor) -> None:
    if masks.dim() != 3:
        raise ValueError(f"masks must be (K, H, W), got {tuple(masks.shape)}")
    count = masks.shape[0]
    if tuple(intrinsics.shape) != (count, 3, 3) or tuple(world_to_camera.shape) != (count, 4, 4):
        raise ValueError(f"intrinsics must be ({count}, 3, 3) and world_to_camera ({count}, 4, 4), got "
                         f"{tuple(intrinsics.shape)} and {tuple(world_to_camera.shape)}")


def mask_distance_maps(masks: Tensor) -> Tensor:
    """``(K, H, W)`` float32 signed distance in pixels to each mask's boundary (negative inside).

    The boundary lies half-way between an object pixel's centre and a background pixel's
    centre; a mask with no boundary (all True or all False) gets -+1e6 everywhere.
    """
    from scipy.ndimage import distance_transform_edt

    array = masks.detach().cpu().numpy().astype(bool)
    out = np.empty(array.shape, np.float32)
    for k, mask in enumerate(array):
        if mask.all():
            out[k] = -_FAR
        elif not mask.any():
            out[k] = _FAR
        else:
            inside = distance_transform_edt(mask)        # object pixels: distance to the background
            outside = distance_transform_edt(~mask)      # background pixels: distance to the object
            out[k] = np.where(mask, 0.5 - inside, outside - 0.5)
    return torch.from_numpy(out).to(masks.device)


class _Projector:
    """Evaluates the hull's field and view counts at arbitrary points, chunked."""

    def __init__(self, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor, min_views: int,
                 distance_maps: Optional[Tensor] = None):
        _check_inputs(masks, intrinsics, world_to_camera)
        self.device = masks.device
        self.count, self.height, self.width = masks.shape
        self.min_views = int(min_views)
        maps = mask_distance_maps(masks) if distance_maps is None else distance_maps
        self.maps = maps.to(self.device, torch.float32).unsqueeze(1)                 # (K, 1, H, W)
        self.rotation = world_to_camera[:, :3, :3].to(self.device, torch.float64)
        self.translation = world_to_camera[:, :3, 3].to(self.device, torch.float64)
        self.intrinsics = intrinsics.to(self.device, torch.float64)
        self.focal = 0.5 * (self.intrinsics[:, 0, 0] + self.intrinsics[:, 1, 1])
        self.chunk = max(4096, _MAX_PAIRS // max(1, self.count))

    def evaluate(self, points: Tensor, band: float) -> Tuple[Tensor, Tensor]:
        """Field (float32, clamped to +-band) and view counts (int16) at ``points`` ``(N, 3)``."""
        field = torch.empty(points.shape[0], dtype=torch.float32, device=self.device)
        views = torch.empty(points.shape[0], dtype=torch.int16, device=self.device)
        for start in range(0, points.shape[0], self.chunk):
            stop = min(start + self.chunk, points.shape[0])
            field[start:stop], views[start:stop] = self._evaluate(points[start:stop], band)
        return field, views

    def _evaluate(self, points: Tensor, band: float) -> Tuple[Tensor, Tensor]:
        # work relative to each camera in float64 for the pose, float32 afterwards
        local = (torch.einsum("kij,nj->kni", self.rotation, points.to(torch.float64))
                 + self.translation[:, None, :])                                     # (K, N, 3)
        pixels = torch.einsum("kij,knj->kni", self.intrinsics, local)
        depth = local[..., 2]
        safe = torch.where(depth > 1e-12, depth, torch.ones_like(depth))
        u = (pixels[..., 0] / safe).to(torch.float32)
        v = (pixels[..., 1] / safe).to(torch.float32)
        inside_frame = (depth > 1e-12) & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        grid = torch.stack([2.0 * u / self.width - 1.0, 2.0 * v / self.height - 1.0], dim=-1)
        grid = torch.where(inside_frame[..., None], grid, torch.zeros_like(grid))
        sampled = F.grid_sample(self.maps, grid.unsqueeze(1), mode="bilinear", padding_mode="border",
                                align_corners=False)[:, 0, 0]                        # (K, N) pixels
        lateral = sampled * (depth / self.focal[:, None]).to(torch.float32)         # world units
        lateral = torch.where(inside_frame, lateral, torch.full_like(lateral, -math.inf))
        field = lateral.max(dim=0).values
        views = inside_frame.sum(dim=0)
        field = torch.where(views >= self.min_views, field, torch.full_like(field, band))
        return field.clamp(-band, band), views.to(torch.int16)


def _grid_points(origin: Tensor, voxel_size: float, index: Tensor, dims: Tuple[int, int, int]) -> Tensor:
    """World positions of the voxel centres with flat indices ``index``."""
    ny, nz = dims[1], dims[2]
    i = index // (ny * nz)
    j = (index // nz) % ny
    l = index % nz
    return origin + voxel_size * torch.stack([i, j, l], dim=-1).to(torch.float64)


def _grid_layout(bounds: Tensor, resolution: int) -> Tuple[Tensor, float, Tuple[int, int, int]]:
    bounds = bounds.to(torch.float64).cpu()
    extent = (bounds[1] - bounds[0]).clamp_min(0)
    longest = float(extent.max())
    if not longest > 0:
        raise ValueError(f"bounds must have positive extent, got {bounds.tolist()}")
    voxel = longest / resolution
    dims = tuple(max(1, int(math.ceil(float(e) / voxel - 1e-6))) for e in extent)
    centre = 0.5 * (bounds[0] + bounds[1])
    origin = centre - 0.5 * voxel * (torch.tensor(dims, dtype=torch.float64) - 1)
    return origin, voxel, dims


def _carve_dense(projector: _Projector, bounds: Tensor, resolution: int) -> HullGrid:
    origin, voxel, dims = _grid_layout(bounds, resolution)
    band = _BAND_VOXELS * voxel
    total = dims[0] * dims[1] * dims[2]
    field = torch.empty(total, dtype=torch.float32, device=projector.device)
    views = torch.empty(total, dtype=torch.int16, device=projector.device)
    origin_d = origin.to(projector.device)
    step = projector.chunk
    for start in range(0, total, step):
        stop = min(start + step, total)
        index = torch.arange(start, stop, device=projector.device)
        field[start:stop], views[start:stop] = projector._evaluate(_grid_points(origin_d, voxel, index, dims), band)
    field, views = field.reshape(dims), views.reshape(dims)
    return HullGrid(field < 0, field, views, origin, voxel, bounds.to(torch.float64).cpu())


def _carve_band(projector: _Projector, bounds: Tensor, resolution: int, factor: int) -> HullGrid:
    """Carve at ``resolution`` evaluating only the voxels near the surface of a coarse carve
    at ``resolution / factor`` (the field is ~1-Lipschitz, so a coarse voxel whose |field|
    exceeds its half-diagonal, and whose neighbours agree in sign, lies wholly on one side)."""
    origin, voxel, dims = _grid_layout(bounds, resolution)
    band = _BAND_VOXELS * voxel
    device = projector.device
    coarse_dims = tuple(int(math.ceil(d / factor)) for d in dims)
    coarse_voxel = voxel * factor
    coarse_origin = origin + 0.5 * (factor - 1) * voxel
    coarse_total = coarse_dims[0] * coarse_dims[1] * coarse_dims[2]
    index = torch.arange(coarse_total, device=device)
    coarse_field, coarse_views = projector.evaluate(
        _grid_points(coarse_origin.to(device), coarse_voxel, index, coarse_dims), math.inf)
    coarse_field = coarse_field.reshape(coarse_dims)
    coarse_views = coarse_views.reshape(coarse_dims)
    # a coarse cell needs refining when the surface may pass within the band of its fine voxels
    margin = 1.25 * (0.5 * math.sqrt(3.0) * coarse_voxel) + band
    near = coarse_field.abs() <= margin
    sign = (coarse_field < 0).to(torch.float32)[None, None]
    mixed = (F.max_pool3d(sign, 3, 1, 1) != -F.max_pool3d(-sign, 3, 1, 1))[0, 0]    # a sign change nearby
    view_change = F.max_pool3d(coarse_views.to(torch.float32)[None, None], 3, 1, 1)[0, 0] != \
        -F.max_pool3d(-coarse_views.to(torch.float32)[None, None], 3, 1, 1)[0, 0]
    refine = near | mixed | view_change
    refine = F.max_pool3d(refine.to(torch.float32)[None, None], 3, 1, 1)[0, 0] > 0  # one cell of slack
    # fine field: the coarse value (clamped) everywhere, exact values in the refined cells
    expand = lambda t: t.repeat_interleave(factor, 0).repeat_interleave(factor, 1).repeat_interleave(factor, 2)[
        :dims[0], :dims[1], :dims[2]]
    field = expand(coarse_field.clamp(-band, band)).contiguous()
    views = expand(coarse_views).contiguous()
    todo = expand(refine).reshape(-1).nonzero().squeeze(-1)
    if todo.numel():
        flat_field, flat_views = field.view(-1), views.view(-1)
        values, counts = projector.evaluate(_grid_points(origin.to(device), voxel, todo, dims), band)
        flat_field[todo] = values
        flat_views[todo] = counts
    return HullGrid(field < 0, field, views, origin, voxel, bounds.to(torch.float64).cpu())


def carve(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor, bounds: Optional[Tensor] = None,
          resolution: int = 128, min_views: int = 1, coarse_resolution: int = 32,
          narrow_band: bool = True) -> HullGrid:
    """The visual hull of ``masks`` on a voxel grid.

    Args:
        masks: ``(K, H, W)`` bool, True on the object.
        intrinsics: ``(K, 3, 3)`` pinhole calibration (pixel centres at +0.5).
        world_to_camera: ``(K, 4, 4)`` OpenCV poses.
        bounds: ``(2, 3)`` box to carve (min corner, max corner); None: from the masks
            (``estimate_bounds``).
        resolution: voxels along the longest side of the box.
        min_views: a voxel seen by fewer photos than this is outside.
        coarse_resolution: grid of the bounds estimate.
        narrow_band: settle voxels far from the surface on a 4x coarser grid (same result up
            to the clamping of the field; much faster at 256^3).
    Returns:
        a ``HullGrid`` (occupancy, signed field, view counts, origin, voxel size, bounds).
    """
    _check_inputs(masks, intrinsics, world_to_camera)
    if resolution < 2:
        raise ValueError(f"resolution must be at least 2, got {resolution}")
    projector = _Projector(masks, intrinsics, world_to_camera, min_views)
    if bounds is None:
        bounds = _estimate_bounds(projector, masks, intrinsics, world_to_camera, coarse_resolution)
    bounds = torch.as_tensor(bounds, dtype=torch.float64).reshape(2, 3).cpu()
    if narrow_band and resolution >= 64:
        return _carve_band(projector, bounds, resolution, 4)
    return _carve_dense(projector, bounds, resolution)


# ----------------------------------------------------------------------------------------------
# bounds

def _centroid_rays(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor):
    """Camera centres, unit directions of the rays through the mask centroids, the mask
    radius in pixels (farthest object pixel from the centroid) and which photos have pixels."""
    masks64 = masks.to(torch.float64)
    height, width = masks.shape[1:]
    ys = torch.arange(height, dtype=torch.float64, device=masks.device) + 0.5
    xs = torch.arange(width, dtype=torch.float64, device=masks.device) + 0.5
    area = masks64.sum(dim=(1, 2))
    has = area > 0
    safe = area.clamp_min(1)
    cx = (masks64.sum(dim=1) * xs).sum(dim=1) / safe
    cy = (masks64.sum(dim=2) * ys).sum(dim=1) / safe
    # farthest object pixel from the centroid, from the mask's bounding box corners
    rows, cols = masks.any(dim=2), masks.any(dim=1)
    big = torch.tensor(1e9, dtype=torch.float64, device=masks.device)
    top = torch.where(rows, ys, big).min(dim=1).values - 0.5
    bottom = torch.where(rows, ys, -big).max(dim=1).values + 0.5
    left = torch.where(cols, xs, big).min(dim=1).values - 0.5
    right = torch.where(cols, xs, -big).max(dim=1).values + 0.5
    radius = torch.sqrt(torch.maximum((cx - left) ** 2, (right - cx) ** 2)
                        + torch.maximum((cy - top) ** 2, (bottom - cy) ** 2))
    rotation = world_to_camera[:, :3, :3].to(torch.float64)
    translation = world_to_camera[:, :3, 3].to(torch.float64)
    centres = -(rotation.transpose(1, 2) @ translation.unsqueeze(-1)).squeeze(-1)
    pixel = torch.stack([cx, cy, torch.ones_like(cx)], dim=-1)
    local = torch.linalg.solve(intrinsics.to(torch.float64), pixel.unsqueeze(-1)).squeeze(-1)
    directions = (rotation.transpose(1, 2) @ local.unsqueeze(-1)).squeeze(-1)
    directions = directions / directions.norm(dim=-1, keepdim=True)
    return centres, directions, radius, has


def _closest_point_to_rays(centres: Tensor, directions: Tensor) -> Tensor:
    eye = torch.eye(3, dtype=torch.float64, device=centres.device)
    projectors = eye - directions.unsqueeze(-1) * directions.unsqueeze(-2)        # (K, 3, 3)
    system = projectors.sum(0)
    rhs = (projectors @ centres.unsqueeze(-1)).sum(0).squeeze(-1)
    return torch.linalg.lstsq(system.cpu(), rhs.cpu().unsqueeze(-1)).solution.squeeze(-1).to(centres.device)


def _initial_box(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor) -> Tensor:
    centres, directions, radius_px, has = _centroid_rays(masks, intrinsics, world_to_camera)
    if int(has.sum()) < 2:
        raise VisualHullError(f"the visual hull needs object pixels in at least 2 masks; {int(has.sum())} of "
                              f"{len(masks)} masks have any")
    centres, directions, radius_px = centres[has], directions[has], radius_px[has]
    intrinsics, world_to_camera = intrinsics[has], world_to_camera[has]
    point = _closest_point_to_rays(centres, directions)
    depth = (world_to_camera[:, :3, :3].to(torch.float64) @ point + world_to_camera[:, :3, 3].to(torch.float64))[:, 2]
    focal = 0.5 * (intrinsics[:, 0, 0] + intrinsics[:, 1, 1]).to(torch.float64)
    front = depth > 0
    if not bool(front.any()):
        raise VisualHullError("the rays through the mask centroids meet behind the cameras: "
                              "check that the poses are world-to-camera (COLMAP) and the masks belong to them")
    radius = float((radius_px[front] * depth[front] / focal[front]).max())
    # never beyond the closest camera: the object lies in front of every camera
    nearest = float((centres - point).norm(dim=-1).min())
    radius = min(1.5 * radius, 0.95 * nearest) if nearest > 0 else 1.5 * radius
    return torch.stack([point - radius, point + radius]).cpu()


def _estimate_bounds(projector: _Projector, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                     coarse_resolution: int, expansions: int = 4) -> Tensor:
    box = _initial_box(masks, intrinsics, world_to_camera)
    for attempt in range(expansions + 1):
        grid = _carve_dense(projector, box, coarse_resolution)
        # conservative: a coarse voxel may hold hull wherever the field is below its half-diagonal
        maybe = grid.field < 0.5 * math.sqrt(3.0) * grid.voxel_size
        if not bool(maybe.any()):
            return box
        touches = [bool(maybe[0].any()), bool(maybe[-1].any()), bool(maybe[:, 0].any()),
                   bool(maybe[:, -1].any()), bool(maybe[:, :, 0].any()), bool(maybe[:, :, -1].any())]
        occupied = maybe.nonzero()
        low = grid.origin + grid.voxel_size * (occupied.min(0).values.cpu().to(torch.float64) - 2.5)
        high = grid.origin + grid.voxel_size * (occupied.max(0).values.cpu().to(torch.float64) + 2.5)
        if not any(touches) or attempt == expansions:
            return torch.stack([low, high])
        extent = box[1] - box[0]
        new_box = box.clone()
        for axis in range(3):       # grow the sides the hull runs into, keep the others
            if touches[2 * axis]:
                new_box[0, axis] -= 0.5 * extent[axis]
            if touches[2 * axis + 1]:
                new_box[1, axis] += 0.5 * extent[axis]
        box = new_box
    return box


def estimate_bounds(masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor, coarse_resolution: int = 32,
                    min_views: int = 1) -> Tensor:
    """``(2, 3)`` float64 box around the visual hull, padded by 2 coarse voxels.

    The rays through the mask centroids meet (least squares) near the object; the masks'
    extents times depth / focal give its size. A coarse carve in that box gives the hull's
    bounding box; where the hull runs into the box, the box grows that way (up to 4 times).
    """
    projector = _Projector(masks, intrinsics, world_to_camera, min_views)
    return _estimate_bounds(projector, masks, intrinsics, world_to_camera, coarse_resolution)


# ----------------------------------------------------------------------------------------------
# cleaning and surfaces

def remove_small_components(grid: HullGrid, fraction: float) -> HullGrid:
    """Drop connected pieces of the hull (6-connected voxels) with fewer than ``fraction``
    times the voxels of the largest piece."""
    from scipy.ndimage import label

    if fraction <= 0 or not bool(grid.occupancy.any()):
        return grid
    labels, count = label(grid.occupancy.cpu().numpy())
    if count <= 1:
        return grid
    sizes = np.bincount(labels.ravel())[1:]
    keep = np.concatenate([[False], sizes >= fraction * sizes.max()])
    kept = torch.from_numpy(keep[labels]).to(grid.occupancy.device)
    band = _BAND_VOXELS * grid.voxel_size
    field = torch.where(kept | ~grid.occupancy, grid.field, torch.full_like(grid.field, band))
    # voxels next to a removed piece keep their (positive) field: the piece's surface goes away
    return grid._replace(occupancy=grid.occupancy & kept, field=field)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed triangle mesh (positive when the faces point outward)."""
    corners = np.asarray(vertices, np.float64)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6.0)


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``faces`` with their winding flipped if the mesh's signed volume is negative."""
    faces = np.asarray(faces)
    return faces[:, ::-1].copy() if signed_volume(vertices, faces) < 0 else faces


def hull_surface(grid: HullGrid, sigma: float = 0.0, source: str = "field") -> Tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the hull, in world coordinates, faces counter-clockwise from outside.

    Args:
        grid: a carved ``HullGrid``.
        sigma: Gaussian smoothing (in voxels) of the volume before marching cubes.
        source: ``field`` (the signed distance, level 0: sub-voxel accurate) or
            ``occupancy`` (the 0/1 voxels, level 0.5).
    Returns:
        float64 vertices ``(V, 3)`` and int64 faces ``(F, 3)``. The volume is padded with
        one layer of outside voxels, so a hull cut by the grid's box is closed by the box.
    """
    from scipy.ndimage import gaussian_filter
    from skimage.measure import marching_cubes

    if source == "field":
        band = _BAND_VOXELS * grid.voxel_size
        volume = np.pad(grid.field.cpu().numpy().astype(np.float32), 1, constant_values=band)
        level = 0.0
    elif source == "occupancy":
        volume = np.pad(grid.occupancy.cpu().numpy().astype(np.float32), 1, constant_values=0.0)
        level = 0.5
    else:
        raise ValueError(f"source={source!r}; choose field or occupancy")
    if sigma > 0:
        volume = gaussian_filter(volume, sigma, mode="nearest")
    if not (volume.min() < level < volume.max()):
        raise VisualHullError(f"the visual hull has no surface on its {tuple(grid.shape)} grid "
                              f"({int(grid.occupancy.sum())} voxels inside)")
    vertices, faces, _, _ = marching_cubes(volume, level, spacing=(grid.voxel_size,) * 3, allow_degenerate=False)
    vertices = vertices.astype(np.float64) + (grid.origin.numpy() - grid.voxel_size)
    faces = faces.astype(np.int64)
    return vertices, orient_outward(vertices, faces)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    corners = vertices[faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], cross)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)


def _largest_piece(vertices: np.ndarray, faces: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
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


def poisson_refine(vertices: np.ndarray, faces: np.ndarray, depth: int = 7, target_vertices: int = 40000,
                   method: str = "isotropic", screening: float = 4.0, iterations: int = 6,
                   threads: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """The paper's start mesh: a coarse screened Poisson surface, refined to the working size.

    Args:
        vertices, faces: an outward-oriented surface (e.g. ``hull_surface``); its vertices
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
    import pymeshlab

    if method not in REFINE_METHODS:
        raise ValueError(f"method={method!r}; choose one of {', '.join(REFINE_METHODS)}")
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    mesh_set = pymeshlab.MeshSet()
    if depth > 0:
        normals = _vertex_normals(vertices, faces)
        mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, v_normals_matrix=normals))
        mesh_set.generate_surface_reconstruction_screened_poisson(depth=int(depth), pointweight=float(screening),
                                                                  preclean=True, threads=int(threads))
        result = mesh_set.current_mesh()
        vertices, faces = _largest_piece(np.asarray(result.vertex_matrix(), np.float64),
                                         np.asarray(result.face_matrix(), np.int64))
        faces = orient_outward(vertices, faces)
        mesh_set = pymeshlab.MeshSet()
    if method == "none" or target_vertices <= 0 or len(faces) == 0:
        return vertices, faces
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
    return vertices, orient_outward(vertices, faces)
