"""A UV atlas of the final mesh: xatlas's charts, packed here.

xatlas cuts the mesh into charts and flattens each one (LSCM, or an unfolding where that
fails); vertices on chart seams are duplicated. It sees the mesh centred and scaled to a
bounding-box diagonal of ``ATLAS_DIAGONAL``: xatlas's chart growing is not scale-invariant (a
9 cm object in metres, 40k vertices, came out as 3,800 charts of a few texels each, covering
2.5% of the texture; the same mesh at 10 units: 176 charts, 59%), and UVs do not depend on the
scale. UVs follow glTF: (0, 0) is the top-left corner of the image, u to the right, v down,
texel (row i, column j) centred at ``((j + 0.5)/W, (i + 0.5)/H)``.

Packing (``pack_charts``). xatlas's own packer used 45-66% of the texture on benchmarks/atlas.py's
meshes (random positions,
2·padding texels plus a bilinear ring between charts, an atlas of any aspect squashed into the
square). Here every chart gets the same texel density (its UV area scaled to its 3D area), and
the charts are placed one by one, largest first, each where it touches the texture's corner
(0, 0) most closely (the free position of least row + column) in the best of four quarter
turns: "bottom-left fill" on a bitmap of the texture, each position tested exactly
(``cv2.matchTemplate`` correlates the chart's mask with the occupied texels; small charts,
their bounding box with a summed-area table). A chart that fits nowhere is cut in two across
its long axis (both halves keep their UVs: no distortion, one seam more), at most
``MAX_CUTS`` + charts / ``CHARTS_PER_CUT`` times, never into pieces under ``MIN_PIECE_FACES``
faces. The texel density is searched for: at coverage target t the charts' area is
t·resolution² texels (t is about the coverage the bake then measures); the targets of
``COVERAGE_TARGETS`` are tried in turn, highest first, until every piece fits at one, and then the
interval up to the one above it that failed is halved, keeping the highest target that fitted,
until it is at most ``COVERAGE_STEP`` wide (a mesh that fits at 0.70 but not at 0.71 gets
0.70-0.705, not the next target down). Whether everything fits is not strictly monotonic in t
(the packing is greedy), so this finds a target that fits with one that fails within
``COVERAGE_STEP`` above it, not always the highest that fits.

Padding (``PADDING``). A chart owns the texels within ``ceil(padding / 2)`` rings of the texels
its triangles touch, and no texel has two owners, so between the texel centres of two charts
lie at least ``padding`` free texels (and ``padding / 2`` to the image edge, glTF's clamp). The
bake's dilation (4 rings) fills the first ``padding / 2`` rings around a chart from that chart
alone; farther rings may blend two charts half-way between them. With ``PADDING`` = 4, the two
clean rings hold all that bilinear lookups from inside a chart read at full resolution; lookups
at the first mip level, within a texel of a seam, may read a blend (xatlas's packing left 7 to
11 free texels: three or more clean rings). ``padding`` = 6 keeps that first mip level clean, at
some coverage (on benchmarks/atlas.py's held-out meshes, 0.58-0.74 instead of 0.65-0.74).
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from svflash.errors import UserError

__all__ = ["UvMesh", "ATLAS_DIAGONAL", "PADDING", "CHART_OPTIONS", "COVERAGE_TARGETS", "COVERAGE_STEP", "MAX_CUTS",
           "CHARTS_PER_CUT",
           "MIN_PIECE_FACES", "Charts", "Layout", "build_atlas", "atlas_coordinates", "xatlas_charts", "pack_charts"]

ATLAS_DIAGONAL = 10.0
PADDING = 4
# xatlas.ChartOptions fields to set; none: xatlas's defaults chart as before (benchmarks/atlas.py
# measured the alternatives: none packs reliably better, and max_iterations=2, the best on the
# tuning meshes, made 4x more charts on a held-out one).
CHART_OPTIONS: Dict[str, float] = {}
# the first (the most tried) fits the tuning meshes of benchmarks/atlas.py; 0.77 fits two of three,
# with ~3x the cuts; below the first that fits, the search halves the interval to the one above it
COVERAGE_TARGETS = (0.74, 0.71, 0.68, 0.65, 0.62, 0.58, 0.54, 0.50, 0.40, 0.30, 0.20, 0.10, 0.05)
COVERAGE_STEP = 0.005  # the search stops where a target that fits is at most this below one that fails
MAX_CUTS = 16          # cuts allowed: this many, plus one per CHARTS_PER_CUT charts xatlas made
CHARTS_PER_CUT = 4
MIN_PIECE_FACES = 16
_SMALL_BOX = 40 * 40   # pieces whose padded box is at most this many texels go first by their box
_BOX_MAPS = 64         # free-position maps of box sizes kept at once (at most 256 MB of them)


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


@dataclass(frozen=True)
class Charts:
    """xatlas's charts, before packing: ``source (V,)``, ``faces (F, 3)`` (input order) into the
    split vertices, ``uvs (V, 2)`` with one texel density everywhere (UV area = 3D area of the
    mesh in ``atlas_coordinates``), ``face_chart (F,)`` and ``count``."""
    source: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    face_chart: np.ndarray
    count: int


def _triangle_areas(corners: np.ndarray) -> np.ndarray:
    """Areas ``(F,)`` of triangles ``(F, 3, 2 or 3)``."""
    first, second = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    if corners.shape[-1] == 2:
        return 0.5 * np.abs(first[:, 0] * second[:, 1] - first[:, 1] * second[:, 0])
    return 0.5 * np.linalg.norm(np.cross(first, second), axis=-1)


def xatlas_charts(vertices: np.ndarray, faces: np.ndarray, chart_options: Optional[Dict[str, float]] = None,
                  resolution: int = 1024) -> Charts:
    """Cut and flatten ``vertices (P, 3)``, ``faces (F, 3)`` with xatlas (its ChartOptions
    ``CHART_OPTIONS``, or ``chart_options``); xatlas also packs, and its layout is undone: each
    chart is rescaled so that its UV area equals its 3D area (xatlas stretches charts to whole
    texels and its atlas to the square)."""
    import xatlas

    positions = atlas_coordinates(np.asarray(vertices, np.float64))
    atlas = xatlas.Atlas()
    atlas.add_mesh(positions, np.ascontiguousarray(faces, np.uint32))
    options = xatlas.ChartOptions()
    for name, value in (CHART_OPTIONS if chart_options is None else chart_options).items():
        setattr(options, name, value)
    pack = xatlas.PackOptions()
    pack.resolution = int(resolution)
    pack.padding = 1
    atlas.generate(chart_options=options, pack_options=pack)
    source, new_faces, uvs = atlas[0]
    _, vertex_chart = atlas.get_mesh_vertex_assignment(0)
    source, new_faces = source.astype(np.int64), new_faces.astype(np.int64)
    uvs = uvs.astype(np.float64) * [atlas.width, atlas.height]
    face_chart = vertex_chart.astype(np.int64)[new_faces[:, 0]]
    count = int(face_chart.max()) + 1 if len(face_chart) else 0
    area_3d = np.bincount(face_chart, _triangle_areas(positions.astype(np.float64)[source][new_faces]), count)
    area_uv = np.bincount(face_chart, _triangle_areas(uvs[new_faces]), count)
    scale = np.sqrt(area_3d / np.where(area_uv > 0, area_uv, np.inf))
    vertex_scale = np.zeros(len(uvs))
    vertex_scale[new_faces.ravel()] = scale[np.repeat(face_chart, 3)]
    return Charts(source=source, faces=new_faces, uvs=uvs * vertex_scale[:, None], face_chart=face_chart, count=count)


# --------------------------------------------------------------------------------- masks

def _touched(corners: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(height, width)`` bool: the texels (texel (i, j) = the square [j, j+1] x [i, i+1]) that
    triangles ``corners (F, 3, 2)`` (texel units) overlap, or a little more (conservative
    rasterisation: a texel whose centre is inside the triangle with each edge pushed out by half
    a texel, within the triangle's bounding texels), and the texels of their corners. Row by row:
    each (triangle, row) gives a span of texels."""
    touched = np.zeros((height, width), bool)
    flat = corners.reshape(-1, 2)
    touched[np.clip(np.floor(flat[:, 1]).astype(np.int64), 0, height - 1),
            np.clip(np.floor(flat[:, 0]).astype(np.int64), 0, width - 1)] = True
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    signed = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = np.abs(signed) > 1e-12
    a, b, c, signed = a[keep], b[keep], c[keep], signed[keep]
    b, c = np.where(signed[:, None] > 0, b, c), np.where(signed[:, None] > 0, c, b)   # counter-clockwise
    low = np.maximum(np.floor(np.minimum(np.minimum(a, b), c)).astype(np.int64), 0)
    high = np.minimum(np.floor(np.maximum(np.maximum(a, b), c)).astype(np.int64), [width - 1, height - 1])
    rows = np.maximum(high[:, 1] - low[:, 1] + 1, 0)
    owner = np.repeat(np.arange(len(rows)), rows)
    y = low[owner, 1] + np.arange(len(owner)) - np.repeat(np.cumsum(rows) - rows, rows)
    centre_y = y + 0.5
    left = np.full(len(owner), -np.inf)
    right = np.full(len(owner), np.inf)
    for p, q in ((a, b), (b, c), (c, a)):   # inside: dx (cy - py) - dy (cx - px) >= -(|dx| + |dy|) / 2
        d = (q - p)[owner]
        bound = d[:, 0] * (centre_y - p[owner, 1]) + 0.5 * (np.abs(d[:, 0]) + np.abs(d[:, 1])) + 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            edge = p[owner, 0] + bound / d[:, 1]     # dy cx <= dy px + bound
        left = np.where(d[:, 1] < 0, np.maximum(left, edge), left)
        right = np.where(d[:, 1] > 0, np.minimum(right, edge), right)
        left = np.where((d[:, 1] == 0) & (bound < 0), np.inf, left)
    first = np.maximum(np.ceil(left - 0.5), low[owner, 0])
    last = np.minimum(np.floor(right - 0.5), high[owner, 0])
    span = first <= last
    y, first, last = y[span], first[span].astype(np.int64), last[span].astype(np.int64)
    size = height * (width + 1)
    steps = np.bincount(y * (width + 1) + first, minlength=size) - np.bincount(y * (width + 1) + last + 1,
                                                                                minlength=size)
    touched |= np.cumsum(steps.reshape(height, width + 1), axis=1)[:, :width] > 0
    return touched


@dataclass
class _Piece:
    """A chart, or part of one: its faces (ids into the input's faces), vertices (ids into the
    split mesh), local faces; at the current scale its texel coordinates ``texels (n, 2)`` and
    ``owned`` mask (the texels it keeps for itself: touched texels and ``rings`` more)."""
    faces: np.ndarray
    vertices: np.ndarray
    local: np.ndarray
    texels: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    owned: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))


def _piece(charts: Charts, face_ids: np.ndarray) -> _Piece:
    vertices, local = np.unique(charts.faces[face_ids], return_inverse=True)
    return _Piece(faces=face_ids, vertices=vertices, local=local.reshape(-1, 3))


def _rasterise(charts: Charts, pieces: List[_Piece], scale: float, rings: int, width: int) -> None:
    """Set each piece's ``texels`` and ``owned`` at ``scale`` texels per unit: the pieces are
    laid out in rows on one sheet, rasterised and dilated together."""
    import cv2

    boxes = []
    for piece in pieces:
        texels = charts.uvs[piece.vertices] * scale
        piece.texels = texels + ((rings + 1) - np.floor(texels.min(0)))
        boxes.append((int(np.ceil(piece.texels[:, 1].max())) + rings + 1,
                      int(np.ceil(piece.texels[:, 0].max())) + rings + 1))
    width = max([width] + [w for _, w in boxes])
    origins, x, y, row = [], 0, 0, 0
    for h, w in boxes:  # rows, left to right
        if x + w > width:
            x, y, row = 0, y + row, 0
        origins.append((y, x))
        x, row = x + w, max(row, h)
    sheet_height = y + row
    corners = np.concatenate([piece.texels[piece.local] + [ox, oy] for piece, (oy, ox) in zip(pieces, origins)])
    touched = _touched(corners, sheet_height, width).astype(np.uint8)
    owned = cv2.dilate(touched, np.ones((2 * rings + 1, 2 * rings + 1), np.uint8)) if rings else touched
    for piece, (h, w), (oy, ox) in zip(pieces, boxes, origins):
        piece.owned = owned[oy:oy + h, ox:ox + w].astype(bool)


def _turned(piece: _Piece, turn: int) -> Tuple[np.ndarray, np.ndarray]:
    """The piece's mask and texel coordinates turned by ``turn`` quarter turns (``np.rot90``:
    texel centres stay on texel centres, so the turned mask is exactly the turned piece's)."""
    height, width = piece.owned.shape
    x, y = piece.texels[:, 0], piece.texels[:, 1]
    coordinates = [piece.texels, np.stack([y, width - x], -1), np.stack([width - x, height - y], -1),
                   np.stack([height - y, x], -1)][turn]
    return np.rot90(piece.owned, turn), coordinates


def _cut(charts: Charts, piece: _Piece) -> Optional[List[_Piece]]:
    """``piece`` cut in two across the long axis of its UVs (the median of its face centres),
    each half split into its connected parts; None when a half would have too few faces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(piece.faces) < 2 * MIN_PIECE_FACES:
        return None
    centres = charts.uvs[piece.vertices][piece.local].mean(axis=1)
    centred = centres - centres.mean(0)
    axis = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    along = centred @ axis
    halves = along <= np.median(along)
    if halves.all() or not halves.any():
        return None
    parts = []
    for half in (halves, ~halves):
        local = piece.local[half]
        incidence = coo_matrix((np.ones(local.size), (np.repeat(np.arange(len(local)), 3), local.ravel())),
                               shape=(len(local), len(piece.vertices))).tocsr()
        count, label = connected_components(incidence @ incidence.T, directed=False)
        parts += [_piece(charts, piece.faces[half][label == k]) for k in range(count)]
    return parts


# --------------------------------------------------------------------------------- packing

class _Canvas:
    """The texture's occupied texels and the "bottom-left" search on them."""

    def __init__(self, resolution: int):
        self.size = resolution
        self.occupied = np.zeros((resolution, resolution), np.float32)
        self.free_texels = resolution * resolution
        self.score = np.add.outer(np.arange(resolution), np.arange(resolution)).astype(np.float32)
        self.boxes: Dict[Tuple[int, int], np.ndarray] = {}   # (h, w) -> free positions of an h x w box
        self.box_maps = max(4, min(_BOX_MAPS, (1 << 28) // (resolution * resolution)))
        self.table: Optional[np.ndarray] = None              # summed-area table of the occupied texels

    def _least(self, free: np.ndarray) -> Optional[Tuple[float, int, int]]:
        """(score, y, x) of the free position of least row + column (the first in row order)."""
        import cv2

        h, w = free.shape
        value, _, (x, y), _ = cv2.minMaxLoc(self.score[:h, :w], mask=free.view(np.uint8))
        return None if x < 0 else (value, y, x)

    def find_exact(self, mask: np.ndarray, below: float = math.inf) -> Optional[Tuple[float, int, int]]:
        """The least-score position of ``mask`` on free texels only, if its score is under
        ``below`` (such positions lie in rows and columns under ``below``: only that corner of
        the texture is searched), else None."""
        import cv2

        h, w = mask.shape
        if h > self.size or w > self.size:
            return None
        rows, columns = self.size - h + 1, self.size - w + 1
        if below < math.inf:
            rows, columns = min(rows, math.ceil(below)), min(columns, math.ceil(below))
            if rows < 1 or columns < 1:
                return None
        overlap = cv2.matchTemplate(self.occupied[:rows + h - 1, :columns + w - 1],
                                    np.ascontiguousarray(mask, np.float32), cv2.TM_CCORR)
        found = self._least(overlap < 0.5)
        return found if found is not None and found[0] < below else None

    def find_box(self, h: int, w: int) -> Optional[Tuple[float, int, int]]:
        """The least-score position of an all-free ``h`` x ``w`` box, or None. The free positions
        of each box size are kept, and struck out as charts are placed."""
        if h > self.size or w > self.size:
            return None
        if (h, w) not in self.boxes:
            if len(self.boxes) >= self.box_maps:
                self.boxes.pop(next(iter(self.boxes)))
            if self.table is None:
                self.table = np.zeros((self.size + 1, self.size + 1), np.int32)
                self.table[1:, 1:] = (self.occupied > 0).cumsum(0, dtype=np.int32).cumsum(1, dtype=np.int32)
            table = self.table
            self.boxes[(h, w)] = (table[h:, w:] - table[:-h, w:] - table[h:, :-w] + table[:-h, :-w]) == 0
        return self._least(self.boxes[(h, w)])

    def place(self, mask: np.ndarray, y: int, x: int) -> None:
        h, w = mask.shape
        self.occupied[y:y + h, x:x + w] += mask
        self.free_texels -= int(mask.sum())
        self.table = None
        for (bh, bw), free in self.boxes.items():   # box positions that overlap the mask's box
            free[max(0, y - bh + 1):y + h, max(0, x - bw + 1):x + w] = False


def _place(canvas: _Canvas, piece: _Piece) -> Optional[Tuple[int, int, int]]:
    """Put ``piece`` at its least-score position over the quarter turns: (turn, y, x), or None
    where it fits nowhere. A small piece is placed by its bounding box (two turns) where a free
    box is left, else, like the others, by its mask (four turns)."""
    small = piece.owned.size <= _SMALL_BOX
    for exact, turns in ((False, (0, 1)), (True, (0, 1, 2, 3))):
        if not (exact or small):
            continue
        best: Optional[Tuple[float, int, int, int]] = None
        for turn in turns:   # a later turn is searched for a lower score only
            mask = np.rot90(piece.owned, turn)
            found = canvas.find_exact(mask, math.inf if best is None else best[0]) if exact else \
                canvas.find_box(*mask.shape)
            if found is not None and (best is None or found[0] < best[0]):
                best = (found[0], turn, found[1], found[2])
        if best is not None:
            _, turn, y, x = best
            canvas.place(np.rot90(piece.owned, turn), y, x)
            return turn, y, x
    return None


def _pack_at(charts: Charts, pieces: List[_Piece], scale: float, resolution: int, rings: int,
             cuts: int) -> Optional[List[Tuple[_Piece, np.ndarray]]]:
    """Every piece placed at ``scale`` (with at most ``cuts`` cuts): [(piece, texel coordinates)], or None."""
    _rasterise(charts, pieces, scale, rings, resolution)
    canvas = _Canvas(resolution)
    queue = [(-int(p.owned.sum()), k, p) for k, p in enumerate(pieces)]
    heapq.heapify(queue)
    counter = len(queue)
    remaining = -sum(item[0] for item in queue)   # owned texels still to place
    placed = []
    while queue:
        if remaining > canvas.free_texels:
            return None
        size, _, piece = heapq.heappop(queue)
        remaining += size
        where = _place(canvas, piece)
        if where is None:
            parts = _cut(charts, piece) if cuts > 0 else None
            if parts is None:
                return None
            cuts -= 1
            _rasterise(charts, parts, scale, rings, resolution)
            for part in parts:
                heapq.heappush(queue, (-int(part.owned.sum()), counter, part))
                remaining += int(part.owned.sum())
                counter += 1
            continue
        turn, y, x = where
        placed.append((piece, _turned(piece, turn)[1] + [x, y]))
    return placed


@dataclass(frozen=True)
class Layout:
    """Packed charts: ``faces (F, 3)`` (input order), ``uvs (V, 2)``, ``source (V,)`` (ids of the
    input's vertices), the coverage ``target`` that fitted, ``scale`` (texels per unit of
    ``atlas_coordinates``), ``pieces`` placed, ``cuts``: the pieces that cutting added;
    ``tried``: the density search's (target, fitted) in the order tried."""
    faces: np.ndarray
    uvs: np.ndarray
    source: np.ndarray
    target: float
    scale: float
    pieces: int
    cuts: int
    tried: Tuple[Tuple[float, bool], ...] = ()


def pack_charts(charts: Charts, resolution: int, padding: int = PADDING, max_cuts: Optional[int] = None,
                targets: Tuple[float, ...] = COVERAGE_TARGETS, step: float = COVERAGE_STEP) -> Layout:
    """Lay ``charts`` out in one ``resolution``² texture at the highest coverage target (the
    fraction of the texture the charts' area would cover) the search finds to fit: ``targets``
    highest first until one fits, then halving the interval to the next higher target that
    failed until it is at most ``step`` wide; at most ``max_cuts`` cuts (default: ``MAX_CUTS`` +
    charts // ``CHARTS_PER_CUT``; see the module docstring)."""
    rings = math.ceil(padding / 2)
    if max_cuts is None:
        max_cuts = MAX_CUTS + charts.count // CHARTS_PER_CUT
    order = np.argsort(charts.face_chart, kind="stable")
    bounds = np.searchsorted(charts.face_chart[order], np.arange(charts.count + 1))
    pieces = [_piece(charts, order[bounds[k]:bounds[k + 1]]) for k in range(charts.count) if bounds[k + 1] > bounds[k]]
    total = float(sum(_triangle_areas(charts.uvs[p.vertices][p.local]).sum() for p in pieces))
    tried: List[Tuple[float, bool]] = []

    def attempt(target: float) -> Optional[Tuple[float, float, List[Tuple[_Piece, np.ndarray]]]]:
        scale = resolution * math.sqrt(target / total) if total > 0 else 1.0
        placed = _pack_at(charts, pieces, scale, resolution, rings, max_cuts)   # coordinates are copies: kept
        tried.append((target, placed is not None))
        return None if placed is None else (target, scale, placed)

    fitted, failed = None, None
    for target in sorted(targets, reverse=True):
        fitted = attempt(target)
        if fitted is not None:
            break
        failed = target
    if fitted is None:
        raise UserError(f"the UV atlas does not fit at resolution={resolution}; raise resolution=")
    while failed is not None and failed - fitted[0] > step * (1 + 1e-6):
        middle = 0.5 * (fitted[0] + failed)
        fitted, failed = (attempt(middle) or fitted), (failed if tried[-1][1] else middle)
    target, scale, placed = fitted
    faces = np.zeros_like(charts.faces)
    offset = 0
    for piece, _ in placed:
        faces[piece.faces] = piece.local + offset
        offset += len(piece.vertices)
    return Layout(faces=faces, uvs=np.clip(np.concatenate([texels for _, texels in placed]) / resolution, 0.0, 1.0),
                  source=np.concatenate([charts.source[p.vertices] for p, _ in placed]), target=target, scale=scale,
                  pieces=len(placed), cuts=len(placed) - len(pieces), tried=tuple(tried))


def build_atlas(vertices: np.ndarray, faces: np.ndarray, resolution: int, padding: int = PADDING) -> UvMesh:
    """Parametrise ``vertices (P, 3)``, ``faces (F, 3)`` into one ``resolution``² atlas with at
    least ``padding`` free texels between the texels of two charts."""
    layout = pack_charts(xatlas_charts(vertices, faces, resolution=resolution), int(resolution), padding)
    return UvMesh(vertices=np.asarray(vertices, np.float64)[layout.source], faces=layout.faces, uvs=layout.uvs,
                  source=layout.source)
