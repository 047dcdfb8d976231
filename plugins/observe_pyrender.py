"""``observe=pyrender``: rasterise the mesh in every photo and collect per-vertex samples."""
from __future__ import annotations

from dataclasses import dataclass

from svflash.config import choices, switch, value_range
from svflash.registry import register
from svflash.render.observe import VisibilityOptions, observe
from svflash.stage import Stage
from svflash.types import Capture, State


@register("observe", "pyrender")
class PyrenderObserve(Stage):
    """Per-vertex visibility, radiance and light/view geometry by pyrender depth tests."""

    @dataclass
    class Config:
        platform: str = choices("auto", "egl", "osmesa", help="headless OpenGL platform")
        edge_factor: float = value_range(0.5, 0.0, 10.0, help="depth tolerance in mean edge lengths")
        pixel_factor: float = value_range(1.0, 0.0, 50.0, help="depth tolerance in pixel footprints")
        supersample: int = value_range(2, 1, 4, help="depth map resolution / photo resolution")
        min_cos_view: float = value_range(0.0, -1.0, 1.0, help="minimum cosine between normal and view")
        flash_shadows: bool = switch(True, help="drop samples in the shadow of the photo's own flash (a shadow "
                                     "ray each)")
        edge_margin: float = value_range(0.5, 0.0, 8.0, help="drop samples within this many photo pixels of a "
                                         "silhouette or an occluding edge (0 = keep them)")

    outputs = ("observations", "info")

    def __call__(self, capture: Capture, state: State) -> State:
        options = VisibilityOptions(self.cfg.edge_factor, self.cfg.pixel_factor, self.cfg.min_cos_view,
                                    self.cfg.platform, self.cfg.supersample, self.cfg.flash_shadows,
                                    self.cfg.edge_margin)
        observations = observe(capture, state.vertices, state.faces, options, progress=True)
        counts = observations.counts_per_vertex()
        info = dict(observations=len(observations),
                    unobserved_vertices=int((counts == 0).sum()),
                    mean_observations_per_vertex=float(counts.float().mean()))
        return state.replace(observations=observations, info=info)
