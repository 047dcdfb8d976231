"""The commands of ``svflash``: the top layer, one module per command.

Each module parses its ``key=value`` arguments (``svflash.config.parse_options``), calls the
library and prints what it did; ``HANDLERS`` maps a command's name to ``(module, function)``,
imported only when the command runs (``svflash.cli.main`` dispatches). Nothing below this
package (the library: data, maths, stages, the pipeline) imports it.
"""
from __future__ import annotations

import importlib
from typing import Callable, Dict, List, Tuple

__all__ = ["COMMANDS", "HANDLERS", "handler", "fail", "report_interrupted"]

COMMANDS: Dict[str, str] = {
    "run": "run the configured reconstruction on a capture",
    "render": "render a result for COLMAP cameras or a turntable: flash, point, directional or env-map lights",
    "synth": "write a synthetic capture (with ground truth) in the capture format",
    "plugins": "list the registered stages, their distributions, and plugins that failed to load; "
               "plugins KIND/NAME: one stage's config keys (type, default, range, help) and its contract",
    "export": "export a result as textures (EXR), glTF 2.0 (.glb) and per-vertex PLY",
    "report": "write a self-contained HTML report of a finished run",
    "sweep-report": "tabulate and plot the jobs of a sweep (svflash run -m ...)",
    "check": "check a capture: photos, poses, exposures, saturation, flash SNR, specular coverage",
    "calibrate": "calibrate intrinsics and the flash position from checkerboard and chrome-ball photos",
    "masks": "an object mask per photo for photos that have none (flash-lit threshold, GrabCut, SfM seeds)",
}
HANDLERS: Dict[str, Tuple[str, str]] = {
    "run": ("svflash.commands.run", "command_run"),
    "render": ("svflash.commands.render", "command_render"),
    "synth": ("svflash.commands.synth", "command_synth"),
    "plugins": ("svflash.commands.plugins", "command_plugins"),
    "export": ("svflash.commands.export", "command_export"),
    "report": ("svflash.commands.report", "command_report"),
    "sweep-report": ("svflash.commands.report", "command_sweep_report"),
    "check": ("svflash.commands.check", "command_check"),
    "calibrate": ("svflash.commands.calibrate", "command_calibrate"),
    "masks": ("svflash.commands.masks", "command_masks"),
}


def fail(message: str) -> int:
    """A command's one error line on stderr; returns the exit status, 2."""
    import sys

    print(f"svflash: error: {message}", file=sys.stderr)
    return 2


def report_interrupted(command: str) -> int:
    """A command the user interrupted: its one line on stderr; returns the exit status, 130."""
    import sys

    from svflash.errors import INTERRUPTED

    print(f"svflash: {INTERRUPTED if command == 'run' else 'interrupted'}", file=sys.stderr)
    return 130


def handler(command: str) -> Callable[[List[str]], int]:
    """The function of ``command`` (a key of ``HANDLERS``), imported now."""
    module, function = HANDLERS[command]
    return getattr(importlib.import_module(module), function)
