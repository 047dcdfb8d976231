"""Example svflash plugin: shading normals from iteratively averaged geometric normals."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from svflash.config import value_range
from svflash.geometry.mesh import safe_normalize
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State


def average_over_neighbours(values: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(P, D)`` mean of each vertex's value and its face neighbours' values (one ring)."""
    total = values.clone()
    count = torch.ones(values.shape[0], 1, dtype=values.dtype, device=values.device)
    for a in range(3):
        for b in range(3):
            if a != b:
                total.index_add_(0, faces[:, a], values[faces[:, b]])
                count.index_add_(0, faces[:, a], torch.ones_like(count[faces[:, b]]))
    return total / count


@register("normals", "smooth")
class SmoothNormals(Stage):
    """Shading normals = geometric normals averaged over the one-ring, `iterations` times."""

    @dataclass
    class Config:
        iterations: int = value_range(2, 0, 100, help="averaging passes")

    outputs = ("normals",)

    def __call__(self, capture: Capture, state: State) -> State:
        normals = state.geometric_normals()
        for _ in range(self.cfg.iterations):
            normals = safe_normalize(average_over_neighbours(normals, state.faces))
        return state.replace(normals=normals, info={"smoothing_iterations": self.cfg.iterations})
