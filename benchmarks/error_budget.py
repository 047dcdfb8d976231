"""Where the error of an svflash result is, on a benchmark scene's held-out views: what limits it.

    python benchmarks/error_budget.py --capture DIR --result RUN [--against RUN2]
        [--views test_views|light_views] [--edge 2] [--highlight 3] [--json FILE]

``DIR`` is a capture written by ``benchmarks/scenes.py`` (it has ``ground_truth/``: the true
mesh and its per-vertex material weights); ``RUN`` an ``svflash run`` output on it.

Every pixel inside the photo's mask (the true object) of every view goes to exactly one class,
the first that applies:

``missed``
    the result's mesh does not cover it (a geometry error: it renders black);
``edge``
    within ``--edge`` pixels of the mask's boundary (silhouette antialiasing, grazing views);
``occlusion``
    within ``--edge`` pixels of a depth discontinuity of the true surface inside the object
    (one part in front of another: antialiasing of an inner silhouette, grazing views);
``highlight``
    the photo's luminance is above ``--highlight`` times the median luminance of the pixels of
    the same true material in that view (a specular highlight);
``MATERIAL``
    the rest, by the true material under the pixel (the true mesh rasterised; a pixel whose
    material weight is below 0.9 is ``blend``).

Per class: its share of the pixels and of the squared display error (clip to [0, 1], gamma
1/2.2, as ``scoring.py``), its own display PSNR, and ``without_db``: the whole view set's
display PSNR if that class had no error (how much fixing it alone would give). With
``--against RUN2`` (e.g. the same stages from the true mesh), each class also gets RUN2's
error and ``gap_share``: the class's part of the difference in squared error between the two
(which classes a geometry gap is in).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scoring import display_values, luminance, psnr_db, render_views  # noqa: E402

__all__ = ["depth_steps", "pixel_classes", "class_errors", "budget", "main"]

MATERIAL_THRESHOLD = 0.9


def true_material_image(face_ids: np.ndarray, face_labels: np.ndarray) -> np.ndarray:
    """``(H, W)`` int material label per pixel (-1: background, -2: a blend) from the true mesh's
    ``face_ids`` ``(H, W)`` (-1 = none) and its ``face_labels`` ``(F,)``."""
    labels = np.full(face_ids.shape, -1, dtype=np.int64)
    hit = face_ids >= 0
    labels[hit] = face_labels[face_ids[hit]]
    return labels


def face_material_labels(faces: np.ndarray, vertex_weights: np.ndarray,
                         threshold: float = MATERIAL_THRESHOLD) -> np.ndarray:
    """``(F,)`` material of each face: the argmax of its corners' mean weight ``(P, M)``, or -2
    (a blend) where that weight is below ``threshold``."""
    weights = vertex_weights[faces].mean(axis=1)
    return np.where(weights.max(axis=1) >= threshold, weights.argmax(axis=1), -2)


def depth_steps(depth: np.ndarray, relative: float = 0.01) -> np.ndarray:
    """``(H, W)`` bool: pixels of ``depth`` ``(H, W)`` (0 = none) whose right or lower neighbour
    is more than ``relative`` of the depth nearer or farther (both pixels of a step are marked)."""
    steps = np.zeros(depth.shape, dtype=bool)
    for axis in (0, 1):
        here = depth.take(np.arange(depth.shape[axis] - 1), axis=axis)
        there = depth.take(np.arange(1, depth.shape[axis]), axis=axis)
        jump = (here > 0) & (there > 0) & (np.abs(here - there) > relative * np.maximum(here, there))
        if axis == 0:
            steps[:-1] |= jump
            steps[1:] |= jump
        else:
            steps[:, :-1] |= jump
            steps[:, 1:] |= jump
    return steps


def pixel_classes(photo: np.ndarray, mask: np.ndarray, covered: np.ndarray, materials: np.ndarray,
                  discontinuity: np.ndarray, edge: int = 2, highlight: float = 3.0) -> np.ndarray:
    """``(H, W)`` class code per pixel of one view (module docstring): -1 outside the mask,
    0 missed, 1 edge, 2 occlusion, 3 highlight, 4 blend, 5 + m material m.

    Args:
        photo: ``(H, W, 3)`` linear; mask: ``(H, W)`` bool, the true object; covered: ``(H, W)``
        bool, the result's mesh is there; materials: ``(H, W)`` from :func:`true_material_image`;
        discontinuity: ``(H, W)`` bool, a depth step of the true surface (:func:`depth_steps`).
    """
    from scipy.ndimage import binary_dilation, binary_erosion

    codes = np.full(mask.shape, -1, dtype=np.int64)
    interior = binary_erosion(mask, iterations=edge) if edge > 0 else mask
    codes[mask] = np.where(materials[mask] >= 0, 5 + materials[mask], 4)
    brightness = luminance(photo)
    for code in np.unique(codes[interior & (codes >= 4)]):
        same = interior & (codes == code)
        level = np.median(brightness[same])
        codes[same & (brightness > highlight * level)] = 3
    if edge > 0:
        codes[mask & binary_dilation(discontinuity, iterations=edge)] = 2
    codes[mask & ~interior] = 1
    codes[mask & ~covered] = 0
    return codes


def class_errors(renders: Sequence[np.ndarray], photos: Sequence[np.ndarray],
                 codes: Sequence[np.ndarray], num_codes: int) -> Dict[str, np.ndarray]:
    """Per class code ``(num_codes,)``: ``squared`` display error (summed over pixels and
    channels) and ``count`` (pixels x channels)."""
    squared = np.zeros(num_codes)
    count = np.zeros(num_codes)
    for render, photo, code in zip(renders, photos, codes):
        error = ((display_values(render) - display_values(photo)) ** 2).sum(axis=-1)
        inside = code >= 0
        squared += np.bincount(code[inside], weights=error[inside], minlength=num_codes)
        count += 3 * np.bincount(code[inside], minlength=num_codes)
    return {"squared": squared, "count": count}


def _class_names(material_names: Sequence[str]) -> List[str]:
    return ["missed", "edge", "occlusion", "highlight", "blend", *material_names]


def _covered(state, capture) -> List[np.ndarray]:
    from svflash.render.rasterize import Rasterizer

    width, height = capture.cameras.width, capture.cameras.height
    with Rasterizer(state.vertices, state.faces, width, height, face_ids=False) as raster:
        return [raster.depth(capture.cameras.intrinsics[i], capture.cameras.world_to_camera[i]) > 0
                for i in range(len(capture))]


def budget(capture_dir: Path, result: Path, views: str = "test_views", against: Optional[Path] = None,
           edge: int = 2, highlight: float = 3.0) -> dict:
    """The error budget (module docstring) of ``result`` on ``capture_dir / views``."""
    from materials import load_ground_truth, material_name

    from svflash.io.result import load_mesh, load_result
    from svflash.render.rasterize import Rasterizer

    truth = load_ground_truth(capture_dir)
    true_faces = np.asarray(load_mesh(Path(capture_dir) / "ground_truth" / truth["mesh"])["faces"])
    face_labels = face_material_labels(true_faces, truth["weights"])
    names = _class_names([material_name(material) for material in truth["materials"]])
    results = [Path(result)] + ([Path(against)] if against is not None else [])
    errors, codes = [], None
    for run in results:
        state, _ = load_result(run, dtype=torch.float64)
        capture, renders, photos, masks = render_views(state, Path(capture_dir) / views)
        if codes is None:  # the first run's classes serve both, so they partition the same pixels
            width, height = capture.cameras.width, capture.cameras.height
            with Rasterizer(truth["vertices"], true_faces, width, height) as raster:
                faces_and_depths = [raster.face_ids(capture.cameras.intrinsics[i], capture.cameras.world_to_camera[i])
                                    for i in range(len(capture))]
            codes = [pixel_classes(photo, mask, cover, true_material_image(ids, face_labels), depth_steps(depth),
                                   edge, highlight)
                     for photo, mask, cover, (ids, depth) in zip(photos, masks, _covered(state, capture),
                                                                faces_and_depths)]
        errors.append(class_errors(renders, photos, codes, len(names)))
    first = errors[0]
    total_squared, total_count = first["squared"].sum(), first["count"].sum()
    rows = []
    for code, name in enumerate(names):
        if first["count"][code] == 0:
            continue
        row = {"class": name, "pixel_share": float(first["count"][code] / total_count),
               "error_share": float(first["squared"][code] / total_squared) if total_squared > 0 else 0.0,
               "psnr_db": psnr_db(first["squared"][code], int(first["count"][code]), 1.0),
               "without_db": psnr_db(total_squared - first["squared"][code], int(total_count), 1.0)}
        if against is not None:
            other = errors[1]
            gap = total_squared - other["squared"].sum()
            row["against_psnr_db"] = psnr_db(other["squared"][code], int(other["count"][code]), 1.0)
            row["gap_share"] = float((first["squared"][code] - other["squared"][code]) / gap) if gap != 0 else 0.0
        rows.append(row)
    document = {"capture": str(capture_dir), "result": str(result), "views": views, "edge": edge,
                "highlight": highlight, "display_psnr_db": psnr_db(total_squared, int(total_count), 1.0),
                "classes": rows}
    if against is not None:
        document["against"] = str(against)
        document["against_display_psnr_db"] = psnr_db(errors[1]["squared"].sum(), int(total_count), 1.0)
    return document


def format_table(document: dict) -> str:
    against = "against" in document
    title = f"{document['result']} on {document['views']}: {document['display_psnr_db']:.2f} dB display"
    if against:
        title += f" (against {document['against']}: {document['against_display_psnr_db']:.2f} dB)"
    header = f"{'class':<28} {'pixels %':>8} {'error %':>8} {'dB':>7} {'without dB':>10}"
    header += f" {'against dB':>10} {'gap %':>7}" if against else ""
    lines = [title, header]
    for row in document["classes"]:
        line = (f"{row['class']:<28} {100 * row['pixel_share']:8.2f} {100 * row['error_share']:8.2f} "
                f"{row['psnr_db']:7.2f} {row['without_db']:10.2f}")
        if against:
            line += f" {row['against_psnr_db']:10.2f} {100 * row['gap_share']:7.1f}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--capture", type=Path, required=True)
    parser.add_argument("--result", type=Path, required=True)
    parser.add_argument("--against", type=Path, default=None)
    parser.add_argument("--views", default="test_views", choices=("test_views", "light_views"))
    parser.add_argument("--edge", type=int, default=2)
    parser.add_argument("--highlight", type=float, default=3.0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    for path in [args.capture / "ground_truth", args.capture / args.views, args.result] + \
            ([args.against] if args.against else []):
        if not path.exists():
            parser.error(f"{path} does not exist (--capture must be a benchmarks/scenes.py capture, "
                         "--result/--against svflash run outputs)")
    document = budget(args.capture, args.result, args.views, args.against, args.edge, args.highlight)
    print(format_table(document))
    if args.json is not None:
        args.json.write_text(json.dumps(document, indent=2))
    return document


if __name__ == "__main__":
    main()
