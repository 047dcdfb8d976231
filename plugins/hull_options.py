"""Config fields that init=visual_hull declares and the stages that forward them to it (init=auto,
init=colmap's fallback) declare again, with the same default and range and a help text that
begins with the forwarding stage's ``role`` for the hull. A module without stages, as
``mesh_options``: importing it registers nothing."""
from __future__ import annotations

from svflash.config import value_range
from svflash.geometry.visual_hull import MAX_REJECTIONS

__all__ = ["hull_resolution_option", "mask_subpixel_option", "max_rejections_option"]


def hull_resolution_option():
    """init=visual_hull's ``resolution`` (voxels along the longest side), as a forwarding stage declares it."""
    return value_range(128, 16, 512, help="visual hull voxels along the longest side")


def mask_subpixel_option(role: str):
    """init=visual_hull's ``mask_subpixel`` (the masks' blur), its help beginning ``role: ``."""
    return value_range(1.0, 0.0, 4.0, help=f"{role}: blur (pixels) placing the masks' outlines between pixels; "
                                           "0: binary")


def max_rejections_option(role: str):
    """init=visual_hull's ``max_rejections`` (below ``MAX_REJECTIONS``), its help beginning ``role: ``."""
    return value_range(0.0, 0.0, None, below=MAX_REJECTIONS,
                       help=f"{role}: fraction of the photos that see a voxel allowed to put it outside their "
                            "masks (init=visual_hull's)")
