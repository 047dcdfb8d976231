"""``svflash export result=DIR out=DIR [format=all|exr|gltf|ply] [resolution=1024] [up=[0,0,1]] [json=FILE]``.

What each format writes: ``svflash.export.writer``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

from svflash.config import CommandOptions, choices, output_path, parse_options, value_range
from svflash.io.outputs import refuse_writing_over_inputs, write_json_summary

__all__ = ["ExportOptions", "command_export"]


@dataclass
class ExportOptions(CommandOptions):
    result: str = "???"
    out: str = output_path("dir", "???")
    format: str = choices("all", "exr", "gltf", "ply", help="what to write")
    resolution: int = value_range(1024, 16, 16384, help="texture width = height in texels")
    up: List[float] = field(default_factory=lambda: [0.0, 0.0, 1.0],
                            metadata={"length": 3, "help": "the object's up in the capture's frame; it becomes the "
                                                           "exports' +y"})


def _formats(name: str) -> set:
    return {"exr", "gltf", "ply"} if name == "all" else {name}


def command_export(arguments: List[str]) -> int:
    """The ``svflash export`` command (arguments are ``key=value`` strings)."""
    from svflash.export.writer import export_result  # after the options are checked: it imports torch

    options = parse_options(ExportOptions, arguments, "export")
    refuse_writing_over_inputs(options.out, "out")     # mesh.ply and the textures would replace a run's or a capture's
    summary = export_result(options.result, options.out, _formats(options.format), options.resolution,
                            progress=options.progress, up=options.up)
    write_json_summary(options.json, summary)
    print(f"svflash export: wrote {len(summary['files'])} files to {options.out} in {summary['seconds']:.1f} s "
          f"(vertex GGX fit error mean {summary['vertex_fit_error']['mean']:.3f})")
    return 0

