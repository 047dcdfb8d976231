"""The capture directory format (see docs/capture_format.md) read into a ``Capture``.

    DIR/images/        photos: linear EXR, or 8/16-bit PNG/TIFF/JPEG (sRGB or linear)
    DIR/masks/         optional, same stem as the photo, nonzero = object
    DIR/sparse/0/      COLMAP model (text or binary): cameras and world-to-camera poses
    DIR/flash.yaml     position: [x, y, z] (camera frame, OpenCV axes), intensity: [r, g, b]
    DIR/capture.yaml   optional: units, colour_space, exposures, brackets, saturation
"""
from __future__ import annotations

from svflash.errors import UserError

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
import yaml

from svflash.io.colmap import ColmapError, find_model_dir, read_model
from svflash.io.images import IMAGE_SUFFIXES, ImageError, read_image, read_mask
from svflash.io.radiometry import merge_exposures
from svflash.types import Cameras, Capture, Flash

__all__ = ["CaptureError", "CaptureOptions", "load_capture", "read_flash", "read_capture_options",
           "list_images", "bracket_groups"]

UNITS = ("m", "cm", "mm", "unit")
COLOUR_SPACES = ("srgb", "linear")


class CaptureError(UserError, ValueError):
    """The capture directory is incomplete or inconsistent; the message says how to fix it."""


@dataclass
class CaptureOptions:
    """The contents of ``capture.yaml`` (all optional)."""
    units: str = "unit"
    colour_space: str = "srgb"
    exposures: Dict[str, float] = field(default_factory=dict)
    brackets: Dict[str, List[str]] = field(default_factory=dict)
    saturation: float = 0.99
    black: float = 0.002


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise CaptureError(f"{path}: not valid YAML ({error})") from error
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: must hold a mapping of keys to values")
    return data


def _vector(path: Path, key: str, value, length: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        array = np.zeros(0)
    if array.shape != (length,) or not np.isfinite(array).all():
        raise CaptureError(f"{path}: `{key}` must be a list of {length} finite numbers, got {value!r}")
    return array


def read_flash(path: Path) -> dict:
    """Read ``flash.yaml``: position (3,), intensity (3,), optional falloff table."""
    if not path.is_file():
        raise CaptureError(f"{path}: missing. Write it with `position: [x, y, z]` (the flash in the camera "
                           "frame, x right, y down, z forward, scene units) and `intensity: [r, g, b]`, "
                           "or make it with `svflash calibrate`")
    data = _read_yaml(path)
    unknown = set(data) - {"position", "intensity", "falloff"}
    if unknown:
        raise CaptureError(f"{path}: unknown keys {sorted(unknown)}; allowed: position, intensity, falloff")
    for key in ("position", "intensity"):
        if key not in data:
            raise CaptureError(f"{path}: `{key}` is missing")
    flash = {"position": _vector(path, "position", data["position"], 3),
             "intensity": _vector(path, "intensity", data["intensity"], 3)}
    if (flash["intensity"] <= 0).any():
        raise CaptureError(f"{path}: `intensity` must be positive in every channel")
    falloff = data.get("falloff")
    if falloff is not None:
        if not isinstance(falloff, dict) or set(falloff) != {"angles_deg", "values"}:
            raise CaptureError(f"{path}: `falloff` must have `angles_deg` and `values` lists of equal length")
        angles = np.asarray(falloff["angles_deg"], dtype=np.float64)
        values = np.asarray(falloff["values"], dtype=np.float64)
        if angles.shape != values.shape or angles.size < 2 or (np.diff(angles) <= 0).any():
            raise CaptureError(f"{path}: `falloff.angles_deg` must increase and match `falloff.values` in length")
        flash["falloff"] = (np.radians(angles), values)
    return flash


def read_capture_options(path: Path) -> CaptureOptions:
    if not path.is_file():
        return CaptureOptions()
    data = _read_yaml(path)
    known = set(CaptureOptions.__dataclass_fields__)
    unknown = set(data) - known
    if unknown:
        raise CaptureError(f"{path}: unknown keys {sorted(unknown)}; allowed: {', '.join(sorted(known))}")
    options = CaptureOptions(**data)
    if options.units not in UNITS:
        raise CaptureError(f"{path}: units={options.units!r}; choose one of {', '.join(UNITS)}")
    if options.colour_space not in COLOUR_SPACES:
        raise CaptureError(f"{path}: colour_space={options.colour_space!r}; choose one of {', '.join(COLOUR_SPACES)}")
    return options


def list_images(images_dir: Path) -> List[Path]:
    if not images_dir.is_dir():
        raise CaptureError(f"{images_dir}: missing; put the photos in an `images/` folder")
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CaptureError(f"{images_dir}: holds no photos ({', '.join(IMAGE_SUFFIXES)})")
    return files


def bracket_groups(files: List[Path], options: CaptureOptions, options_path: Path) -> Dict[str, List[Path]]:
    """Photo name -> its files (one file, or a bracket listed in ``capture.yaml``; a bracket's
    photo is named after its first file)."""
    by_name = {f.name: f for f in files}
    grouped: Dict[str, List[Path]] = {}
    used = set()
    for group, members in options.brackets.items():
        missing = [m for m in members if m not in by_name]
        if missing:
            raise CaptureError(f"{options_path}: bracket {group!r} lists {missing}, not found in images/")
        grouped[members[0]] = [by_name[m] for m in members]
        used.update(members)
    for f in files:
        if f.name not in used:
            grouped[f.name] = [f]
    return dict(sorted(grouped.items()))


def _exposure(name: str, options: CaptureOptions, options_path: Path) -> float:
    value = float(options.exposures.get(name, 1.0))
    if not (value > 0 and math.isfinite(value)):
        raise CaptureError(f"{options_path}: exposure of {name} must be positive, got {value}")
    return value


def _load_photo(members: List[Path], options: CaptureOptions, options_path: Path):
    images = [read_image(m, options.colour_space) for m in members]
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        raise CaptureError(f"bracket {[m.name for m in members]} mixes image sizes {sorted(shapes)}")
    exposures = np.array([_exposure(m.name, options, options_path) for m in members])
    integer_input = members[0].suffix.lower() != ".exr"
    if len(members) == 1 and not integer_input:
        return images[0] / exposures[0], np.ones(images[0].shape[:2], np.float32)
    saturation = options.saturation if integer_input else np.inf
    return merge_exposures(np.stack(images), exposures, saturation, options.black if len(members) > 1 else 0.0)


def _falloff_tensors(flash: dict, dtype):
    if "falloff" not in flash:
        return None, None
    angles, values = flash["falloff"]
    return torch.as_tensor(angles, dtype=dtype), torch.as_tensor(values, dtype=dtype)


def load_capture(root: str | Path, *, dtype: torch.dtype = torch.float32, device="cpu",
                 progress: bool = False) -> Capture:
    """Read a capture directory into a ``Capture`` (all photos in the training split)."""
    from svflash.progress import progress_bar

    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: capture directory not found")
    options_path = root / "capture.yaml"
    options = read_capture_options(options_path)
    flash = read_flash(root / "flash.yaml")
    groups = bracket_groups(list_images(root / "images"), options, options_path)
    model_dir = find_model_dir(root)
    if model_dir is None:
        raise CaptureError(f"{root}: no COLMAP model in sparse/0 (cameras, images, points3D as .txt or .bin); "
                           "run SfM (e.g. `colmap mapper`) and put its model there")
    try:
        poses = read_model(model_dir)
    except ColmapError as error:
        raise CaptureError(str(error)) from error

    names, photos, masks, confidences, intrinsics, extrinsics = [], [], [], [], [], []
    size = None
    for name, members in progress_bar(groups.items(), "reading photos", progress, total=len(groups)):
        pose = next((poses[m.name] for m in members if m.name in poses), None)
        if pose is None:
            raise CaptureError(f"{members[0]}: has no pose in {model_dir}; remove the photo or re-run SfM with it")
        try:
            radiance, confidence = _load_photo(members, options, options_path)
        except ImageError as error:
            raise CaptureError(str(error)) from error
        height, width = radiance.shape[:2]
        if size is None:
            size = (width, height)
        if (width, height) != size:
            raise CaptureError(f"{members[0]}: is {width}x{height}, the other photos are {size[0]}x{size[1]}; "
                               "all photos must have one size")
        if (pose.width, pose.height) != (width, height):
            raise CaptureError(f"{members[0]}: is {width}x{height} but its COLMAP camera is "
                               f"{pose.width}x{pose.height}; use the images the model was made from")
        group = next((g for g, files in options.brackets.items() if files and files[0] == members[0].name), None)
        mask_path = _mask_path(root / "masks", members[0], group)
        if mask_path is not None:
            try:
                mask = read_mask(mask_path)
            except ImageError as error:
                raise CaptureError(str(error)) from error
            if mask.shape != (height, width):
                raise CaptureError(f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]}, its photo is "
                                   f"{width}x{height}; masks must match their photos")
        else:
            mask = np.ones((height, width), bool)
        names.append(name)
        photos.append(torch.from_numpy(np.ascontiguousarray(radiance.transpose(2, 0, 1))))
        masks.append(torch.from_numpy(mask))
        confidences.append(torch.from_numpy(confidence))
        intrinsics.append(pose.intrinsics)
        extrinsics.append(pose.world_to_camera)

    count = len(names)
    cameras = Cameras(torch.as_tensor(np.stack(intrinsics), dtype=dtype),
                      torch.as_tensor(np.stack(extrinsics), dtype=dtype), size[0], size[1])
    angles, values = _falloff_tensors(flash, dtype)
    flash_model = Flash(torch.as_tensor(flash["position"], dtype=dtype).expand(count, 3).clone(),
                        torch.as_tensor(flash["intensity"], dtype=dtype).expand(count, 3).clone(),
                        angles, values)
    capture = Capture(names=tuple(names), photos=torch.stack(photos).to(dtype), masks=torch.stack(masks),
                      cameras=cameras, flash=flash_model, train=torch.ones(count, dtype=torch.bool),
                      confidence=torch.stack(confidences).to(dtype), units=options.units, source=str(root))
    return capture.to(device=device)


def _mask_path(masks_dir: Path, photo: Path, group: Optional[str] = None) -> Optional[Path]:
    """The mask of a photo: ``masks/<stem>.<ext>``, or for a bracket ``masks/<group>.<ext>``."""
    if not masks_dir.is_dir():
        return None
    for stem in [photo.stem] + ([group] if group else []):
        for suffix in (".png", ".tif", ".tiff", ".jpg", ".exr"):
            candidate = masks_dir / f"{stem}{suffix}"
            if candidate.is_file():
                return candidate
    raise CaptureError(f"{masks_dir}: has no mask for {photo.name} (expected {photo.stem}.png); "
                       "add it, or remove masks/ to use whole photos")
