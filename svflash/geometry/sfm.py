"""Camera poses from the photos alone: structure from motion with pycolmap (CPU).

``run_sfm`` runs SIFT extraction, exhaustive matching and incremental (or GLOMAP global)
mapping, keeps the largest reconstruction and writes it as a text COLMAP model to
``work_dir/sparse/0`` with the photos' own file names. ``undistort_to_pinhole`` turns a
model with lens distortion (SIMPLE_RADIAL, ...) into PINHOLE cameras and resamples the
original photos (linear EXR kept linear). ``ensure_poses`` makes a capture without
``sparse/`` loadable by ``svflash.io.capture.load_capture``: it runs SfM and returns a
directory of symlinks to the registered photos, the masks, ``flash.yaml`` and
``capture.yaml`` plus the new model. ``cuda_mvs_available`` probes (in a subprocess: the
CUDA build aborts the process without a GPU) whether dense MVS could run.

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

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from svflash.errors import UserError, some_of

__all__ = ["SfMError", "CAMERA_MODELS", "CAMERA_PARAMETERS", "MAPPERS", "parse_camera_params",
           "check_principal_point", "run_sfm", "undistort_to_pinhole", "ensure_poses",
           "cuda_mvs_available", "sfm_images", "split_cameras",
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
            SIMPLE_RADIAL for real photos, then ``undistort_to_pinhole``).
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
    try:
        return _run(pycolmap, database, sfm_dir, names, camera_mode, reader, extraction, num_threads, work_dir,
                    mapper, camera_model, seed, seconds, progress, refine_focal_per_image and refine_intrinsics,
                    min_focal_gain, refine_intrinsics)
    finally:
        if quiet:
            pycolmap.logging.minloglevel = previous_level


def _run(pycolmap, database, sfm_dir, names, camera_mode, reader, extraction, num_threads, work_dir, mapper,
         camera_model, seed, seconds, progress, refine_focal_per_image, min_focal_gain,
         refine_intrinsics=True) -> dict:
    start = time.perf_counter()
    pycolmap.extract_features(database, sfm_dir, image_names=sorted(names), camera_mode=camera_mode,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    seconds["extract"] = time.perf_counter() - start
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = int(num_threads)
    start = time.perf_counter()
    pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    seconds["match"] = time.perf_counter() - start

    models_dir = work_dir / "models"
    if models_dir.exists():
        shutil.rmtree(models_dir)
    models_dir.mkdir(parents=True)
    start = time.perf_counter()
    if mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.ba_refine_focal_length = bool(refine_intrinsics)
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = bool(refine_intrinsics) and camera_model not in ("PINHOLE", "SIMPLE_PINHOLE")
        # a camera's first registration (absolute pose) refines its focal too, unless told not to
        options.mapper.abs_pose_refine_focal_length = bool(refine_intrinsics)
        options.mapper.abs_pose_refine_extra_params = bool(refine_intrinsics)
        options.min_model_size = 3
        options.num_threads = int(num_threads)
        options.random_seed = int(seed)
        options.mapper.random_seed = int(seed)
        reconstructions = pycolmap.incremental_mapping(database, sfm_dir, models_dir, options=options)
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.min_model_size = 3
        options.num_threads = int(num_threads)
        options.random_seed = int(seed)
        reconstructions = pycolmap.global_mapping(database, sfm_dir, models_dir, options=options)
    seconds["map"] = time.perf_counter() - start

    best = _largest(reconstructions)
    per_image, focal_gain = False, None
    if best is not None and refine_focal_per_image and best.num_cameras() < best.num_reg_images():
        start = time.perf_counter()
        before = float(best.compute_mean_reprojection_error())
        split = split_cameras(best)
        refine_focal_lengths(split, camera_model not in ("PINHOLE", "SIMPLE_PINHOLE"))
        after = float(split.compute_mean_reprojection_error())
        seconds["per_image_ba"] = time.perf_counter() - start
        focal_gain = 1.0 - after / before if before > 0 else 0.0
        # K-1 more unknowns, weakly determined for a small object (focal/depth ambiguity):
        # keep them only when they explain the keypoints clearly better
        if focal_gain >= min_focal_gain:
            best, per_image = split, True
        log.info("per-image focal lengths: reprojection error %.4f -> %.4f px (%.1f%% lower); %s", before, after,
                 100 * focal_gain, "kept" if per_image else f"kept the shared camera (gain < {min_focal_gain:.0%})")
    registered: List[str] = []
    model_dir = work_dir / "sparse" / "0"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    if best is not None:
        for image in best.images.values():
            if image.has_pose:
                image.name = names[image.name]  # the photo's own file name (view_000.exr)
                registered.append(image.name)
        model_dir.mkdir(parents=True)
        best.write_text(str(model_dir))
    registered.sort()
    unregistered = sorted(set(names.values()) - set(registered))
    result = {"model_dir": str(model_dir) if best is not None else None,
              "registered": registered, "unregistered": unregistered, "num_images": len(names),
              "mean_reprojection_error": float(best.compute_mean_reprojection_error()) if best is not None else None,
              "num_points3D": int(best.num_points3D()) if best is not None else 0,
              "num_models": len(reconstructions), "camera_model": camera_model,
              "camera_mode": camera_mode.name, "per_image_focal": per_image or best is not None and
              best.num_cameras() >= best.num_reg_images(), "per_image_focal_gain": focal_gain, "mapper": mapper,
              "seconds": {k: round(v, 2) for k, v in seconds.items()}}
    message = (f"SfM ({mapper}, {camera_model}, {camera_mode.name}) registered {len(registered)} of "
               f"{len(names)} photos, {result['num_points3D']} points, mean reprojection error "
               f"{result['mean_reprojection_error'] or float('nan'):.3f} px")
    log.info(message)
    if progress:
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


def _has_distortion(camera) -> bool:
    extra = list(camera.extra_params_idxs())
    params = np.asarray(camera.params, dtype=np.float64)
    return bool(extra) and float(np.abs(params[extra]).max()) > 1e-12


def _remap(data: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, nearest: bool = False) -> np.ndarray:
    import cv2

    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(data, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def undistort_to_pinhole(model_dir: str | Path, image_dir: str | Path, out_dir: str | Path,
                         mask_dir: str | Path | None = None, image_names: Optional[Sequence[str]] = None) -> dict:
    """A PINHOLE copy of a COLMAP model and of its photos, at the original image size.

    Each distorted camera (SIMPLE_RADIAL, RADIAL, OPENCV, ...) becomes a PINHOLE camera with
    the same size, focal length and principal point; every photo (and mask) is resampled
    through the inverse of its camera's distortion with OpenCV. Linear EXR stays linear EXR
    (float32); PNG/JPEG/TIFF are resampled in their stored values and written with their own
    name and format, so the model's image names keep matching the files. Pixels that fall
    outside the original photo become 0 (and 0 in the mask). Writes ``out_dir/sparse/0``
    (text), ``out_dir/images/``, ``out_dir/masks/``; returns a dict of those paths and the
    number of cameras changed.
    """
    import cv2
    import pycolmap

    from svflash.io.images import IMAGE_SUFFIXES, read_image, read_mask, write_exr

    model_dir, image_dir, out_dir = Path(model_dir), Path(image_dir), Path(out_dir)
    reconstruction = pycolmap.Reconstruction(str(model_dir))
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    masks_out = out_dir / "masks"
    masks_in = {p.stem: p for p in Path(mask_dir).iterdir()} if mask_dir and Path(mask_dir).is_dir() else {}
    maps, changed = {}, 0
    for camera_id, camera in reconstruction.cameras.items():
        if not _has_distortion(camera):
            maps[camera_id] = None
            continue
        width, height = int(camera.width), int(camera.height)
        fx, fy = float(camera.focal_length_x), float(camera.focal_length_y)
        cx, cy = float(camera.principal_point_x), float(camera.principal_point_y)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64) + 0.5, np.arange(height, dtype=np.float64) + 0.5)
        rays = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1)
        source = camera.img_from_cam(rays, check_cheirality=False) - 0.5  # COLMAP pixel centres at +0.5
        maps[camera_id] = (source[:, 0].reshape(height, width).astype(np.float32),
                           source[:, 1].reshape(height, width).astype(np.float32))
        camera.model = pycolmap.CameraModelId.PINHOLE
        camera.params = [fx, fy, cx, cy]
        changed += 1
    wanted = set(image_names) if image_names is not None else None
    for image in reconstruction.images.values():
        if wanted is not None and image.name not in wanted:
            continue
        source = image_dir / image.name
        target = out_dir / "images" / image.name
        mapping = maps.get(image.camera_id)
        if target.exists() or target.is_symlink():
            target.unlink()
        if mapping is None:
            os.symlink(source.resolve(), target)
        elif source.suffix.lower() == ".exr":
            write_exr(target, _remap(read_image(source), *mapping))
        elif source.suffix.lower() in IMAGE_SUFFIXES:
            raw = cv2.imread(str(source), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise SfMError(f"{source}: cannot be read for undistortion")
            cv2.imwrite(str(target), _remap(raw, *mapping))
        mask = masks_in.get(Path(image.name).stem)
        if mask is not None:
            masks_out.mkdir(parents=True, exist_ok=True)
            data = read_mask(mask).astype(np.uint8) * 255
            if mapping is not None:
                data = _remap(data, *mapping, nearest=True)
            cv2.imwrite(str(masks_out / (Path(image.name).stem + ".png")), data)
    sparse = out_dir / "sparse" / "0"
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir(parents=True)
    reconstruction.write_text(str(sparse))
    return {"model_dir": str(sparse), "image_dir": str(out_dir / "images"),
            "mask_dir": str(masks_out) if masks_out.is_dir() else None, "cameras_undistorted": changed}


def similarity_transform(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama's similarity ``(scale, rotation (3, 3), translation (3,))`` minimising
    ``Σ |s R source_i + t − target_i|²`` for matched points ``(N, 3)`` (N >= 3, not collinear):
    e.g. SfM camera centres onto known ones, to compare a reconstruction with ground truth."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    mean_source, mean_target = source.mean(0), target.mean(0)
    a, b = source - mean_source, target - mean_target
    u, d, vt = np.linalg.svd(b.T @ a / len(source))
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u @ vt))
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / (a ** 2).sum(1).mean())
    return scale, rotation, mean_target - scale * rotation @ mean_source


def scale_to_camera_distance(model_dir: str | Path, camera_distance: float) -> float:
    """Scale a COLMAP model in place so that the mean distance from the camera centres to the
    median of its 3D points is ``camera_distance`` (capture units); returns the factor.

    SfM recovers poses only up to a similarity; the flash offset (flash.yaml, in capture
    units, camera frame) and the 1/d² falloff need the scene in those units, so one measured
    length fixes it: here the typical camera-to-object distance (a tape measure suffices:
    an error of x% in it scales the flash offset by x%).
    """
    import pycolmap

    if camera_distance <= 0:
        raise SfMError(f"camera_distance={camera_distance} must be positive (capture units)")
    reconstruction = pycolmap.Reconstruction(str(model_dir))
    centres = np.array([image.projection_center() for image in reconstruction.images.values() if image.has_pose])
    points = np.array([point.xyz for point in reconstruction.points3D.values()])
    if len(centres) == 0 or len(points) == 0:
        raise SfMError(f"{model_dir}: the SfM model has no posed photos or no 3D points to scale")
    current = float(np.linalg.norm(centres - np.median(points, axis=0), axis=1).mean())
    factor = camera_distance / current
    reconstruction.transform(pycolmap.Sim3d(factor, pycolmap.Rotation3d(), np.zeros(3)))
    reconstruction.write_text(str(model_dir))
    return factor


def sfm_report(capture_dir: str | Path | None) -> Optional[Path]:
    """``sfm.json`` of a capture directory that ``ensure_poses`` made (it sits next to the
    capture, in ``output/sfm/``), or None for a capture with its own COLMAP model."""
    if not capture_dir:
        return None
    report = Path(capture_dir).parent / "sfm.json"
    return report if report.is_file() else None


def _link(source: Path, target: Path) -> None:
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
    from svflash.io.capture import read_capture_options
    from svflash.io.colmap import find_model_dir

    capture_dir, output_dir = Path(capture_dir), Path(output_dir)
    report = {} if report is None else report
    if find_model_dir(capture_dir) is not None:
        report["sfm"] = False
        return capture_dir
    files = _image_files(capture_dir / "images")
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

    needs_undistortion = any(_has_distortion(c) for c in pycolmap.Reconstruction(str(model_dir)).cameras.values())
    if needs_undistortion:
        undistorted = undistort_to_pinhole(model_dir, capture_dir / "images", work / "undistorted",
                                           mask_dir=capture_dir / "masks", image_names=registered)
        for name in keep:
            source = Path(undistorted["image_dir"]) / name
            _link(source if source.exists() else capture_dir / "images" / name, out / "images" / name)
        (out / "sparse").mkdir()
        _link(Path(undistorted["model_dir"]), out / "sparse" / "0")
        if undistorted["mask_dir"]:
            _link(Path(undistorted["mask_dir"]), out / "masks")
        info["undistorted"] = True
    else:
        for name in keep:
            _link(capture_dir / "images" / name, out / "images" / name)
        (out / "sparse").mkdir()
        _link(model_dir, out / "sparse" / "0")
        if (capture_dir / "masks").is_dir():
            _link(capture_dir / "masks", out / "masks")
        info["undistorted"] = False
    for name in ("flash.yaml", "capture.yaml", "mesh.ply", "mesh.obj"):
        if (capture_dir / name).is_file():
            _link(capture_dir / name, out / name)
    (work / "sfm.json").write_text(json.dumps(info, indent=1))   # found again by sfm_report(out)
    log.info("SfM registered %d of %d photos; unregistered (left out): %s", len(registered), result["num_images"],
             ", ".join(unregistered) or "none")
    return out


_CUDA_PROBE = ("import pycolmap, sys; "
               "flag = getattr(pycolmap, 'has_cuda', None); "
               "flag = flag() if callable(flag) else flag; "
               "sys.stdout.write('1' if flag else '0')")


def cuda_mvs_available(timeout: float = 60.0) -> bool:
    """Whether pycolmap can run dense MVS (``patch_match_stereo``): a CUDA build and a GPU.

    Probed in a subprocess, since the CUDA build aborts the process (SIGABRT) without a
    GPU; any failure of the probe counts as False.
    """
    try:
        done = subprocess.run([sys.executable, "-c", _CUDA_PROBE], capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError):
        return False
    if done.returncode != 0 or done.stdout.strip() != "1":
        return False
    try:
        probe = ("import torch, sys; sys.stdout.write('1' if torch.cuda.is_available() else '0')")
        gpu = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=timeout)
        return gpu.returncode == 0 and gpu.stdout.strip() == "1"
    except (OSError, subprocess.SubprocessError):
        return False
