"""The silhouette cover's options (svflash.geometry.silhouette.cover_step), as both geometry
stages declare them."""
from __future__ import annotations

from svflash.config import value_range

__all__ = ["cover_rounds_option", "cover_step_option", "SilhouetteCover"]


def cover_rounds_option(default: int):
    """``cover_rounds``: rounds of the silhouette cover after each geometry step (0: off)."""
    return value_range(default, 0, 64, help="at the end, on the result: rounds of moving the contour vertices "
                                            "beside uncovered mask pixels out along their normals, within half a "
                                            "pixel of the masks (svflash.geometry.silhouette.cover_mask_edges; "
                                            "0: off)")


def cover_step_option():
    """``cover_step``: the cover's move per round, in pixel footprints."""
    return value_range(0.04, 0.0, 1.0, help="the silhouette cover's move per round, in pixels "
                                                        "on the object")


class SilhouetteCover:
    """A geometry stage's ``finish``: the result's silhouettes made to cover the masks
    (``svflash.geometry.silhouette.covered_state`` with the stage's ``cover_rounds`` and
    ``cover_step``). Listed before ``Stage`` among the bases."""

    def finish(self, capture, state):
        from svflash.geometry.silhouette import covered_state

        return covered_state(capture, state, self.cfg.cover_rounds, self.cfg.cover_step)
