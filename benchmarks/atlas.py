"""Texture use of the UV atlas (svflash/export/atlas.py): xatlas's own packing against svflash's.

    python benchmarks/atlas.py [--meshes example,spot,bunny,...] [--result RUN] [--resolution 1024]
        [--padding 4] [--vertices 40000] [--chart-options JSON ...] [--skip-old] [--json FILE]

For each mesh, two atlases at ``--resolution``:

- ``old``: xatlas charts and xatlas's packer, as svflash did before (PackOptions resolution,
  padding 4, bilinear, no block alignment; its atlas of any aspect normalised into the square);
- ``new``: ``svflash.export.atlas.build_atlas``: xatlas's charts (``CHART_OPTIONS``, or each
  ``--chart-options`` JSON dict of xatlas.ChartOptions fields, e.g. '{"max_cost": 4}') packed
  by ``pack_charts`` with ``--padding`` free texels between charts (default ``PADDING``).

Reported per atlas: ``charts`` (xatlas's; ``pieces``/``cuts``: what the new packer placed and
how many cuts it made; ``target``, and ``tried``: the density search's (target, fitted) in turn,
``packs`` in the table), ``coverage`` (the fraction of texels whose centre lies in a triangle:
``bake.rasterize_uv``, the export summary's ``atlas.coverage``), ``gap_texels`` (the fewest free
texels between two charts' texels, chessboard distance), two distortion measures,
``seconds`` (wall clock; ``chart_seconds`` + ``pack_seconds`` for the new one):

- ``density_spread``: the area-weighted RMS of (texel density / the mesh's mean density - 1),
  density = UV area / 3D area per triangle: 0 when every triangle gets the same number of
  texels per unit area (charts scaled unequally, or areas distorted, raise it);
- ``l2_stretch``: Sander et al.'s L2 stretch of the UV map, area-weighted over the mesh and
  normalised by the mean density: 1 for an isometry up to scale, above 1 for any distortion,
  anisotropic ones included (an atlas squashed into the square raises it, not the spread).

Meshes (``--meshes``; ``TUNED`` chose ``CHART_OPTIONS``, ``COVERAGE_TARGETS``, ``MAX_CUTS``, the
packer and the density search's ``COVERAGE_STEP``; ``ridged_torus``, held out before, was looked
at for the search (its xatlas chart options, placement, rotations and cuts, none of which
helped); ``HELD_OUT`` were not tuned on, but their results were seen before the search (the first
eight before the last two changes before it: xatlas's default ChartOptions again, a cut budget
growing with the charts); ``FRESH`` were first run with the search final; each set is reported
apart):

- ``example``: the bundled example's mesh (``tests/data/bumpy_sphere/mesh.ply``, 2,562
  vertices: the size of the bundled run's result); ``--result RUN`` adds ``example_run``, the
  ``mesh.ply`` of a finished run (e.g. ``svflash run capture=tests/data/bumpy_sphere
  output=outputs/example``, the README's main command), tuned on too;
- ``spot``, ``bunny``, ``nefertiti`` (``../shared/data/meshes``, see SOURCES.md): made watertight
  as benchmarks/scenes.py does, then remeshed to ``--vertices`` (svflash's default
  ``target_vertices``) by svflash's isotropic remeshing, as svflash's results are;
- ``sphere``, ``torus``, ``twisted_box``, ``bumpy_sphere``: svflash.synth's procedural shapes,
  and ``ridged_torus`` (benchmarks/scenes.py), remeshed the same way;
- ``bunny_raw``, ``nefertiti_raw``: the shared files made watertight but not remeshed (34,834 and
  49,971 vertices, the scans' own triangles); ``bunny_20k``, ``nefertiti_80k``: remeshed to 20,000
  and 80,000 vertices;
- ``blob``: a sphere (40,962 vertices) pushed in and out by smooth waves, lobes and dents;
- fresh: ``capsule``, ``annulus`` (a washer with sharp rims), ``trefoil`` (a tube along the
  trefoil knot), remeshed to ``--vertices``; ``lumpy_sphere``: the 40,962-vertex sphere with 60
  seeded bumps and dents (``fresh_shape``, ``load_mesh``).

Times are wall-clock on whatever else the machine runs (its load average is in the JSON);
xatlas and OpenCV use all cores.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

TUNED = ("example", "example_run", "spot", "ridged_torus")
HELD_OUT = ("bunny", "nefertiti", "sphere", "torus", "twisted_box", "bumpy_sphere", "bunny_raw", "nefertiti_raw",
            "blob", "bunny_20k", "nefertiti_80k")
FRESH = ("capsule", "annulus", "lumpy_sphere", "trefoil")
FILE_MESHES = ("spot", "bunny", "nefertiti")
OLD_PADDING = 4


def load_average() -> List[float]:
    return [round(value, 2) for value in os.getloadavg()]


def load_mesh(name: str, vertices: int, result: Optional[str]):
    """``(P, 3)`` float64 positions and ``(F, 3)`` int64 faces of a benchmark mesh (see the docstring)."""
    import trimesh

    if name in ("example", "example_run"):
        path = REPO / "tests" / "data" / "bumpy_sphere" / "mesh.ply" if name == "example" else Path(result) / "mesh.ply"
        mesh = trimesh.load(path, process=False, force="mesh")
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    from scenes import load_shape  # benchmarks/scenes.py: the shared meshes made watertight, or procedural

    from svflash.geometry.surface import remesh

    if name in ("blob", "lumpy_sphere"):
        sphere = trimesh.creation.icosphere(subdivisions=6)
        d = np.asarray(sphere.vertices, np.float64)
        if name == "blob":
            radius = 1 + 0.3 * np.sin(3 * d[:, 0] + 1) * np.sin(2 * d[:, 1]) + 0.25 * np.cos(4 * d[:, 2] + 2 * d[:, 0])
        else:   # 60 bumps and dents of random size, seeded
            rng = np.random.default_rng(16)
            centres = rng.normal(size=(60, 3))
            centres /= np.linalg.norm(centres, axis=1, keepdims=True)
            heights, widths = rng.uniform(-0.15, 0.25, 60), rng.uniform(0.15, 0.5, 60)
            radius = 1 + (heights * np.exp(-((1 - d @ centres.T) / widths ** 2))).sum(1)
        return d * radius[:, None], np.asarray(sphere.faces, np.int64)
    if name in ("capsule", "annulus", "trefoil"):
        return remesh(*fresh_shape(name), vertices, "isotropic")
    if name.endswith("_raw"):
        return load_shape(name[:-len("_raw")])
    shape, _, thousands = name.partition("_")
    if thousands.endswith("k") and thousands[:-1].isdigit():
        name, vertices = shape, 1000 * int(thousands[:-1])
    positions, faces = load_shape(name)
    return remesh(positions, faces, vertices, "isotropic")


def fresh_shape(name: str):
    """``capsule`` (trimesh's, 2 long, radius 0.5), ``annulus`` (a washer: radii 0.5 and 1,
    0.3 thick, sharp rims) or ``trefoil`` (a tube of radius 0.35 along the (2, 3) torus knot):
    ``(P, 3)`` positions, ``(F, 3)`` faces, before remeshing."""
    import trimesh

    if name == "capsule":
        mesh = trimesh.creation.capsule(height=2.0, radius=0.5, count=[64, 64])
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    if name == "annulus":
        mesh = trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=0.3, sections=256)
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    along, around = 720, 48          # a tube along the knot, frames carried along the curve
    t = np.linspace(0, 2 * np.pi, along, endpoint=False)
    curve = np.stack([(2 + np.cos(3 * t)) * np.cos(2 * t), (2 + np.cos(3 * t)) * np.sin(2 * t), np.sin(3 * t)], -1)
    tangent = np.roll(curve, -1, 0) - np.roll(curve, 1, 0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.cross(tangent, [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tangent, normal)
    angle = np.linspace(0, 2 * np.pi, around, endpoint=False)
    ring = np.cos(angle)[None, :, None] * normal[:, None] + np.sin(angle)[None, :, None] * binormal[:, None]
    positions = (curve[:, None] + 0.35 * ring).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(along), np.arange(around), indexing="ij")
    a, b = i * around + j, ((i + 1) % along) * around + j
    c, d = ((i + 1) % along) * around + (j + 1) % around, i * around + (j + 1) % around
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return positions, faces


def distortion(positions: np.ndarray, faces: np.ndarray, uvs: np.ndarray) -> Dict[str, float]:
    """``density_spread`` and ``l2_stretch`` of the UV map (see the docstring)."""
    corners, texture = positions[faces], uvs[faces]
    area_3d = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    (s1, t1), (s2, t2), (s3, t3) = (texture[:, k].T for k in range(3))
    signed = 0.5 * ((s2 - s1) * (t3 - t1) - (s3 - s1) * (t2 - t1))
    keep = (area_3d > 0) & (np.abs(signed) > 1e-300)
    weight = area_3d[keep] / area_3d[keep].sum()
    density = np.abs(signed[keep]) / area_3d[keep]
    mean = float((weight * density).sum())
    q1, q2, q3 = (corners[keep, k] for k in range(3))
    s1, s2, s3, t1, t2, t3, area = s1[keep], s2[keep], s3[keep], t1[keep], t2[keep], t3[keep], signed[keep]
    along_s = (q1 * (t2 - t3)[:, None] + q2 * (t3 - t1)[:, None] + q3 * (t1 - t2)[:, None]) / (2 * area[:, None])
    along_t = (q1 * (s3 - s2)[:, None] + q2 * (s1 - s3)[:, None] + q3 * (s2 - s1)[:, None]) / (2 * area[:, None])
    l2 = ((along_s ** 2).sum(1) + (along_t ** 2).sum(1)) / 2
    return {"density_spread": float(np.sqrt((weight * (density / mean - 1) ** 2).sum())),
            "l2_stretch": float(np.sqrt((weight * l2).sum() * mean))}


def texel_use(uvs: np.ndarray, faces: np.ndarray, resolution: int, widest: int = 16) -> Dict[str, float]:
    """``coverage`` and ``gap_texels``: the fewest free texels between the texels of two charts
    (chessboard; a chart: a connected piece of the UV mesh), up to ``widest``."""
    from scipy.ndimage import maximum_filter, minimum_filter
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from svflash.export.bake import rasterize_uv

    face_map, _ = rasterize_uv(uvs, faces, resolution, resolution)
    covered = face_map >= 0
    incidence = coo_matrix((np.ones(faces.size), (np.repeat(np.arange(len(faces)), 3), faces.ravel())),
                           shape=(len(faces), len(uvs))).tocsr()
    piece = connected_components(incidence @ incidence.T, directed=False)[1]
    label = np.where(covered, piece[np.maximum(face_map, 0)], -1)
    high = np.where(covered, label, label.max() + 1)
    gap = widest
    for reach in range(1, widest + 1):   # another chart's texel within `reach` texels of a chart's texel?
        size = 2 * reach + 1
        near_high = maximum_filter(label, size=size, mode="constant", cval=-1)[covered]
        near_low = minimum_filter(high, size=size, mode="constant", cval=label.max() + 1)[covered]
        if (near_high != label[covered]).any() or (near_low != label[covered]).any():
            gap = reach - 1
            break
    return {"coverage": float(covered.mean()), "gap_texels": gap}


def old_atlas(positions: np.ndarray, faces: np.ndarray, resolution: int) -> dict:
    """xatlas's charts and packer with svflash's former PackOptions."""
    import xatlas

    from svflash.export.atlas import atlas_coordinates

    started = time.perf_counter()
    atlas = xatlas.Atlas()
    atlas.add_mesh(atlas_coordinates(positions), np.ascontiguousarray(faces, np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution, pack.padding, pack.bilinear, pack.blockAlign = resolution, OLD_PADDING, True, False
    atlas.generate(pack_options=pack)
    seconds = time.perf_counter() - started
    source, new_faces, uvs = atlas[0]
    source, new_faces, uvs = source.astype(np.int64), new_faces.astype(np.int64), uvs.astype(np.float64)
    return {"charts": int(atlas.chart_count), "pages": int(atlas.atlas_count), "vertices": len(source),
            **texel_use(uvs, new_faces, resolution), **distortion(positions[source], new_faces, uvs),
            "seconds": seconds}


def new_atlas(positions: np.ndarray, faces: np.ndarray, resolution: int, padding: Optional[int],
              chart_options: Optional[dict]) -> dict:
    from svflash.export.atlas import PADDING, pack_charts, xatlas_charts

    started = time.perf_counter()
    charts = xatlas_charts(positions, faces, chart_options, resolution=resolution)
    charted = time.perf_counter()
    layout = pack_charts(charts, resolution, PADDING if padding is None else padding)
    finished = time.perf_counter()
    return {"chart_options": chart_options, "charts": charts.count, "pieces": layout.pieces, "cuts": layout.cuts,
            "target": layout.target, "tried": layout.tried, "vertices": len(layout.source),
            **texel_use(layout.uvs, layout.faces, resolution),
            **distortion(positions[layout.source], layout.faces, layout.uvs),
            "chart_seconds": charted - started, "pack_seconds": finished - charted, "seconds": finished - started}


def print_table(rows: List[dict]) -> None:
    header = (f"{'mesh':<14}{'set':<9}{'vertices':>9} {'atlas':<20}{'charts':>7}{'pieces':>7}{'packs':>6}"
              f"{'coverage':>9}{'gap':>5}{'spread':>8}{'L2':>8}{'seconds':>9}")
    print(header)
    print("-" * len(header))
    for group in ("tuned", "held_out", "fresh"):
        for row in (r for r in rows if r["set"] == group):
            atlases = ([("old (xatlas)", row["old"])] if "old" in row else []) + \
                [(f"new {json.dumps(n['chart_options']) if n['chart_options'] is not None else ''}".strip(), n)
                 for n in row["new"]]
            for k, (label, result) in enumerate(atlases):
                seconds = result["seconds"]
                timing = f"{seconds:9.1f}" if "pack_seconds" not in result else \
                    f"{seconds:9.1f} ({result['chart_seconds']:.1f} + {result['pack_seconds']:.1f})"
                print(f"{(row['mesh'] if k == 0 else ''):<14}{(group if k == 0 else ''):<9}"
                      f"{(row['input_vertices'] if k == 0 else ''):>9} {label[:19]:<20}{result['charts']:>7}"
                      f"{result.get('pieces', ''):>7}{len(result.get('tried', ())) or '':>6}"
                      f"{result['coverage']:>9.3f}{result['gap_texels']:>5}"
                      f"{result['density_spread']:>8.3f}{result['l2_stretch']:>8.4f}{timing}")
        print()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--meshes", default=",".join(("example",) + TUNED[2:] + HELD_OUT + FRESH),
                        help="comma-separated (see the docstring); --result adds example_run")
    parser.add_argument("--result", help="a finished svflash run whose mesh.ply is example_run")
    parser.add_argument("--resolution", type=int, default=1024)
    parser.add_argument("--padding", type=int, default=None, help="free texels between charts (default: "
                        "svflash.export.atlas.PADDING)")
    parser.add_argument("--vertices", type=int, default=40000, help="remesh the non-example meshes to this many")
    parser.add_argument("--chart-options", action="append", type=json.loads, default=None,
                        help="xatlas.ChartOptions fields as JSON for the new atlas (repeatable; default: "
                             "svflash's CHART_OPTIONS)")
    parser.add_argument("--skip-old", action="store_true", help="only the new atlas")
    parser.add_argument("--json", help="file to write the results to")
    args = parser.parse_args(argv)
    from svflash.export import atlas


    names = args.meshes.split(",") + (["example_run"] if args.result and "example_run" not in args.meshes else [])
    results = {"machine": {"cpus": os.cpu_count(), "load_average_before": load_average()},
               "arguments": vars(args),
               "svflash": {"chart_options": atlas.CHART_OPTIONS, "coverage_targets": atlas.COVERAGE_TARGETS,
                           "coverage_step": atlas.COVERAGE_STEP, "max_cuts": atlas.MAX_CUTS,
                           "charts_per_cut": atlas.CHARTS_PER_CUT, "min_piece_faces": atlas.MIN_PIECE_FACES,
                           "padding": atlas.PADDING},
               "meshes": []}
    for name in names:
        positions, faces = load_mesh(name, args.vertices, args.result)
        group = "tuned" if name in TUNED else "fresh" if name in FRESH else "held_out"
        row = {"mesh": name, "set": group, "input_vertices": len(positions),
               "faces": len(faces)}
        if not args.skip_old:
            row["old"] = old_atlas(positions, faces, args.resolution)
        row["new"] = [new_atlas(positions, faces, args.resolution, args.padding, options)
                      for options in (args.chart_options or [None])]
        results["meshes"].append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    results["machine"]["load_average_after"] = load_average()
    print_table(results["meshes"])
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
