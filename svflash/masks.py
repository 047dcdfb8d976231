"""Object masks for a capture without ``masks/`` (``svflash masks``; the per-photo work:
``svflash.geometry.auto_masks``).

``make_masks`` checks everything it can before reading a photo, computes every photo's mask
(PNG bytes in memory, so a photo that cannot be read stops it with nothing written), flags the
masks that look wrong, then writes the PNGs and ``masks.json`` into ``out``. The library
entry point: ``init=auto`` or a script can call it without the command.
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

from svflash.geometry.auto_masks import MaskSettings

__all__ = ["make_masks", "existing_masks"]


def existing_masks(out: Path) -> List[Path]:
    """The files in ``out`` a capture reads as masks (any mask suffix), and a masks.json."""
    from svflash.geometry.auto_masks import SUMMARY_NAME
    from svflash.io.capture import MASK_SUFFIXES

    if not out.is_dir():
        return []
    return sorted(p for p in out.iterdir() if p.is_file() and not p.name.startswith(".")
                  and (p.suffix.lower() in MASK_SUFFIXES or p.name == SUMMARY_NAME))


def _check_inputs(capture: Path, out: Optional[Path], overwrite: bool):
    """Everything that can be refused before any photo is read: ``(plan, out, cameras)``."""
    from svflash.errors import some_of
    from svflash.geometry.auto_masks import capture_cameras
    from svflash.io.capture import CaptureError, plan_capture
    from svflash.io.outputs import check_output_path

    if not capture.is_dir():
        raise CaptureError(f"capture={capture}: no such folder; give the capture folder (the one holding images/)")
    problems: List[str] = []
    plan = plan_capture(capture, problems)
    flash_file = str(capture / "flash.yaml")
    problems = [p for p in problems if not p.startswith(flash_file)]  # masks need no flash calibration
    if problems:
        raise CaptureError(problems[0])
    if not plan.groups:
        raise CaptureError(f"{capture / 'images'}: holds no photos")
    given = out is not None
    out = out if given else capture / "masks"
    if out.resolve() == (capture / "images").resolve():
        raise CaptureError(f"out={out}: is the capture's photo folder; masks there would be read as photos: "
                           "leave out= unset (DIR/masks) or choose another folder")
    problem = check_output_path(out, "dir", "out")
    if problem:
        raise CaptureError(problem + ("" if given else " (the default out= is DIR/masks: pass out=DIR)"))
    existing = existing_masks(out)
    if existing and not overwrite:
        names = some_of([p.name for p in existing], 3)
        raise CaptureError(f"out={out}: already holds {len(existing)} masks ({names}); nothing was written: pass "
                           "overwrite=true to replace them, or choose another out=")
    return plan, out, capture_cameras(plan)  # poses also pick each photo's neighbours for the flags


def make_masks(capture: str | Path, out: str | Path | None = None, settings: MaskSettings = MaskSettings(),
               seeds: bool = True, overwrite: bool = False, progress: bool = True) -> dict:
    """Compute, flag and write the masks of the photos of ``capture`` into ``out`` (default
    ``capture/masks``); refuses (``CaptureError``, nothing written) an ``out`` that already holds
    masks unless ``overwrite``. ``seeds``: project the sparse model's points that most photos frame
    as object seeds. Returns the summary that ``masks.json`` holds."""
    from svflash.geometry.auto_masks import (
        SUMMARY_NAME,
        auto_mask,
        border_pixels,
        mask_flags,
        photo_sizes,
        project_seeds,
        seed_points,
    )
    from svflash.io.capture import photo_radiance, response_table
    from svflash.io.images import encode_png
    from svflash.io.outputs import write_bytes_atomic, write_json_summary
    from svflash.progress import progress_bar

    start = time.perf_counter()
    plan, out, cameras = _check_inputs(Path(capture), Path(out) if out else None, overwrite)
    response = response_table(plan)
    names = list(plan.groups)
    object_points = seed_points(cameras) if seeds and len(cameras.points) else np.zeros((0, 3))
    entries, areas, borders, encoded = [], [], [], {}
    border_length = None
    for index, name in enumerate(progress_bar(names, "masks", progress, total=len(names))):
        radiance, _ = photo_radiance(plan, name, response)
        height, width = radiance.shape[:2]
        border_length = border_length or 2 * (height + width) - 4
        pose = cameras.world_to_camera[index]
        # no pose, or a model made from images of another size: no seeds for this photo
        usable = len(object_points) and pose is not None and cameras.sizes[index] == (width, height)
        photo_seeds = project_seeds(object_points, cameras.intrinsics[index], pose, width, height) if usable else None
        result = auto_mask(radiance, photo_seeds, settings)
        mask_name = f"{plan.groups[name][0].stem}.png"
        encoded[mask_name] = data = encode_png(result.mask.astype(np.float32), srgb=False)
        area = int(np.count_nonzero(result.mask))
        areas.append(area)
        borders.append(border_pixels(result.mask))
        entries.append({"photo": name, "mask": mask_name, "sha256": hashlib.sha256(data).hexdigest(),
                        "area_fraction": area / float(height * width), "confidence": result.confidence,
                        "contrast": result.contrast, "flash_level": result.level, "seeds": result.seeds})
    intrinsics, world_to_camera = cameras.stacked()
    relative, near = photo_sizes(areas, intrinsics, world_to_camera, object_points)
    flags = mask_flags(areas, borders, border_length, relative, near, [e["confidence"] for e in entries],
                       settings.min_confidence)
    for entry, found in zip(entries, flags):
        entry["flags"] = found
    summary = {"capture": str(plan.root), "out": str(out), "photos": entries,
               "flagged": {e["photo"]: e["flags"] for e in entries if e["flags"]},
               "model": str(cameras.model_dir) if cameras.model_dir is not None else None,
               "seed_points": int(len(object_points)),
               "settings": {key: getattr(settings, key) for key in settings.__dataclass_fields__}}
    out.mkdir(parents=True, exist_ok=True)
    for mask_name, data in encoded.items():
        write_bytes_atomic(out / mask_name, data)
    summary["seconds"] = time.perf_counter() - start
    write_json_summary(out / SUMMARY_NAME, summary)
    return summary


AUTO_MASKS_DIR = "masks"              # output/masks: the masks init=auto made (PNGs and masks.json)
MASKED_CAPTURE_DIR = "masked_capture"  # output/masked_capture: links to the user's capture, masks/ to those


def _earlier_summary(out: Path, plan) -> Optional[dict]:
    """``out/masks.json`` when it records masks of exactly ``plan``'s photos whose files are
    unchanged (sha256), else None."""
    import json

    from svflash.geometry.auto_masks import SUMMARY_NAME

    try:
        summary = json.loads((out / SUMMARY_NAME).read_text())
        entries = summary["photos"]
        if [e["photo"] for e in entries] != list(plan.groups):
            return None
        unchanged = all(hashlib.sha256((out / e["mask"]).read_bytes()).hexdigest() == e["sha256"] for e in entries)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return summary if unchanged else None


def _link_capture(capture: Path, target: Path, masks: Path) -> None:
    """``target`` becomes a capture folder of links to ``capture``'s entries, with ``masks/`` -> ``masks``."""
    import shutil

    from svflash.geometry.poses import replace_with_link

    if target.is_symlink() or target.is_file():
        target.unlink()
    elif target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    for entry in capture.iterdir():
        if entry.name != "masks":
            replace_with_link(entry, target / entry.name)
    replace_with_link(masks, target / "masks")


def ensure_masks(capture_dir: str | Path, output_dir: str | Path, progress: bool = True) -> tuple[Path, Optional[dict]]:
    """A capture folder with masks: ``capture_dir`` itself when it has ``masks/``; else masks are
    made (``make_masks``) into ``output_dir/masks`` and ``(folder, summary)`` returned, where the folder
    is ``capture_dir`` with a ``masks`` link added when it lies inside ``output_dir`` (the SfM
    capture), else ``output_dir/masked_capture`` (links to the user's capture: nothing is written
    into it). Masks made by an earlier run of the same photos are reused (``summary["reused"]``)."""
    import logging

    from svflash.geometry.auto_masks import SUMMARY_NAME
    from svflash.geometry.poses import replace_with_link
    from svflash.io.capture import plan_capture

    capture_dir, output_dir = Path(capture_dir), Path(output_dir)
    if (capture_dir / "masks").exists():
        return capture_dir, None
    log = logging.getLogger(__name__)
    out = output_dir / AUTO_MASKS_DIR
    plan = plan_capture(capture_dir, [])
    earlier = _earlier_summary(out, plan)
    if earlier is not None:
        summary = {**earlier, "reused": True}
        log.info("init=auto: %s has no masks/; reusing the %d masks made earlier in %s", capture_dir,
                 len(summary["photos"]), out)
    else:
        log.info("init=auto: %s has no masks/; making them from the flash-lit photos into %s (svflash masks; "
                 "check them, or give your own as %s/masks)", capture_dir, out, capture_dir)
        summary = {**make_masks(capture_dir, out, overwrite=True, progress=progress), "reused": False}
    flagged = summary.get("flagged", {})
    if flagged:
        from svflash.errors import some_of

        log.warning("init=auto: %d of %d automatic masks look wrong (%s); see %s", len(flagged),
                    len(summary["photos"]), some_of([f"{k}: {', '.join(v)}" for k, v in flagged.items()], 3),
                    out / SUMMARY_NAME)
    inside_output = output_dir.resolve() in capture_dir.resolve().parents
    if inside_output:
        replace_with_link(out, capture_dir / "masks")
        return capture_dir, summary
    target = output_dir / MASKED_CAPTURE_DIR
    _link_capture(capture_dir, target, out)
    return target, summary
