"""A UV atlas of the final mesh with xatlas.

xatlas cuts the mesh into charts and packs them into one square atlas; vertices on chart
seams are duplicated. It sees the mesh centred and scaled to a bounding-box diagonal of
``ATLAS_DIAGONAL``: xatlas's chart growing is not scale-invariant (a 9 cm object in metres,
40k vertices, came out as 3,800 charts of a few texels each, covering 2.5% of the texture;
the same mesh at 10 units: 176 charts, 59%), and UVs do not depend on the scale. UVs follow
glTF: (0, 0) is the top-left corner of the image, u to the
right, v down, texel (row i, column j) centred at ``((j + 0.5)/W, (i + 0.5)/H)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from svflash.errors import UserError

__all__ = ["UvMesh", "ATLAS_DIAGONAL", "build_atlas", "atlas_coordinates"]

ATLAS_DIAGONAL = 10.0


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


def atlas_coordinates(vertices: np.ndarray) -> np.ndarray:
    """``(P, 3)`` float32 positions for xatlas: ``vertices`` ``(P, 3)`` centred on their bounding
    box and scaled to a diagonal of ``ATLAS_DIAGONAL`` (a degenerate box is left unscaled)."""
    low, high = vertices.min(0), vertices.max(0)
    diagonal = float(np.linalg.norm(high - low))
    scale = ATLAS_DIAGONAL / diagonal if diagonal > 0 else 1.0
    return np.ascontiguousarray((vertices - 0.5 * (low + high)) * scale, np.float32)


def build_atlas(vertices: np.ndarray, faces: np.ndarray, resolution: int, padding: int = 4) -> UvMesh:
    """Parametrise ``vertices (P, 3)``, ``faces (F, 3)`` into one ``resolution``² atlas with
    ``padding`` texels (at that resolution) between charts."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(atlas_coordinates(np.asarray(vertices, np.float64)), np.ascontiguousarray(faces, np.uint32))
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
