"""Config fields that init=mesh declares and the stages that forward to it (init=auto) declare
again. A module without stages: importing it registers nothing, so a stage module that needs
these fields does not import another stage's module (which would register that stage under
the importer's name, or as ``runtime``, depending on the import order)."""
from __future__ import annotations

from dataclasses import field

from svflash.config import value_range

__all__ = ["mesh_path_option", "subdivisions_option"]


def mesh_path_option(help: str = "the start mesh (PLY/OBJ, relative to the capture folder); empty: the "
                                 "capture's mesh.ply or mesh.obj"):
    """init=mesh's ``path`` option (also declared by stages that forward it, such as init=auto)."""
    return field(default="", metadata={"help": help})


def subdivisions_option(help: str = "midpoint subdivision levels"):
    """init=mesh's ``subdivisions`` option (also declared by stages that forward it)."""
    return value_range(0, 0, 4, help=help)
