"""A UV atlas of the final mesh with xatlas.

xatlas cuts the mesh into charts and packs them into one square atlas; vertices on chart
seams are duplicated. UVs follow glTF: (0, 0) is the top-left corner of the image, u to the
right, v down, texel (row i, column j) centred at ``((j + 0.5)/W, (i + 0.5)/H)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from svflash.errors import UserError

__all__ = ["UvMesh", "build_atlas"]


@dataclass(frozen=True)
class UvMesh:
    """The mesh split along the atlas seams.

    Attributes:
        vertices: ``(V, 3)`` float64 positions.
        faces: ``(F, 3)`` int64, the input's faces in the same order (indices into ``vertices``).
        uvs: ``(V, 2)`` float64 in [0, 1], glTF convention (v down).
        source: ``(V,)`` int64 index of each vertex in the input mesh (to carry its fields).
    """
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    source: np.ndarray


def build_atlas(vertices: np.ndarray, faces: np.ndarray, resolution: int, padding: int = 4) -> UvMesh:
    """Parametrise ``vertices (P, 3)``, ``faces (F, 3)`` into one ``resolution``² atlas with
    ``padding`` texels (at that resolution) between charts."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = int(resolution)
    pack.padding = int(padding)
    pack.bilinear = True
    pack.blockAlign = False
    atlas.generate(pack_options=pack)
    if atlas.atlas_count != 1:
        raise UserError(f"the UV atlas needs {atlas.atlas_count} pages at resolution={resolution}; "
                        "raise resolution=")
    source, new_faces, uvs = atlas[0]
    return UvMesh(vertices=np.asarray(vertices, np.float64)[source.astype(np.int64)],
                  faces=new_faces.astype(np.int64), uvs=uvs.astype(np.float64), source=source.astype(np.int64))
