"""The UV atlas (svflash.export.atlas) on the bundled example's mesh and on a 40k-vertex mesh
(Spot, ../shared/data/meshes, remeshed as svflash's results are): the share of the texture it
uses, the free texels between charts, and baking per-vertex colours onto it; and, on the bundled
mesh's charts in a small texture, the packer's density search against a slow scan, and its
charts' gaps texel by texel."""
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import binary_dilation, map_coordinates, maximum_filter, minimum_filter
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from svflash.errors import UserError
from svflash.export.atlas import (  # PADDING: the free texels between two charts
    COVERAGE_STEP,
    COVERAGE_TARGETS,
    PADDING,
    build_atlas,
    pack_charts,
    xatlas_charts,
)
from svflash.export.bake import dilate, interpolate, rasterize_uv

REPO = Path(__file__).resolve().parents[2]
RESOLUTION = 1024     # svflash export's default
DILATION = 4          # svflash export's dilation of the baked maps (writer.DILATION_TEXELS)
MIN_COVERAGE = 0.70   # issue 16, item 4 (xatlas's packing: 0.66 here, 0.62 on spot, 0.53 on the bunny at 40k)


def bundled_mesh():
    import trimesh

    mesh = trimesh.load(REPO / "tests" / "data" / "bumpy_sphere" / "mesh.ply", process=False, force="mesh")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def spot_40k():
    """The shared Spot made watertight (benchmarks/scenes.py) and remeshed to 40,000 vertices,
    svflash's default target_vertices (benchmarks/atlas.py's ``spot``)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from scenes import load_shape  # noqa: E402 (benchmarks/scenes.py)

    from svflash.geometry.surface import remesh

    return remesh(*load_shape("spot"), 40000, "isotropic")


@pytest.fixture(scope="module", params=["bundled_example", "spot_40k"])
def case(request):
    vertices, faces = bundled_mesh() if request.param == "bundled_example" else spot_40k()
    atlas = build_atlas(vertices, faces, RESOLUTION)  # the default padding, as svflash export uses it
    face_map, bary_map = rasterize_uv(atlas.uvs, atlas.faces, RESOLUTION, RESOLUTION)
    return {"name": request.param, "vertices": vertices, "faces": faces, "atlas": atlas, "face_map": face_map,
            "bary_map": bary_map}


def test_atlas_uses_70_percent_of_the_texture(case):
    coverage = (case["face_map"] >= 0).mean()
    print(f"{case['name']}: {len(case['vertices'])} vertices, coverage {coverage:.3f}")
    assert coverage >= MIN_COVERAGE


def test_atlas_is_the_input_split_along_seams(case):
    atlas, vertices, faces = case["atlas"], case["vertices"], case["faces"]
    np.testing.assert_array_equal(atlas.source[atlas.faces], faces)  # same triangles, order and corners
    np.testing.assert_array_equal(atlas.vertices, vertices[atlas.source])
    assert np.isfinite(atlas.uvs).all() and atlas.uvs.min() >= 0 and atlas.uvs.max() <= 1
    assert len(np.unique(atlas.faces)) == len(atlas.uvs)  # every split vertex is used


def piece_of_face(atlas) -> np.ndarray:
    """``(F,)`` the connected piece of the UV mesh (a chart, or part of a cut one) of each face."""
    faces = atlas.faces
    incidence = coo_matrix((np.ones(faces.size), (np.repeat(np.arange(len(faces)), 3), faces.ravel())),
                           shape=(len(faces), len(atlas.uvs))).tocsr()
    return connected_components(incidence @ incidence.T, directed=False)[1]


def test_charts_are_padding_texels_apart(case):
    """No texel of another chart within PADDING texels (chessboard) of a chart's texel, and
    PADDING / 2 free texels to the image edge; so the bake's first PADDING / 2 rings of dilation,
    all that bilinear lookups from inside a chart read at full resolution, never mix two charts
    (farther rings may, half-way between two charts closer than 2 x DILATION)."""
    atlas, face_map = case["atlas"], case["face_map"]
    covered = face_map >= 0
    piece = piece_of_face(atlas)
    label = np.where(covered, piece[np.maximum(face_map, 0)], -1)
    window = 2 * PADDING + 1
    nearest_high = maximum_filter(label, size=window, mode="constant", cval=-1)
    nearest_low = minimum_filter(np.where(covered, label, label.max() + 1), size=window, mode="constant",
                                 cval=label.max() + 1)
    assert (nearest_high[covered] == label[covered]).all() and (nearest_low[covered] == label[covered]).all()
    edge = PADDING // 2
    assert not covered[:edge].any() and not covered[-edge:].any()
    assert not covered[:, :edge].any() and not covered[:, -edge:].any()
    # the near rings of the dilated maps hold one chart each (a chart's id and its square
    # interpolate to id², a blend of two charts' would not)
    vertex_piece = np.zeros(len(atlas.uvs))
    vertex_piece[atlas.faces.ravel()] = np.repeat(piece + 1.0, 3)
    values = np.stack([vertex_piece, vertex_piece ** 2], axis=-1)
    baked = dilate(interpolate(values, atlas.faces, face_map, case["bary_map"]), covered, DILATION)
    near = binary_dilation(covered, np.ones((3, 3), bool), iterations=PADDING // 2)
    assert near.sum() > covered.sum()
    np.testing.assert_allclose(baked[near, 1], baked[near, 0] ** 2, rtol=1e-9, atol=1e-9)


def test_baking_reproduces_vertex_colours(case):
    """A smooth per-vertex colour, baked (barycentric fill, then the export's dilation) and looked
    up bilinearly at every vertex's UV (seam vertices included, where the lookup reads dilated
    texels): the vertex's colour back, to within what a texel or two of the field's slope allow."""
    atlas, vertices = case["atlas"], case["vertices"]
    size = np.linalg.norm(vertices.max(0) - vertices.min(0))
    phase = 2 * np.pi * (vertices - vertices.min(0)) / size
    colour = 0.5 + 0.4 * np.stack([np.sin(phase[:, 0]), np.cos(phase[:, 1]), np.sin(phase[:, 2] + 1)], axis=-1)
    face_map, covered = case["face_map"], case["face_map"] >= 0
    baked = dilate(interpolate(colour[atlas.source], atlas.faces, face_map, case["bary_map"]), covered, DILATION)
    pixel = atlas.uvs * RESOLUTION - 0.5   # texel (i, j) centred at ((j + 0.5) / W, (i + 0.5) / H)
    looked_up = np.stack([map_coordinates(baked[..., k], [pixel[:, 1], pixel[:, 0]], order=1, mode="nearest")
                          for k in range(3)], axis=-1)
    error = np.abs(looked_up - colour[atlas.source])
    print(f"{case['name']}: vertex colour error mean {error.mean():.4f}, max {error.max():.4f}")
    assert error.max() < 0.02 and error.mean() < 0.002   # charts touching (padding=0): max 0.40


# --------------------------------------------------------------------------------- the packer alone

SMALL = 256           # the bundled mesh's charts in a texture this small: a slow scan of the density is quick
SCAN_STEP = 0.0025


@pytest.fixture(scope="module")
def small_charts():
    return xatlas_charts(*bundled_mesh())


def fits(charts, target: float, padding: int) -> bool:
    try:
        pack_charts(charts, SMALL, padding, targets=(target,))
    except UserError:
        return False
    return True


def test_density_search_finds_the_highest_density_that_fits(small_charts):
    """The coverage target the search settles on is within COVERAGE_STEP of the highest that a
    slow scan (every SCAN_STEP from 0.50 up to the first target) finds to fit, and it fits with one
    within COVERAGE_STEP above it that does not; here that highest lies well between two of
    COVERAGE_TARGETS (the first of them that fits, the packer's choice before the search, is more
    than COVERAGE_STEP lower)."""
    padding = 6
    layout = pack_charts(small_charts, SMALL, padding)
    scanned = np.arange(0.50, COVERAGE_TARGETS[0] + 1e-9, SCAN_STEP)
    best = max(t for t in scanned if fits(small_charts, t, padding))
    first = next(t for t in COVERAGE_TARGETS if fits(small_charts, t, padding))
    print(f"search {layout.target:.4f} ({len(layout.tried)} packs), scan {best:.4f}, first target {first}")
    assert best - COVERAGE_STEP - 1e-9 <= layout.target <= best + SCAN_STEP + 1e-9
    assert first < best - COVERAGE_STEP
    assert (layout.target, True) in layout.tried
    assert any(not fitted and 0 < t - layout.target <= COVERAGE_STEP + 1e-9 for t, fitted in layout.tried)
    face_map, _ = rasterize_uv(layout.uvs, layout.faces, SMALL, SMALL)
    assert abs((face_map >= 0).mean() - layout.target) < 0.01   # the target is about the coverage


@pytest.mark.parametrize("padding", sorted({PADDING, 6}))
def test_packed_charts_never_overlap_and_keep_the_gap(small_charts, padding):
    """Texel by texel, each piece on its own: a texel that a piece's triangles touch (found by
    rasterising the piece alone at 4 x 4 samples per texel, so a subset of the packer's own
    conservative set) has no texel of another piece within ``padding`` texels (chessboard), nor
    is it shared, and lies at least ``padding // 2`` texels from the edge; at the density the
    search chose."""
    layout = pack_charts(small_charts, SMALL, padding)
    piece, fine = piece_of_face(layout), 4
    near = np.zeros((SMALL, SMALL), np.int64)   # per texel: the pieces with a touched texel within `padding`
    touched_by = []
    for k in range(piece.max() + 1):
        face_map, _ = rasterize_uv(layout.uvs, layout.faces[piece == k], SMALL * fine, SMALL * fine)
        touched = (face_map >= 0).reshape(SMALL, fine, SMALL, fine).any(axis=(1, 3))
        assert touched.any()
        touched_by.append(touched)
        near += maximum_filter(touched, size=2 * padding + 1, mode="constant")
    assert len(touched_by) == layout.pieces > 1
    for touched in touched_by:
        assert (near[touched] == 1).all()
    union, edge = np.any(touched_by, axis=0), padding // 2
    assert not union[:edge].any() and not union[-edge:].any()
    assert not union[:, :edge].any() and not union[:, -edge:].any()
