"""A capture ``load_capture`` can read, with poses from SfM when it has none.

``ensure_poses`` runs structure from motion (``svflash.geometry.sfm.run_sfm``) for a capture
without ``sparse/`` and returns a directory of symlinks to the registered photos, the masks,
``flash.yaml`` and ``capture.yaml`` plus the new model (undistorted to PINHOLE when it has
lens distortion, ``svflash.geometry.undistort``); ``sfm_report`` finds the ``sfm.json`` it
writes.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Optional

from svflash.errors import some_of
from svflash.geometry.sfm import MIN_RECOMMENDED, SfMError, intrinsics_source, run_sfm
from svflash.geometry.similarity import scale_to_camera_distance
from svflash.geometry.undistort import has_distortion, undistort_to_pinhole

__all__ = ["ensure_poses", "sfm_report", "replace_with_link"]

log = logging.getLogger(__name__)


def sfm_report(capture_dir: str | Path | None) -> Optional[Path]:
    """``sfm.json`` of a capture directory that ``ensure_poses`` made (it sits next to the
    capture, in ``output/sfm/``), or None for a capture with its own COLMAP model."""
    if not capture_dir:
        return None
    report = Path(capture_dir).parent / "sfm.json"
    return report if report.is_file() else None


def replace_with_link(source: Path, target: Path) -> None:
    """``target`` (a file, link or folder, removed first if there) becomes a link to ``source`` (resolved)."""
    if target.exists() or target.is_symlink():
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        else:
            target.unlink()
    os.symlink(source.resolve(), target)


def ensure_poses(capture_dir: str | Path, output_dir: str | Path, min_registered: int = 3,
                 camera_model: str = "PINHOLE", mapper: str = "incremental", refine_focal_per_image: bool = True,
                 single_camera: bool = True, use_masks: bool = True, progress: bool = True, seed: int = 0,
                 report: Optional[dict] = None, camera_distance: float = 0.0, **options) -> Path:
    """A capture directory ``load_capture`` can read, with poses from SfM when it has none.

    If ``capture_dir`` already holds a COLMAP model it is returned unchanged. Otherwise SfM runs in
    ``output_dir/sfm/`` and
    ``output_dir/sfm/capture/`` is built: ``images/`` links to the *registered* photos only
    (every file of a registered bracket), ``masks/``, ``flash.yaml``, ``capture.yaml`` and
    ``mesh.ply``/``mesh.obj`` link to the capture's, and ``sparse/0`` is the new PINHOLE
    model (undistorted copies of the photos replace the links when the camera model has
    distortion). Raises ``SfMError`` when fewer than ``min_registered`` photos register.

    Returns the directory. ``report`` (a dict, optional) is updated with ``sfm`` (whether SfM
    ran), ``sfm_registered``/``sfm_unregistered`` counts, the ``registered``/``unregistered``
    names, the reprojection error, the number of points and timings (also written to
    ``output_dir/sfm/sfm.json``). ``camera_distance`` > 0 scales the model to capture units
    (``scale_to_camera_distance``); 0 leaves SfM's arbitrary unit, with a warning, since the
    flash offset of flash.yaml is then in the wrong unit.
    """
    from svflash.io.capture import list_images, read_capture_options
    from svflash.io.colmap import find_model_dir

    capture_dir, output_dir = Path(capture_dir), Path(output_dir)
    report = {} if report is None else report
    if find_model_dir(capture_dir) is not None:
        report["sfm"] = False
        return capture_dir
    files = list_images(capture_dir / "images")
    capture_options = read_capture_options(capture_dir / "capture.yaml")
    # one photo per pose: a bracket is posed by its first file (as load_capture looks it up)
    members = {m for group in capture_options.brackets.values() for m in group[1:]}
    posed = [f.name for f in files if f.name not in members]
    work = output_dir / "sfm"
    result = run_sfm(capture_dir / "images", work, mask_dir=(capture_dir / "masks") if use_masks else None,
                     camera_model=camera_model, single_camera=single_camera,
                     refine_focal_per_image=refine_focal_per_image, mapper=mapper, progress=progress,
                     image_names=posed, colour_space=capture_options.colour_space, seed=seed, **options)
    registered, unregistered = result["registered"], result["unregistered"]
    info = report
    info.update({"sfm": True, "sfm_registered": len(registered), "sfm_unregistered": len(unregistered),
            "registered": registered, "unregistered": unregistered,
            "mean_reprojection_error": result["mean_reprojection_error"], "num_points3D": result["num_points3D"],
            "seconds": result["seconds"], "camera_model": camera_model, "mapper": mapper,
            "intrinsics": intrinsics_source(options.get("camera_params"), options.get("refine_intrinsics", True))})
    if len(registered) < max(int(min_registered), 1):
        shown = some_of(unregistered)
        raise SfMError(
            f"{capture_dir}: SfM registered {len(registered)} of {result['num_images']} photos "
            f"(need at least {min_registered}; not posed: {shown or 'none'}): add more overlapping photos "
            f"({MIN_RECOMMENDED}+ recommended) of a textured object, each sharing most of its view with its "
            "neighbours, or add a COLMAP model as sparse/0")

    model_dir = Path(result["model_dir"])
    if camera_distance > 0:
        info["sfm_scale"] = scale_to_camera_distance(model_dir, camera_distance)
        log.info("SfM model scaled by %.4g to a mean camera distance of %g", info["sfm_scale"], camera_distance)
    else:
        info["sfm_scale"] = None
        log.warning("SfM poses are in an arbitrary unit, but flash.yaml's flash offset is in capture units: "
                    "set init.camera_distance=D (the typical camera-to-object distance, capture units) "
                    "so the flash sits where it was")
    out = work / "capture"
    if out.exists():
        shutil.rmtree(out)
    (out / "images").mkdir(parents=True)
    brackets = {group[0]: group for group in capture_options.brackets.values()}
    keep = [m for name in registered for m in brackets.get(name, [name])]
    import pycolmap

    needs_undistortion = any(has_distortion(c) for c in pycolmap.Reconstruction(str(model_dir)).cameras.values())
    if needs_undistortion:
        undistorted = undistort_to_pinhole(model_dir, capture_dir / "images", work / "undistorted",
                                           mask_dir=capture_dir / "masks", image_names=registered)
        for name in keep:
            source = Path(undistorted["image_dir"]) / name
            replace_with_link(source if source.exists() else capture_dir / "images" / name, out / "images" / name)
        (out / "sparse").mkdir()
        replace_with_link(Path(undistorted["model_dir"]), out / "sparse" / "0")
        if undistorted["mask_dir"]:
            replace_with_link(Path(undistorted["mask_dir"]), out / "masks")
        info["undistorted"] = True
    else:
        for name in keep:
            replace_with_link(capture_dir / "images" / name, out / "images" / name)
        (out / "sparse").mkdir()
        replace_with_link(model_dir, out / "sparse" / "0")
        if (capture_dir / "masks").is_dir():
            replace_with_link(capture_dir / "masks", out / "masks")
        info["undistorted"] = False
    for name in ("flash.yaml", "capture.yaml", "mesh.ply", "mesh.obj"):
        if (capture_dir / name).is_file():
            replace_with_link(capture_dir / name, out / name)
    (work / "sfm.json").write_text(json.dumps(info, indent=1))   # found again by sfm_report(out)
    log.info("SfM registered %d of %d photos; unregistered (left out): %s", len(registered), result["num_images"],
             ", ".join(unregistered) or "none")
    return out
