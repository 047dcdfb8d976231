"""``geometry=poisson``: screened Poisson from the current vertices and their shading normals.

Poisson at the paper's depth 9-10 returns a surface much finer than the working mesh (a
10 cm object at depth 9 has ~0.2 mm cells: 39k vertices became 64k, then 147k in the next
iteration), so by default the new surface is remeshed isotropically back to the current
vertex count (``geometry.target_vertices=-1``); 0 keeps Poisson's own resolution.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from svflash.brdf import BrdfModel
from svflash.config import choices, switch, value_range
from svflash.geometry.mesh import safe_normalize
from svflash.geometry.surface import closest_point_transfer, remesh, screened_poisson, trim_low_density
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State
from svflash_plugins.silhouette_options import SilhouetteCover, cover_rounds_option, cover_step_option


@register("geometry", "poisson")
class PoissonGeometry(SilhouetteCover, Stage):
    """New mesh by screened Poisson with the shading normals; fields carried by closest point."""

    @dataclass
    class Config:
        depth: int = value_range(9, 6, 12, help="octree depth (the paper: 9-10)")
        screening: float = value_range(1.0, 0.1, 4.0, help="screening weight alpha: trust in the current positions")
        samples_per_node: float = value_range(1.5, 1.0, 20.0, help="minimum points per octree node")
        trim_density: float = value_range(0.1, 0.0, 1.0, help="drop surface below this x median density")
        threads: int = value_range(1, 1, 64, help="pymeshlab threads (more than 1 is not deterministic)")
        target_vertices: int = value_range(-1, -1, 10_000_000, help="remesh to about this many vertices "
                                           "(-1: as many as the current mesh; 0: as Poisson gives)")
        remesh: str = choices("isotropic", "loop", "none", help="how to reach target_vertices")
        cover_rounds: int = cover_rounds_option(0)
        cover_step: float = cover_step_option()
        silhouettes: bool = switch(False, help="then a uniform offset along the normals matching the masks' "
                                   "areas (with the sub-pixel hull it no longer helps with exact poses, and hurts "
                                   "with SfM poses: benchmarks/geometry.py --silhouettes true)")

    outputs = ("vertices", "faces", "normals", "weights", "observations", "info")

    def __call__(self, capture: Capture, state: State) -> State:
        points = state.vertices.detach().cpu().numpy().astype(np.float64)
        normals = state.shading_normals().detach().cpu().numpy().astype(np.float64)
        vertices, faces, density = screened_poisson(points, normals, self.cfg.depth, self.cfg.screening,
                                                    self.cfg.samples_per_node, self.cfg.threads)
        count = len(vertices)
        vertices, faces = trim_low_density(vertices, faces, density, self.cfg.trim_density)
        trimmed = count - len(vertices)
        target = len(points) if self.cfg.target_vertices < 0 else self.cfg.target_vertices
        vertices, faces = remesh(vertices, faces, target, self.cfg.remesh)
        fields = {}
        if state.normals is not None:
            fields["normals"] = normals
        if state.weights is not None:
            fields["weights"] = state.weights.detach().cpu().numpy().astype(np.float64)
        carried = closest_point_transfer(points, state.faces.cpu().numpy(), fields, vertices) if fields else {}

        def tensor(array):
            return torch.as_tensor(array, dtype=state.dtype, device=state.device)

        new_normals = safe_normalize(tensor(carried["normals"])) if "normals" in carried else None
        from svflash.geometry.silhouette import silhouette_step

        new_vertices, silhouette = silhouette_step(tensor(vertices), torch.as_tensor(faces, device=state.device),
                                                   capture, self.cfg.silhouettes)
        new_weights = None
        if "weights" in carried:
            new_weights = tensor(carried["weights"]).clamp_min(0)
            lobes = new_weights.shape[1] - BrdfModel.of(state).diffuse_bases   # on the simplex
            new_weights[:, :lobes] /= new_weights[:, :lobes].sum(-1, keepdim=True).clamp_min(1e-12)
        info = {"poisson_vertices": int(count), "vertices": int(len(vertices)), "faces": int(len(faces)),
                "trimmed_vertices": int(trimmed), **silhouette}
        return state.replace(vertices=new_vertices, faces=torch.as_tensor(faces, device=state.device),
                             normals=new_normals, weights=new_weights, observations=None, info=info)
