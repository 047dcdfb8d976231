"""Undistortion of a COLMAP model: PINHOLE cameras and resampled photos.

``undistort_to_pinhole`` turns a model with lens distortion (SIMPLE_RADIAL, ...) into
PINHOLE cameras and resamples the original photos (linear EXR kept linear) and masks;
``has_distortion`` says whether a pycolmap camera needs it.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from svflash.geometry.sfm import SfMError

__all__ = ["has_distortion", "undistort_to_pinhole"]


def has_distortion(camera) -> bool:
    """Whether a pycolmap camera has distortion parameters, any of them nonzero."""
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
        if not has_distortion(camera):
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
