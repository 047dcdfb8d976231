"""``svflash masks capture=DIR [out=DIR] [overwrite=false] [seeds=true] [threshold=0.15] [iterations=5]
[working_size=1024] [min_confidence=0.5] [json=FILE]``: an object mask per photo, for photos that have none.

Each photo's mask (``svflash.geometry.auto_masks.auto_mask``): a threshold relative to the photo's
flash-lit level, refined by OpenCV GrabCut, grown into the dim rim where it is brighter than the
room behind it; with a sparse model (``sparse/0``), its points that most photos frame are object
seeds. Writes, in ``out`` (default ``DIR/masks``, where ``svflash run`` reads masks):

    <stem>.png     one per photo, named after its (first) file: 8-bit grey, 255 = object, 0 = not
    masks.json     per photo: the mask file and its sha256, area fraction, confidence, the brightness
                   step across the outline, seeds, flags; the settings; the flagged photos

A photo whose mask looks wrong (empty, touching the image border, an area far from its neighbours'
by pose or photo order, low confidence) is flagged, printed and listed in masks.json; ``svflash
check`` reports the same through ``suspicious_masks``. Refuses (exit 2, nothing written) when
``out`` already holds masks, unless ``overwrite=true`` (which replaces those of these photos).
"""
from __future__ import annotations

import hashlib
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from svflash.config import CommandOptions, output_path, switch, value_range
from svflash.geometry.auto_masks import MaskSettings

DEFAULTS = MaskSettings()

__all__ = ["MasksOptions", "command_masks", "make_masks"]


@dataclass
class MasksOptions(CommandOptions):
    capture: str = "???"
    out: str = output_path("dir", help="the folder for the masks and masks.json (default: DIR/masks)")
    overwrite: bool = switch(False, help="replace the masks already in out= (else refuse, and write nothing)")
    seeds: bool = switch(True, help="use the sparse model's points (sparse/0) that most photos frame as object seeds")
    threshold: float = value_range(DEFAULTS.fraction, 0.001, 0.9,
                                   help="object where luminance >= threshold x the photo's flash-lit level (its "
                                        "99th percentile) near its flash-lit core, before GrabCut")
    iterations: int = value_range(DEFAULTS.iterations, 0, 100,
                                  help="GrabCut iterations (0: the threshold and rim growth only)")
    working_size: int = value_range(DEFAULTS.working_size, 32, 65536,
                                    help="GrabCut runs on the photo scaled so that its longer side is at most this "
                                         "many pixels")
    min_confidence: float = value_range(DEFAULTS.min_confidence, 0.0, 1.0,
                                        help="masks of lower confidence are flagged")


def _existing_masks(out: Path) -> List[Path]:
    """The files in ``out`` a capture reads as masks (any mask suffix), and a masks.json."""
    from svflash.geometry.auto_masks import SUMMARY_NAME
    from svflash.io.capture import MASK_SUFFIXES

    if not out.is_dir():
        return []
    return sorted(p for p in out.iterdir() if p.is_file() and not p.name.startswith(".")
                  and (p.suffix.lower() in MASK_SUFFIXES or p.name == SUMMARY_NAME))


def _check_inputs(options: MasksOptions):
    """Everything that can be refused before any photo is read: ``(plan, out, cameras)``."""
    from svflash.geometry.auto_masks import capture_cameras
    from svflash.io.capture import CaptureError, plan_capture
    from svflash.io.outputs import check_output_path

    root = Path(options.capture)
    if not root.is_dir():
        raise CaptureError(f"capture={root}: no such folder; give the capture folder (the one holding images/)")
    problems: List[str] = []
    plan = plan_capture(root, problems)
    flash_file = str(root / "flash.yaml")
    problems = [p for p in problems if not p.startswith(flash_file)]  # masks need no flash calibration
    if problems:
        raise CaptureError(problems[0])
    if not plan.groups:
        raise CaptureError(f"{root / 'images'}: holds no photos")
    out = Path(options.out) if options.out else root / "masks"
    problem = check_output_path(out, "dir", "out")
    if problem:
        raise CaptureError(problem + ("" if options.out else " (the default out= is DIR/masks: pass out=DIR)"))
    existing = _existing_masks(out)
    if existing and not options.overwrite:
        from svflash.errors import some_of

        names = some_of([p.name for p in existing], 3)
        raise CaptureError(f"out={out}: already holds {len(existing)} masks ({names}); nothing was written: pass "
                           "overwrite=true to replace them, or choose another out=")
    cameras = capture_cameras(plan)  # poses also pick each photo's neighbours for the flags
    return plan, out, cameras


def _seeds_per_photo(cameras, sizes: List[tuple], use: bool):
    """Per photo the seed pixels ``(S, 2)`` (row, col) or None, and the seed points used ``(N, 3)``."""
    from svflash.geometry.auto_masks import project_seeds, seed_points

    count = len(sizes)
    if not use or len(cameras.points) == 0:
        return [None] * count, np.zeros((0, 3))
    points = seed_points(cameras)
    seeds = []
    for k in range(count):
        pose, size = cameras.world_to_camera[k], cameras.sizes[k]
        if pose is None or size != sizes[k] or len(points) == 0:
            seeds.append(None)  # no pose, or a model made from images of another size
            continue
        seeds.append(project_seeds(points, cameras.intrinsics[k], pose, size[0], size[1]))
    return seeds, points


def _nearest_folder(path: Path) -> Path:
    for candidate in [path, *path.parents]:
        if candidate.is_dir():
            return candidate
    return Path.cwd()


def _encode(mask: np.ndarray) -> bytes:
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(mask.astype(np.uint8) * 255))
    if not ok:
        raise OSError("PNG encoding failed")
    return data.tobytes()


def make_masks(options: MasksOptions) -> dict:
    """Compute, flag and write the masks of ``options.capture`` (see the module docstring); returns
    the summary that masks.json holds."""
    from svflash.geometry.auto_masks import (
        SUMMARY_NAME,
        auto_mask,
        border_pixels,
        mask_flags,
        photo_sizes,
    )
    from svflash.io.capture import photo_radiance, response_table
    from svflash.io.outputs import atomic_path, write_text_atomic
    from svflash.progress import progress_bar

    start = time.perf_counter()
    plan, out, cameras = _check_inputs(options)
    settings = MaskSettings(fraction=options.threshold, iterations=options.iterations,
                            working_size=options.working_size, min_confidence=options.min_confidence)
    response = response_table(plan)
    names = list(plan.groups)
    # the masks wait in a hidden folder beside out= (in its nearest existing folder, checked writable)
    # until every photo is done: a photo that cannot be read stops the command with nothing written
    staging = Path(tempfile.mkdtemp(prefix=".svflash-masks-", dir=_nearest_folder(out)))
    entries, areas, borders, shapes = [], [], [], []
    try:
        sizes: List[tuple] = []
        seeds: List[Optional[np.ndarray]] = []
        object_points = np.zeros((0, 3))
        for index, name in enumerate(progress_bar(names, "masks", options.progress, total=len(names))):
            radiance, _ = photo_radiance(plan, name, response)
            height, width = radiance.shape[:2]
            if index == 0:  # the model's cameras must be of this size (checked per photo)
                sizes = [(width, height)] * len(names)
                seeds, object_points = _seeds_per_photo(cameras, sizes, options.seeds)
            result = auto_mask(radiance, seeds[index] if (width, height) == sizes[index] else None, settings)
            data = _encode(result.mask)
            mask_name = f"{plan.groups[name][0].stem}.png"
            (staging / mask_name).write_bytes(data)
            area = int(np.count_nonzero(result.mask))
            areas.append(area)
            borders.append(border_pixels(result.mask))
            shapes.append((height, width))
            entries.append({"photo": name, "mask": mask_name, "sha256": hashlib.sha256(data).hexdigest(),
                            "area_fraction": area / float(height * width), "confidence": result.confidence,
                            "contrast": result.contrast, "flash_level": result.level, "seeds": result.seeds})
        intrinsics, world_to_camera = cameras.stacked()
        relative, near = photo_sizes(areas, intrinsics, world_to_camera, object_points)
        height, width = shapes[0]
        flags = mask_flags(areas, borders, 2 * (height + width) - 4, relative, near,
                           [e["confidence"] for e in entries], settings.min_confidence)
        for entry, found in zip(entries, flags):
            entry["flags"] = found
        summary = {"capture": str(plan.root), "out": str(out), "photos": entries,
                   "flagged": {e["photo"]: e["flags"] for e in entries if e["flags"]},
                   "model": str(cameras.model_dir) if cameras.model_dir is not None else None,
                   "seed_points": int(len(object_points)),
                   "settings": {key: getattr(settings, key) for key in settings.__dataclass_fields__},
                   "seconds": 0.0}
        out.mkdir(parents=True, exist_ok=True)
        for entry in entries:
            with atomic_path(out / entry["mask"]) as temporary:
                shutil.copyfile(staging / entry["mask"], temporary)
        summary["seconds"] = time.perf_counter() - start
        import json

        write_text_atomic(out / SUMMARY_NAME, json.dumps(summary, indent=1))
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary


def command_masks(arguments: List[str]) -> int:
    """The ``svflash masks`` command (arguments are ``key=value`` strings)."""
    from svflash.config import parse_options
    from svflash.io.outputs import write_json_summary

    options = parse_options(MasksOptions, arguments, "masks")
    summary = make_masks(options)
    write_json_summary(options.json, summary)
    flagged = summary["flagged"]
    confidences = [e["confidence"] for e in summary["photos"]]
    print(f"svflash masks: wrote {len(summary['photos'])} masks to {summary['out']} in {summary['seconds']:.1f} s "
          f"(median confidence {float(np.median(confidences)):.2f}, {len(flagged)} flagged"
          + (f", {summary['seed_points']} seed points from {summary['model']}" if summary["seed_points"] else "")
          + ")")
    for entry in summary["photos"]:
        if entry["flags"]:
            print(f"  {Path(summary['out']) / entry['mask']}: {'; '.join(entry['flags'])} (photo {entry['photo']})")
    return 0
