"""Shadow rays against a mesh: batched embree occlusion queries (:class:`ShadowCaster`), the
shadows of every light that relighting and the observation stage cast."""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch
from torch import Tensor

__all__ = ["ShadowCaster"]


class ShadowCaster:
    """Shadow rays against one mesh, as batched embree occlusion queries (embreex, the
    library under trimesh's embree intersector): any number of rays in one call, split over
    ``threads`` (embree runs without the GIL), each stopping at its first blocker.

    Args:
        vertices: ``(P, 3)``; faces: ``(F, 3)``.
        offset: how far rays start off the surface, along its geometric normal (scene units;
            default 1e-4 of the bounding-box diagonal).
        threads: parallel queries (default ``torch.get_num_threads()``).
    """

    def __init__(self, vertices: Tensor, faces: Tensor, offset: Optional[float] = None,
                 threads: Optional[int] = None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices_np = vertices.detach().cpu().double().numpy()
        low, high = vertices_np.min(0), vertices_np.max(0)
        self._centre = 0.5 * (low + high)  # embree is float32: query about the mesh's own centre
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=(vertices_np - self._centre).astype(np.float32),
                     indices=faces.detach().cpu().numpy().astype(np.int32))
        self._scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32) / math.sqrt(3), query="OCCLUDED")
        diagonal = float(np.linalg.norm(high - low))
        self.offset = 1e-4 * diagonal if offset is None else offset
        self.threads = max(1, torch.get_num_threads() if threads is None else int(threads))

    def origins(self, points: Tensor, geometric_normals: Tensor, directions: Tensor) -> Tensor:
        """Ray starts ``(N, 3)``: ``points`` moved off the surface to the side ``directions`` leave by."""
        side = torch.sign((geometric_normals * directions).sum(-1, keepdim=True))
        return points + self.offset * side * geometric_normals

    def blocked(self, origins: np.ndarray, directions: np.ndarray, limits: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the ray from each of ``origins`` ``(N, 3)`` (world frame) along unit
        ``directions`` ``(N, 3)`` meets the mesh within ``limits`` ``(N,)`` (inf: at any distance;
        numpy arrays of any float type, queried in float32)."""
        origins = np.ascontiguousarray(origins - self._centre, dtype=np.float32)
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        limits = np.ascontiguousarray(np.maximum(limits, 0.0), dtype=np.float32)  # embree: tfar < 0 reads as blocked
        import threading

        # parallel only from the main thread: render_relit's chunk workers call this already in
        # parallel (threads of threads would oversubscribe the cores)
        parallel = len(origins) >= 1 << 15 and threading.current_thread() is threading.main_thread()
        parts = np.array_split(np.arange(len(origins)), self.threads) if parallel else [None]

        def query(part):
            index = slice(None) if part is None else slice(part[0], part[-1] + 1)
            return self._scene.run(origins[index], directions[index], dists=limits[index], query="OCCLUDED") != -1

        if len(parts) == 1:
            return query(parts[0])
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(len(parts)) as pool:
            return np.concatenate(list(pool.map(query, parts)))

    def visible(self, points: Tensor, geometric_normals: Tensor, directions: Tensor,
                distances: Optional[Tensor] = None) -> Tensor:
        """``(N,)`` bool: nothing blocks the ray from each point along unit ``directions`` ``(N, 3)``
        (up to ``distances`` ``(N,)`` when given, e.g. a point light's distance)."""
        if len(points) == 0:
            return torch.zeros(0, dtype=torch.bool, device=points.device)
        origins = self.origins(points, geometric_normals, directions).detach().cpu().numpy()
        rays = directions.detach().cpu().numpy()
        if distances is None:
            limits = np.full(len(origins), np.inf, np.float32)
        else:
            limits = distances.detach().cpu().double().numpy() - self.offset
        return torch.as_tensor(~self.blocked(origins, rays, limits), device=points.device)
