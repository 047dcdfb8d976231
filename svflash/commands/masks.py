"""``svflash masks capture=DIR [out=DIR] [overwrite=false] [seeds=true] [threshold=0.15] [iterations=5]
[working_size=1024] [min_confidence=0.5] [json=FILE]``: an object mask per photo, for photos that have none.

Each photo's mask (``svflash.geometry.auto_masks.auto_mask``): a threshold relative to the photo's
flash-lit level, refined by OpenCV GrabCut, grown into the dim rim where it is brighter than the
room behind it; with a sparse model (``sparse/0``), its points that most photos frame are object
seeds. Writes, in ``out`` (default ``DIR/masks``, where ``svflash run`` reads masks):

    <stem>.png     one per photo, named after its (first) file: 8-bit grey, 255 = object, 0 = not
    masks.json     per photo: the mask file and its sha256, area fraction, confidence, the brightness
                   step across the outline, seeds, flags; the settings; the flagged photos

A photo whose mask looks wrong (empty, touching the image border, an area far from its neighbours'
by pose or photo order, low confidence) is flagged, printed and listed in masks.json; ``svflash
check`` reports the same through ``suspicious_masks``. Refuses (exit 2, nothing written) when
``out`` already holds masks, unless ``overwrite=true`` (which replaces those of these photos).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List

import numpy as np

from svflash.config import CommandOptions, output_path, switch, value_range
from svflash.geometry.auto_masks import MaskSettings

DEFAULTS = MaskSettings()

__all__ = ["MasksOptions", "command_masks"]


@dataclass
class MasksOptions(CommandOptions):
    capture: str = "???"
    out: str = output_path("dir", help="the folder for the masks and masks.json (default: DIR/masks)")
    overwrite: bool = switch(False, help="replace the masks already in out= (else refuse, and write nothing)")
    seeds: bool = switch(True, help="use the sparse model's points (sparse/0) that most photos frame as object seeds")
    threshold: float = value_range(DEFAULTS.fraction, 0.001, 0.9,
                                   help="object where luminance >= threshold x the photo's flash-lit level (its "
                                        "99th percentile) near its flash-lit core, before GrabCut")
    iterations: int = value_range(DEFAULTS.iterations, 0, 100,
                                  help="GrabCut iterations (0: the threshold and rim growth only)")
    working_size: int = value_range(DEFAULTS.working_size, 32, 65536,
                                    help="GrabCut runs on the photo scaled so that its longer side is at most this "
                                         "many pixels")
    min_confidence: float = value_range(DEFAULTS.min_confidence, 0.0, 1.0,
                                        help="masks of lower confidence are flagged")


def command_masks(arguments: List[str]) -> int:
    """The ``svflash masks`` command (arguments are ``key=value`` strings)."""
    from svflash.config import parse_options
    from svflash.io.outputs import write_json_summary
    from svflash.masks import make_masks

    options = parse_options(MasksOptions, arguments, "masks")
    settings = MaskSettings(fraction=options.threshold, iterations=options.iterations,
                            working_size=options.working_size, min_confidence=options.min_confidence)
    summary = make_masks(options.capture, options.out or None, settings, options.seeds, options.overwrite,
                         options.progress)
    write_json_summary(options.json, summary)
    flagged = summary["flagged"]
    confidences = [e["confidence"] for e in summary["photos"]]
    print(f"svflash masks: wrote {len(summary['photos'])} masks to {summary['out']} in {summary['seconds']:.1f} s "
          f"(median confidence {float(np.median(confidences)):.2f}, {len(flagged)} flagged"
          + (f", {summary['seed_points']} seed points from {summary['model']}" if summary["seed_points"] else "")
          + ")")
    for entry in summary["photos"]:
        if entry["flags"]:
            print(f"  {Path(summary['out']) / entry['mask']}: {'; '.join(entry['flags'])} (photo {entry['photo']})")
    return 0
