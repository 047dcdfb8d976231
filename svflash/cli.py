"""The ``svflash`` command. Every subcommand takes Hydra-style ``key=value`` arguments.

    svflash run capture=DIR output=DIR [group=option] [key=value ...] [-m for sweeps]
    svflash render result=DIR (cameras=COLMAP_MODEL_DIR | turntable=N) [lights=JSON] [envmap=EXR] out=DIR [json=FILE]
    svflash synth out=DIR [mesh=bumpy_sphere|sphere|torus|twisted_box|FILE] [num_photos=24 ...]
    svflash plugins [KIND/NAME] [json=FILE]
    svflash export result=DIR format=exr|gltf|ply|all out=DIR
    svflash report result=DIR [out=FILE]
    svflash sweep-report DIR
    svflash check capture=DIR [json=FILE]
    svflash calibrate checkerboard=DIR balls=DIR ball_radius_mm=R [board=DIR] out=flash.yaml
    svflash masks capture=DIR [out=DIR] [overwrite=false]

Every command also takes ``progress=true|false`` (progress bars on or off) and ``json=FILE`` (a
JSON summary of what it did, written atomically): ``svflash.config.COMMON_KEYS``.

User mistakes (bad keys, values, files, paths that cannot be written) print one error naming
the key or file and exit 2; Ctrl-C prints one line and exits 130.
"""
# Each command lives in svflash.commands (svflash.commands.HANDLERS); this module only dispatches.
from __future__ import annotations

import logging
import sys
from typing import List, Optional

from svflash.commands import COMMANDS, fail, handler, report_interrupted

__all__ = ["main"]


def _usage() -> str:
    lines = ["usage: svflash COMMAND [key=value ...]", "", "commands:"]
    lines += [f"  {name:<13} {text}" for name, text in COMMANDS.items()]
    lines += ["", "`svflash run --help` shows the run config and its groups."]
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    command, arguments = argv[0], argv[1:]
    if command not in COMMANDS:
        return fail(f"unknown command {command!r}; commands: {', '.join(COMMANDS)}")
    if command != "run" and any(a in ("-h", "--help") for a in arguments):
        print(f"svflash {command}: {COMMANDS[command]}\n{__doc__}")
        return 0
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s] %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    from svflash.errors import InterruptWatch, UserError
    from svflash.io.outputs import describe_os_error
    from svflash.progress import kept_setting

    watch = InterruptWatch()  # every command: a Ctrl-C inside a C call (OpenGL via ctypes) is another exception
    try:
        with watch, kept_setting():  # progress=false holds for this command only
            return handler(command)(arguments)
    except KeyboardInterrupt:
        return report_interrupted(command)
    except UserError as error:
        return report_interrupted(command) if watch.seen else fail(str(error))
    except OSError as error:  # a path that cannot be written or read (full disk, read-only, ...)
        return report_interrupted(command) if watch.seen else fail(describe_os_error(error))
    except SystemExit as stop:  # a run's job has said its one line already (exit 2 or 130)
        if isinstance(stop.code, int) and not isinstance(stop.code, bool):
            return stop.code
        raise
    except Exception:
        if not watch.seen:
            raise
        return report_interrupted(command)



if __name__ == "__main__":
    sys.exit(main())
