"""svflash_plugins.hull_options: the visual hull's keys as init=auto and init=colmap declare them again."""
import dataclasses

import pytest

from svflash.geometry.visual_hull import MAX_REJECTIONS
from svflash_plugins.hull_options import hull_resolution_option, mask_subpixel_option, max_rejections_option
from svflash_plugins.init_auto import AutoInit
from svflash_plugins.init_colmap import ColmapInit
from svflash_plugins.init_visual_hull import VisualHullInit

HULL_KEYS = ("resolution", "mask_subpixel", "max_rejections")


def _fields(config) -> dict:
    return {item.name: item for item in dataclasses.fields(config)}


@pytest.mark.parametrize("stage", [AutoInit, ColmapInit])
@pytest.mark.parametrize("key", HULL_KEYS)
def test_forwarded_keys_keep_the_hull_default_and_range(stage, key):
    forwarded, own = _fields(stage.Config)[key], _fields(VisualHullInit.Config)[key]
    assert forwarded.default == own.default
    assert forwarded.metadata["range"] == own.metadata["range"]
    assert forwarded.metadata.get("below") == own.metadata.get("below")


def test_help_begins_with_the_role():
    assert mask_subpixel_option("visual hull").metadata["help"] == (
        "visual hull: blur (pixels) placing the masks' outlines between pixels; 0: binary")
    rejections = max_rejections_option("visual hull fallback")
    assert rejections.metadata["help"] == ("visual hull fallback: fraction of the photos that see a voxel allowed "
                                           "to put it outside their masks (init=visual_hull's)")
    assert rejections.metadata["below"] == MAX_REJECTIONS
    assert hull_resolution_option().metadata["help"] == "visual hull voxels along the longest side"


def test_each_call_is_a_new_field():
    assert mask_subpixel_option("a") is not mask_subpixel_option("a")
    assert (_fields(AutoInit.Config)["mask_subpixel"].metadata["help"]
            != _fields(ColmapInit.Config)["mask_subpixel"].metadata["help"])
