"""The exports' frame: y up, as glTF requires (and OBJ and most viewers expect).

svflash works in the capture's world frame, where ``up`` (``[0, 0, 1]`` by default, the same
``up=`` as ``svflash render``'s turntable) is the object's up. Every export (glb, OBJ, PLY and
the object-space normal map) is written in one frame: the world turned by the smallest rotation
that takes ``up`` to +y; for the default, ``(x, y, z) -> (x, z, -y)``, so the object's +z becomes
+y, as Blender's own glTF exporter does. Blender's glTF and OBJ importers turn +y back to its
+z, so an object captured upright stands upright in Blender, MeshLab and glTF viewers.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from svflash.config import ConfigError

__all__ = ["up_to_y_rotation"]


def up_to_y_rotation(up: Sequence[float]) -> np.ndarray:
    """``(3, 3)`` proper rotation ``R`` (``export = R @ world``) of least angle taking the unit
    ``up`` ``(3,)`` to +y; about +x by 180° when ``up`` is -y."""
    vector = np.asarray(up, dtype=np.float64).reshape(-1)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)) or np.linalg.norm(vector) == 0:
        raise ConfigError(f"up={[float(v) for v in np.ravel(up)]}: give a non-zero axis [x, y, z] "
                          "(the object's up in the "
                          "capture's frame; default [0, 0, 1])")
    vector = vector / np.linalg.norm(vector)
    target = np.array([0.0, 1.0, 0.0])
    cosine = float(vector @ target)
    if cosine < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(vector, target)
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + cross + cross @ cross / (1.0 + cosine)       # Rodrigues, sin and cos from the vectors
