"""``svflash synth out=DIR [mesh=bumpy_sphere|sphere|torus|twisted_box|FILE] [num_photos=24 ...]``."""
from __future__ import annotations

from typing import List

from svflash.config import parse_options
from svflash.io.outputs import write_json_summary

__all__ = ["command_synth"]


def command_synth(arguments: List[str]) -> int:
    from svflash.synth import SynthOptions, make_capture

    options = parse_options(SynthOptions, arguments, "synth")
    summary = make_capture(options, progress=options.progress)
    print(f"wrote a synthetic capture of {summary['photos']} photos ({summary['vertices']} vertices) "
          f"to {summary['out']}; ground truth in {summary['out']}/ground_truth")
    write_json_summary(options.json, summary)
    return 0

