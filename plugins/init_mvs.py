"""``init=mvs``: multi-view stereo on the CPU (or CUDA), guided by the visual hull.

1. The visual hull of the masks (``init=visual_hull``, same keys) bounds the surface.
2. Each photo, reduced by ``scale``, gets a depth map: a sweep from the hull's front surface
   inward, scored by normalised cross-correlation with its ``neighbours`` nearest views
   (``svflash.geometry.stereo``: texture-less windows, highlights and views where a window
   is hidden are left out).
3. Depths that ``min_consistent`` other views confirm become oriented points. Where the hull
   is right the stereo points only add their noise (on the bunny benchmark at 256 px: 0.1 mm
   median, 0.5 mm at the 90th percentile, against the hull's 0.1 mm on its convex parts), so
   only the points deeper inside the hull than ``min_inside`` are kept; the hull's own
   surface points stand everywhere else, except within ``bridge_radius`` of a kept stereo
   point (the bridge over a concavity). Screened Poisson (``mvs_poisson_depth``) of those
   points is the stereo surface.
4. The start mesh is the visual hull's (as ``init=visual_hull`` makes it); each vertex moves
   inward along its normal to the stereo surface where that lies deeper than ``min_depth``
   (a concavity), and stays where it does not (the hull is the better estimate there).

The mesh reaches into concavities that the hull bridges wherever the photos have texture.
``state.info`` records the stereo points, the vertices moved, and seconds.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from svflash.config import choices, value_range
from svflash.geometry.mesh import vertex_normals
from svflash.geometry.start_mesh import poisson_refine, poisson_start_mesh
from svflash.geometry.stereo import (
    DepthMap,
    MatchOptions,
    choose_neighbours,
    chromatic_axis,
    consistent_depths,
    depth_normals,
    fuse_depth_maps,
    matching_image,
    sweep_depth,
)
from svflash.geometry.visual_hull import HullGrid, VisualHullError
from svflash.progress import progress_bar
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State
from svflash_plugins.init_visual_hull import VisualHullInit

__all__ = ["MvsInit", "hull_membership"]

log = logging.getLogger(__name__)


def hull_membership(grid: HullGrid, tolerance: float):
    """A function ``(N, 3) -> (N,)`` bool: points whose hull distance field (trilinear) is below
    ``tolerance`` (scene units); points outside the grid are outside."""
    shape = torch.tensor(grid.shape, dtype=torch.float64)

    def inside(points: torch.Tensor) -> torch.Tensor:
        index = (points.to(torch.float64).cpu() - grid.origin.to(torch.float64)) / grid.voxel_size
        in_box = ((index >= 0) & (index <= shape - 1)).all(-1)
        return ((field_values(grid, points).cpu() < tolerance) & in_box).to(points.device)

    return inside


def surface_depth_below(vertices: np.ndarray, faces: np.ndarray, surface_vertices: np.ndarray,
                        surface_faces: np.ndarray, limit: float) -> np.ndarray:
    """``(P,)`` how far inward along each vertex normal of a mesh another surface lies (the first
    hit of the inward ray that faces outward, as the mesh does); 0 where none within ``limit``."""
    import trimesh

    normals = vertex_normals(torch.as_tensor(vertices), torch.as_tensor(faces)).numpy()
    depth = np.zeros(len(vertices))
    if len(surface_faces) == 0:
        return depth
    surface = trimesh.Trimesh(surface_vertices, surface_faces, process=False)
    start = 1e-6 * limit
    origins = vertices + start * normals
    hits, rays, triangles = surface.ray.intersects_location(origins, -normals, multiple_hits=False)
    distance = np.linalg.norm(hits - origins[rays], axis=1) - start
    facing = (surface.face_normals[triangles] * normals[rays]).sum(-1) > 0.3
    good = facing & (distance > 0) & (distance < limit)
    depth[rays[good]] = distance[good]
    return depth


def concavity_points(points: np.ndarray, normals: np.ndarray, hull_points: np.ndarray, hull_normals: np.ndarray,
                     grid: HullGrid, min_inside: float, bridge_radius: float):
    """Stereo points ``(N, 3)`` (with normals) deeper than ``min_inside`` inside the hull, and the
    hull's points ``(M, 3)`` (with normals) farther than ``bridge_radius`` from all of those."""
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return points, normals, hull_points, hull_normals
    depth = -field_values(grid, torch.as_tensor(points)).numpy()           # > 0 inside
    deep = depth > min_inside
    points, normals = points[deep], normals[deep]
    if len(points) == 0:
        return points, normals, hull_points, hull_normals
    distance, _ = cKDTree(points).query(hull_points, distance_upper_bound=bridge_radius)
    keep = ~np.isfinite(distance)
    return points, normals, hull_points[keep], hull_normals[keep]


def field_values(grid: HullGrid, points: torch.Tensor) -> torch.Tensor:
    """``(N,)`` the hull's signed distance field (trilinear; negative inside, clamped to a few
    voxels; the border value outside the grid) at world points ``(N, 3)``."""
    field = grid.field.to(torch.float32)[None, None]                     # (1, 1, X, Y, Z)
    shape = torch.tensor(grid.shape, dtype=torch.float64)
    index = (points.to(torch.float64).cpu() - grid.origin.to(torch.float64)) / grid.voxel_size
    normalised = 2 * (index + 0.5) / shape - 1                          # align_corners=False
    coordinates = normalised.flip(-1).to(torch.float32).view(1, 1, 1, -1, 3)   # grid_sample wants (z, y, x)
    values = F.grid_sample(field, coordinates, mode="bilinear", padding_mode="border", align_corners=False)
    return values.view(-1).to(points.dtype)


def _diagonal_fraction(default: float, help: str, high: float = 1.0):
    """A length option of init=mvs given as a fraction (0 to ``high``) of the visual hull's
    bounding-box diagonal, the scale the stage multiplies it by (so it means the same in any units)."""
    return value_range(default, 0.0, high, help=help)


def _resized(capture: Capture, scale: float):
    """Photos ``(K, C, h, w)``, masks ``(K, h, w)`` and intrinsics ``(K, 3, 3)`` at ``scale``."""
    if scale == 1.0:
        photos = capture.photos
        return (photos if isinstance(photos, torch.Tensor) else photos.dense()), capture.masks, \
            capture.cameras.intrinsics
    height = max(8, int(round(capture.cameras.height * scale)))
    width = max(8, int(round(capture.cameras.width * scale)))
    # photo by photo: a capture's photos may be a PhotoStore (a file, read one at a time)
    photos = torch.stack([F.interpolate(photo[None], size=(height, width), mode="area")[0]
                          for photo in capture.photos])
    masks = F.interpolate(capture.masks[:, None].to(capture.dtype), size=(height, width), mode="area")[:, 0] > 0.5
    factors = torch.tensor([width / capture.cameras.width, height / capture.cameras.height, 1.0],
                           dtype=capture.dtype, device=capture.device)
    intrinsics = capture.cameras.intrinsics * factors.view(1, 3, 1)
    return photos, masks, intrinsics


@register("init", "mvs")
class MvsInit(Stage):
    """Start from multi-view stereo points (CPU sweep guided by the visual hull), hull where no texture."""

    @dataclass
    class Config(VisualHullInit.Config):
        scale: float = value_range(0.5, 0.1, 1.0, help="photo size for matching (fraction of the capture's)")
        window: int = value_range(7, 3, 21, help="NCC window (pixels, odd)")
        signal: str = choices("chroma", "luminance", help="what is matched: chromaticity (shading-invariant, the "
                              "default) or luminance (grey textures)")
        min_texture: float = value_range(0.02, 0.0, 1.0, help="windows whose values vary less (std) are not matched")
        neighbours: int = value_range(4, 1, 16, help="views each depth map is matched against")
        best_of: int = value_range(2, 1, 16, help="a candidate's score: mean of its best neighbours' NCC")
        steps: int = value_range(48, 4, 512, help="candidate depths per pixel")
        search_depth: float = _diagonal_fraction(0.2, "how deep inside the hull to search, as a fraction of the "
                                                "hull's bounding-box diagonal")
        front_margin: float = _diagonal_fraction(0.005, "how far outside the hull to search (same units)", high=0.2)
        min_ncc: float = value_range(0.6, -1.0, 1.0, help="lowest accepted score")
        consistency: float = value_range(0.005, 0.0, 0.5, help="relative depth agreement between views")
        min_consistent: int = value_range(2, 0, 16, help="views that must confirm a depth")
        min_inside: float = _diagonal_fraction(0.004, "stereo points count where they lie deeper inside the hull "
                                              "than this (fraction of the hull's diagonal)")
        bridge_radius: float = _diagonal_fraction(0.02, "hull points within this distance of a counted stereo point "
                                                 "are dropped (fraction of the diagonal)")
        mvs_poisson_depth: int = value_range(8, 5, 12, help="octree depth of the Poisson surface of the points")
        min_depth: float = _diagonal_fraction(0.01, "a hull vertex moves in only where the stereo surface lies "
                                             "deeper than this below it (fraction of the diagonal)")

    outputs = ("vertices", "faces", "normals", "basis", "weights", "observations", "iteration", "info")

    def match_options(self, diagonal: float) -> MatchOptions:
        cfg = self.cfg
        window = cfg.window + (1 - cfg.window % 2)
        return MatchOptions(window=window, signal=cfg.signal, min_texture=cfg.min_texture, neighbours=cfg.neighbours,
                            best_of=cfg.best_of, steps=cfg.steps,
                            front_margin=cfg.front_margin * diagonal, max_depth=cfg.search_depth * diagonal,
                            min_ncc=cfg.min_ncc)

    def __call__(self, capture: Capture, state=None) -> State:
        from svflash.render.rasterize import Rasterizer

        cfg = self.cfg
        tick = time.perf_counter()
        hull_options = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(VisualHullInit.Config)}
        grid, hull_vertices, hull_faces, info = VisualHullInit(hull_options).carve_surface(capture)
        diagonal = float(np.linalg.norm(hull_vertices.max(0) - hull_vertices.min(0)))
        options = self.match_options(diagonal)
        dtype = torch.float32
        photos, masks, intrinsics = _resized(capture, cfg.scale)
        intrinsics = intrinsics.to(dtype)
        world_to_camera = capture.cameras.world_to_camera.to(dtype)
        height, width = masks.shape[-2:]
        axis = chromatic_axis(photos.to(dtype), masks) if options.signal == "chroma" else None
        images, usable = zip(*[matching_image(photo.to(dtype), mask, options.highlight_quantile, options.signal, axis)
                               for photo, mask in zip(photos, masks)])
        images, usable = torch.stack(images), torch.stack(usable)
        centre = torch.as_tensor(0.5 * (hull_vertices.max(0) + hull_vertices.min(0)), dtype=dtype)
        neighbours = choose_neighbours(capture.cameras.centres.to(dtype), centre, options.neighbours,
                                       options.min_angle_degrees, options.max_angle_degrees)
        inside = hull_membership(grid, options.front_margin + 2 * grid.voxel_size)
        maps = {}
        with Rasterizer(hull_vertices, hull_faces, width, height, face_ids=False) as raster:
            for view in progress_bar(range(len(capture)), "stereo depth maps", True):
                front = torch.from_numpy(raster.depth(intrinsics[view], world_to_camera[view])).to(dtype)
                depth, score = sweep_depth(view, images, usable, masks, intrinsics, world_to_camera, front,
                                           neighbours[view], inside, options)
                maps[view] = (depth, score)
        depths = torch.stack([maps[v][0] for v in range(len(capture))])
        keep = consistent_depths(depths, intrinsics, world_to_camera, neighbours, cfg.consistency,
                                 cfg.min_consistent)
        results = {view: DepthMap(depth, score, depth_normals(depth, intrinsics[view], world_to_camera[view]))
                   for view, (depth, score) in maps.items()}
        points, normals, scores = fuse_depth_maps(results, keep, intrinsics, world_to_camera)
        points, normals = points.double().cpu().numpy(), normals.double().cpu().numpy()
        hull_normals = vertex_normals(torch.as_tensor(hull_vertices), torch.as_tensor(hull_faces)).numpy()
        points, normals, fill, fill_normals = concavity_points(points, normals, hull_vertices, hull_normals, grid,
                                                               cfg.min_inside * diagonal, cfg.bridge_radius * diagonal)
        stereo_vertices, stereo_faces = poisson_start_mesh(np.concatenate([points, fill]),
                                                           np.concatenate([normals, fill_normals]),
                                                           cfg.mvs_poisson_depth, 0, "none", screening=cfg.screening)
        vertices, faces = poisson_refine(hull_vertices, hull_faces, cfg.poisson_depth, cfg.target_vertices,
                                         cfg.refine, screening=cfg.screening)
        if len(faces) == 0:
            raise VisualHullError(f"screened Poisson (depth {cfg.poisson_depth}) returned no surface from the "
                                  f"hull's {len(hull_vertices)} vertices; try init=visual_hull init.poisson_depth=0")
        depth_below = surface_depth_below(vertices, faces, stereo_vertices, stereo_faces, cfg.search_depth * diagonal)
        push = np.where(depth_below > cfg.min_depth * diagonal, depth_below, 0.0)
        vertices = vertices - push[:, None] * vertex_normals(torch.as_tensor(vertices), torch.as_tensor(faces)).numpy()
        info.update(vertices=int(len(vertices)), faces=int(len(faces)), stereo_points=int(len(points)),
                    stereo_pixels_matched=int((depths > 0).sum()), stereo_pixels_consistent=int(keep.sum()),
                    hull_points_kept=int(len(fill)), stereo_seconds=time.perf_counter() - tick,
                    stereo_mean_score=float(scores.mean()) if len(scores) else 0.0,
                    vertices_moved_in=int((push > 0).sum()),
                    mean_move_in=float(push[push > 0].mean()) if (push > 0).any() else 0.0)
        log.info("init=mvs: %d of %d matched pixels consistent; %d stereo points inside the hull's concavities; "
                 "%d of %d hull vertices moved in (mean %.3g)", int(keep.sum()), int((depths > 0).sum()), len(points),
                 info["vertices_moved_in"], len(vertices), info["mean_move_in"])
        return State(vertices=torch.as_tensor(vertices, dtype=capture.dtype, device=capture.device),
                     faces=torch.as_tensor(faces, dtype=torch.long, device=capture.device), info=info)
