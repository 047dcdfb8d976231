"""Camera poses from the photos alone: structure from motion with pycolmap (CPU).

``run_sfm`` runs SIFT extraction, exhaustive matching and incremental (or GLOMAP global)
mapping, keeps the largest reconstruction and writes it as a text COLMAP model to
``work_dir/sparse/0`` with the photos' own file names. What works on such a model sits
beside this module: ``svflash.geometry.undistort`` (``undistort_to_pinhole``: PINHOLE copies
of a distorted model and its photos), ``svflash.geometry.similarity`` (Umeyama alignment,
scaling to capture units), ``svflash.geometry.poses`` (``ensure_poses``: a capture without
``sparse/`` made loadable by ``svflash.io.capture.load_capture``) and
``svflash.geometry.cuda_probe`` (whether dense MVS could run).

Per-image focal length (autofocus changes it): mapping starts from one shared camera
(``single_camera=True``, ``CameraMode.SINGLE``; its focal is refined by the mapper's bundle
adjustments), then, with ``refine_focal_per_image=True``, every registered photo gets its
own copy of that camera and a final global bundle adjustment (``pycolmap.bundle_adjustment``,
``refine_focal_length=True``) refines one focal length per photo, together with the poses
and points; they are kept when they lower the mean reprojection error by at least
``min_focal_gain`` (5%), since for a small object they are weakly determined (the
focal/depth ambiguity: on the constant-focal 40-view test scene they drifted by +-10% and
moved the camera centres by 4% of the distance, for a 0.4% lower error). Giving each photo its
own camera from the start (``single_camera=False``,
``CameraMode.PER_IMAGE``) lets the incremental mapper drift into the focal/depth ambiguity
of a small object: on the 40-view test scene the camera centres were off by 10% of the
camera distance (0.3% with the shared start), so it is not the default.

Known intrinsics (``camera_params``, e.g. from ``svflash calibrate`` or the lens data): the
shared camera starts from them, and with ``refine_intrinsics=False`` bundle adjustment keeps
them fixed (no per-image focal lengths either), which takes the focal length out of the
focal/depth ambiguity. On the geometry benchmark's SfM capture (72 photos of 512², 10 cm
object at 35 cm) the estimated focal was 0.8% short, yet fixing the true one did not bring
the camera centres nearer the truth (RMS 2.7 mm against 2.0 mm estimated): there the pose
error is not the focal length's.
"""
from __future__ import annotations

import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from svflash.errors import UserError

__all__ = ["SfMError", "CAMERA_MODELS", "CAMERA_PARAMETERS", "MAPPERS", "MIN_RECOMMENDED", "parse_camera_params",
           "check_principal_point", "intrinsics_source", "run_sfm", "sfm_images", "split_cameras",
           "refine_focal_lengths"]

log = logging.getLogger(__name__)

CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MAPPERS = ("incremental", "global")
# parameters of each camera model, in COLMAP's order (its ``camera_params`` string)
CAMERA_PARAMETERS = {"PINHOLE": "fx,fy,cx,cy", "SIMPLE_PINHOLE": "f,cx,cy", "SIMPLE_RADIAL": "f,cx,cy,k",
                     "RADIAL": "f,cx,cy,k1,k2", "OPENCV": "fx,fy,cx,cy,k1,k2,p1,p2"}
SFM_SUFFIXES = (".png", ".jpg", ".jpeg")  # what COLMAP's reader takes as is; others are converted
MIN_RECOMMENDED = 60


class SfMError(UserError, RuntimeError):
    """Structure from motion could not pose enough photos; the message says what to add."""


def _image_files(image_dir: Path) -> List[Path]:
    """The photos of an ``images/`` folder (the capture format's rules and errors)."""
    from svflash.io.capture import list_images

    return list_images(image_dir)


def sfm_images(files: Sequence[Path], out_dir: Path, colour_space: str = "srgb") -> Dict[str, str]:
    """Photos COLMAP can read: PNG/JPEG are linked, everything else (EXR, TIFF, 16-bit) is
    written as an 8-bit sRGB PNG (linear EXR is auto-exposed to its 99th percentile first).

    Returns ``{name in out_dir: original file name}``.
    """
    import cv2

    from svflash.io.images import read_image, write_png

    out_dir.mkdir(parents=True, exist_ok=True)
    names = {}
    for path in files:
        suffix = path.suffix.lower()
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if suffix in SFM_SUFFIXES else None
        if raw is not None and raw.dtype == np.uint8:
            target = out_dir / path.name
            if not target.exists():
                os.symlink(path.resolve(), target)
            names[target.name] = path.name
            continue
        target = out_dir / (path.stem + ".png")
        if target.name in names:  # view.exr and view.tif side by side
            target = out_dir / (path.name.replace(".", "_") + ".png")
        image = read_image(path, colour_space)
        scale = float(np.percentile(image, 99.0))
        write_png(target, image, srgb=True, bits=8, exposure=1.0 / scale if scale > 0 else 1.0)
        names[target.name] = path.name
    return names


def _mask_files(mask_dir: Optional[Path], names: Dict[str, str], out_dir: Path) -> Optional[Path]:
    """COLMAP's masks: ``<image name>.png`` (zero = ignore) from svflash masks named by stem."""
    if mask_dir is None or not Path(mask_dir).is_dir():
        return None
    import cv2

    from svflash.io.images import read_mask

    available = {p.stem: p for p in Path(mask_dir).iterdir() if p.is_file()}
    out_dir.mkdir(parents=True, exist_ok=True)
    written = 0
    for sfm_name, original in names.items():
        source = available.get(Path(original).stem)
        if source is None:
            continue
        cv2.imwrite(str(out_dir / f"{sfm_name}.png"), read_mask(source).astype(np.uint8) * 255)
        written += 1
    return out_dir if written else None


def _largest(reconstructions: dict):
    if not reconstructions:
        return None
    return max(reconstructions.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def parse_camera_params(text, camera_model: str) -> Optional[List[float]]:
    """``[fx, fy, cx, cy]`` (or the string ``"fx,fy,cx,cy"``) -> floats checked against
    ``camera_model``'s parameter count (``CAMERA_PARAMETERS``); None or empty -> None (estimate them)."""
    if text is None or (isinstance(text, str) and not text.strip()) or (not isinstance(text, str) and len(text) == 0):
        return None
    expected = CAMERA_PARAMETERS[camera_model]
    items = text.split(",") if isinstance(text, str) else list(text)
    try:
        values = [float(item) for item in items]
    except (TypeError, ValueError):
        raise SfMError(f"init.camera_params={text!r} must be numbers {expected} (camera_model={camera_model})") \
            from None
    names = expected.split(",")
    if len(values) != len(names) or not all(np.isfinite(values)):
        raise SfMError(f"init.camera_params={text!r} must be the {len(names)} numbers {expected} of "
                       f"camera_model={camera_model}, in pixels of the photos")
    named = dict(zip(names, values))
    focal = [named[key] for key in ("f", "fx", "fy") if key in named]
    distortion = {key: value for key, value in named.items() if key[0] in "kp"}
    if min(focal) <= 0 or named["cx"] <= 0 or named["cy"] <= 0 or any(abs(v) >= 1 for v in distortion.values()):
        raise SfMError(f"init.camera_params={text!r} read as {camera_model} {named} is not a camera: focal lengths "
                       "and the principal point must be positive pixels and distortion coefficients below 1 in "
                       f"magnitude; give {expected} for camera_model={camera_model}, in COLMAP's pixel convention "
                       "(svflash calibrate's calibration.json: matrix_colmap)")
    return values


def check_principal_point(camera_params: Sequence[float], camera_model: str, width: int, height: int) -> None:
    """Raise ``SfMError`` unless the principal point of ``camera_params`` lies inside a
    ``width`` x ``height`` photo."""
    named = dict(zip(CAMERA_PARAMETERS[camera_model].split(","), camera_params))
    if not (0 < named["cx"] < width and 0 < named["cy"] < height):
        raise SfMError(f"init.camera_params: the principal point ({named['cx']:g}, {named['cy']:g}) lies outside the "
                       f"{width}x{height} photos; give {CAMERA_PARAMETERS[camera_model]} in pixels of these photos")


def intrinsics_source(camera_params, refine_intrinsics: bool = True) -> str:
    """How SfM got its intrinsics, for reports: ``estimated``, ``given, refined`` or ``given, fixed``."""
    if camera_params is None or len(camera_params) == 0:
        return "estimated"
    return "given, refined" if refine_intrinsics else "given, fixed"


def run_sfm(image_dir: str | Path, work_dir: str | Path, mask_dir: str | Path | None = None,
            camera_model: str = "SIMPLE_RADIAL", single_camera: bool = True, refine_focal_per_image: bool = True,
            mapper: str = "incremental", progress: bool = True, image_names: Optional[Sequence[str]] = None,
            colour_space: str = "srgb", max_image_size: int = -1, num_threads: int = -1,
            seed: int = 0, min_focal_gain: float = 0.05, camera_params: Optional[Sequence[float]] = None,
            refine_intrinsics: bool = True) -> dict:
    """Structure from motion on the photos of ``image_dir`` (pycolmap, CPU).

    Args:
        mask_dir: optional svflash masks (same stem as the photos, nonzero = object); SIFT
            keeps only features inside them.
        camera_model: COLMAP model of the cameras (PINHOLE for undistorted/synthetic photos,
            SIMPLE_RADIAL for real photos, then ``svflash.geometry.undistort.undistort_to_pinhole``).
        single_camera / refine_focal_per_image: see the module docstring.
        mapper: ``incremental`` (COLMAP) or ``global`` (GLOMAP, ``pycolmap.global_mapping``).
        image_names: only these files of ``image_dir`` (default: all photos).
        seed: the mappers' random seed (reproducible runs).
        min_focal_gain: per-image focal lengths are kept only if they lower the mean
            reprojection error by at least this fraction (else the shared camera stays).
        camera_params: known intrinsics, COLMAP's parameters of ``camera_model`` in its order
            (``CAMERA_PARAMETERS``; pixels of the photos as they are), or None / empty to
            estimate them.
        refine_intrinsics: False keeps ``camera_params`` fixed in bundle adjustment (the
            incremental mapper; per-image focal lengths are then skipped too).

    Returns a dict: ``model_dir`` (``work_dir/sparse/0``, text), ``registered`` and
    ``unregistered`` (photo file names of ``image_dir``), ``num_images``,
    ``mean_reprojection_error`` (pixels), ``num_points3D``, ``num_models``, ``camera_model``,
    ``camera_mode``, ``mapper``, ``seconds`` (per step).
    """
    import pycolmap

    if camera_model not in CAMERA_MODELS:
        raise SfMError(f"camera_model={camera_model!r}; choose one of {', '.join(CAMERA_MODELS)}")
    if mapper not in MAPPERS:
        raise SfMError(f"mapper={mapper!r}; choose one of {', '.join(MAPPERS)}")
    if mapper == "global" and not hasattr(pycolmap, "global_mapping"):
        raise SfMError(f"mapper=global needs pycolmap.global_mapping (GLOMAP), missing in pycolmap "
                       f"{pycolmap.__version__}; use mapper=incremental")
    camera_params = parse_camera_params(camera_params, camera_model)
    if mapper == "global" and not refine_intrinsics:
        raise SfMError("init.refine_intrinsics=false works with init.mapper=incremental (GLOMAP's global mapper "
                       "always refines the intrinsics)")
    if camera_params is None and not refine_intrinsics:
        raise SfMError("init.refine_intrinsics=false needs the known intrinsics: init.camera_params="
                       f"[{CAMERA_PARAMETERS[camera_model]}] (for camera_model={camera_model})")
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    files = _image_files(image_dir)
    if image_names is not None:
        wanted = set(image_names)
        files = [f for f in files if f.name in wanted]
    work_dir.mkdir(parents=True, exist_ok=True)
    seconds = {}
    start = time.perf_counter()
    sfm_dir = work_dir / "sfm_images"
    if sfm_dir.exists():
        shutil.rmtree(sfm_dir)
    names = sfm_images(files, sfm_dir, colour_space)
    if camera_params is not None and names:
        from PIL import Image

        with Image.open(sfm_dir / sorted(names)[0]) as first:
            check_principal_point(camera_params, camera_model, *first.size)
    colmap_masks = _mask_files(Path(mask_dir) if mask_dir else None, names, work_dir / "sfm_masks")
    seconds["convert"] = time.perf_counter() - start

    database = work_dir / "database.db"
    if database.exists():
        database.unlink()
    camera_mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if camera_params is not None:
        reader.camera_params = ",".join(repr(float(value)) for value in camera_params)
    if colmap_masks is not None:
        reader.mask_path = str(colmap_masks)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.max_image_size = int(max_image_size)
    extraction.num_threads = int(num_threads)
    quiet = not progress and hasattr(pycolmap, "logging")
    previous_level = pycolmap.logging.minloglevel if quiet else None
    if quiet:
        pycolmap.logging.minloglevel = 2  # errors only
    job = _MappingJob(database=database, sfm_dir=sfm_dir, work_dir=work_dir, names=names, camera_mode=camera_mode,
                      reader=reader, extraction=extraction, camera_model=camera_model, mapper=mapper,
                      num_threads=num_threads, seed=seed, progress=progress,
                      refine_focal_per_image=refine_focal_per_image and refine_intrinsics,
                      min_focal_gain=min_focal_gain, refine_intrinsics=refine_intrinsics)
    try:
        return _run(pycolmap, job, seconds)
    finally:
        if quiet:
            pycolmap.logging.minloglevel = previous_level


@dataclass(frozen=True)
class _MappingJob:
    """What ``run_sfm`` hands to ``_run``: the converted photos and the database, pycolmap's
    reader and extraction options, and the mapping settings (as ``run_sfm`` documents them)."""
    database: Path
    sfm_dir: Path
    work_dir: Path
    names: Dict[str, str]            # photo name in sfm_dir -> the original file name
    camera_mode: Any                 # pycolmap.CameraMode
    reader: Any                      # pycolmap.ImageReaderOptions
    extraction: Any                  # pycolmap.FeatureExtractionOptions
    camera_model: str
    mapper: str
    num_threads: int
    seed: int
    progress: bool
    refine_focal_per_image: bool
    min_focal_gain: float
    refine_intrinsics: bool = True


def _run(pycolmap, job: _MappingJob, seconds: Dict[str, float]) -> dict:
    """Features, matches and mapping for ``job``; adds each step's seconds to ``seconds``."""
    start = time.perf_counter()
    pycolmap.extract_features(job.database, job.sfm_dir, image_names=sorted(job.names),
                              camera_mode=job.camera_mode, reader_options=job.reader,
                              extraction_options=job.extraction, device=pycolmap.Device.cpu)
    seconds["extract"] = time.perf_counter() - start
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = int(job.num_threads)
    start = time.perf_counter()
    pycolmap.match_exhaustive(job.database, matching_options=matching, device=pycolmap.Device.cpu)
    seconds["match"] = time.perf_counter() - start

    models_dir = job.work_dir / "models"
    if models_dir.exists():
        shutil.rmtree(models_dir)
    models_dir.mkdir(parents=True)
    start = time.perf_counter()
    if job.mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.ba_refine_focal_length = bool(job.refine_intrinsics)
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = bool(job.refine_intrinsics) and \
            job.camera_model not in ("PINHOLE", "SIMPLE_PINHOLE")
        # a camera's first registration (absolute pose) refines its focal too, unless told not to
        options.mapper.abs_pose_refine_focal_length = bool(job.refine_intrinsics)
        options.mapper.abs_pose_refine_extra_params = bool(job.refine_intrinsics)
        options.min_model_size = 3
        options.num_threads = int(job.num_threads)
        options.random_seed = int(job.seed)
        options.mapper.random_seed = int(job.seed)
        reconstructions = pycolmap.incremental_mapping(job.database, job.sfm_dir, models_dir, options=options)
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.min_model_size = 3
        options.num_threads = int(job.num_threads)
        options.random_seed = int(job.seed)
        reconstructions = pycolmap.global_mapping(job.database, job.sfm_dir, models_dir, options=options)
    seconds["map"] = time.perf_counter() - start

    best = _largest(reconstructions)
    per_image, focal_gain = False, None
    if best is not None and job.refine_focal_per_image and best.num_cameras() < best.num_reg_images():
        start = time.perf_counter()
        before = float(best.compute_mean_reprojection_error())
        split = split_cameras(best)
        refine_focal_lengths(split, job.camera_model not in ("PINHOLE", "SIMPLE_PINHOLE"))
        after = float(split.compute_mean_reprojection_error())
        seconds["per_image_ba"] = time.perf_counter() - start
        focal_gain = 1.0 - after / before if before > 0 else 0.0
        # K-1 more unknowns, weakly determined for a small object (focal/depth ambiguity):
        # keep them only when they explain the keypoints clearly better
        if focal_gain >= job.min_focal_gain:
            best, per_image = split, True
        log.info("per-image focal lengths: reprojection error %.4f -> %.4f px (%.1f%% lower); %s", before, after,
                 100 * focal_gain,
                 "kept" if per_image else f"kept the shared camera (gain < {job.min_focal_gain:.0%})")
    registered: List[str] = []
    model_dir = job.work_dir / "sparse" / "0"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    if best is not None:
        for image in best.images.values():
            if image.has_pose:
                image.name = job.names[image.name]  # the photo's own file name (view_000.exr)
                registered.append(image.name)
        model_dir.mkdir(parents=True)
        best.write_text(str(model_dir))
    registered.sort()
    unregistered = sorted(set(job.names.values()) - set(registered))
    result = {"model_dir": str(model_dir) if best is not None else None,
              "registered": registered, "unregistered": unregistered, "num_images": len(job.names),
              "mean_reprojection_error": float(best.compute_mean_reprojection_error()) if best is not None else None,
              "num_points3D": int(best.num_points3D()) if best is not None else 0,
              "num_models": len(reconstructions), "camera_model": job.camera_model,
              "camera_mode": job.camera_mode.name, "per_image_focal": per_image or best is not None and
              best.num_cameras() >= best.num_reg_images(), "per_image_focal_gain": focal_gain, "mapper": job.mapper,
              "seconds": {k: round(v, 2) for k, v in seconds.items()}}
    message = (f"SfM ({job.mapper}, {job.camera_model}, {job.camera_mode.name}) registered {len(registered)} of "
               f"{len(job.names)} photos, {result['num_points3D']} points, mean reprojection error "
               f"{result['mean_reprojection_error'] or float('nan'):.3f} px")
    log.info(message)
    if job.progress:
        print(message, file=sys.stderr)
    return result


def split_cameras(reconstruction):
    """A copy of ``reconstruction`` in which every registered image has its own camera (a
    copy of its shared one), with the same poses, keypoints and 3D points."""
    import pycolmap

    out = pycolmap.Reconstruction()
    ids = sorted(i for i, image in reconstruction.images.items() if image.has_pose)
    for new_id, image_id in enumerate(ids, start=1):
        image = reconstruction.images[image_id]
        shared = reconstruction.cameras[image.camera_id]
        camera = pycolmap.Camera(model=shared.model_name, width=int(shared.width), height=int(shared.height),
                                 params=list(shared.params), camera_id=new_id)
        out.add_camera_with_trivial_rig(camera)
        keypoints = np.array([point.xy for point in image.points2D], dtype=np.float64).reshape(-1, 2)
        copy = pycolmap.Image(name=image.name, keypoints=keypoints, camera_id=new_id, image_id=image_id)
        out.add_image_with_trivial_frame(copy, image.cam_from_world())
    for point in reconstruction.points3D.values():
        track = pycolmap.Track()
        for element in point.track.elements:
            if element.image_id in out.images:
                track.add_element(element.image_id, element.point2D_idx)
        if track.length() >= 2:
            out.add_point3D(point.xyz, track, point.color)
    return out


def refine_focal_lengths(reconstruction, refine_extra_params: bool = False) -> None:
    """Global bundle adjustment refining each camera's focal length (and distortion)."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = True
    options.refine_principal_point = False
    options.refine_extra_params = bool(refine_extra_params)
    options.print_summary = False
    pycolmap.bundle_adjustment(reconstruction, options)


