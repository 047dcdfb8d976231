"""The capture directory format (see docs/capture_format.md) read into a ``Capture``.

    DIR/images/        photos: linear EXR, or 8/16-bit PNG/TIFF/JPEG (sRGB or linear)
    DIR/masks/         optional, same stem as the photo, nonzero = object
    DIR/sparse/0/      COLMAP model (text or binary): cameras and world-to-camera poses
    DIR/flash.yaml     position: [x, y, z] (camera frame, OpenCV axes), intensity: [r, g, b]
    DIR/capture.yaml   optional: units, colour_space, exposures, brackets, saturation, tags,
                       exposure_factors, raw_white_balance, raw_colour, response
    DIR/exposures.csv  optional: per-photo exposure tags (see svflash.io.exif)

Photos may be RAW files (svflash.io.raw); their exposure (time, ISO, aperture) comes from
their tags (svflash.io.exif) unless ``exposures`` gives relative exposures explicitly.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np
import torch
import yaml

from svflash.errors import UserError, some_of
from svflash.io.colmap import ColmapError, find_model_dir, read_model
from svflash.io.exif import (
    EXPOSURE_FACTORS,
    PhotoTags,
    TagError,
    apply_overrides,
    missing_factor_message,
    parse_overrides,
    read_exposures_csv,
    read_tags,
    relative_exposures,
)
from svflash.io.images import IMAGE_SUFFIXES, ImageError, read_mask, read_photo
from svflash.io.radiometry import (
    apply_response,
    clip_level,
    clip_level_text,
    group_brackets,
    merge_exposures,
    recover_response,
)
from svflash.io.raw import RAW_COLOURS, RAW_SUFFIXES, is_raw
from svflash.types import Cameras, Capture, Flash

__all__ = ["CaptureError", "CaptureOptions", "CapturePlan", "load_capture", "read_flash", "read_capture_options",
           "list_images", "is_photo_file", "bracket_groups", "plan_capture", "capture_inputs", "photo_problem",
           "PHOTO_SUFFIXES", "MASK_SUFFIXES", "response_table", "photo_radiance", "mask_file", "clip_notes"]

UNITS = ("m", "cm", "mm", "unit")
COLOUR_SPACES = ("srgb", "linear")
PHOTO_SUFFIXES = IMAGE_SUFFIXES + RAW_SUFFIXES
TAGGED_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff") + RAW_SUFFIXES  # formats that carry EXIF
MASK_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".exr")  # a photo's mask: masks/<stem><suffix>, first found


class CaptureError(UserError, ValueError):
    """The capture directory is incomplete or inconsistent; the message says how to fix it."""


def _warn(message: str) -> None:
    """Something doubtful but usable (missing tags, 8-bit input, flash not fired): logged once as a
    warning of the ``svflash`` logger (and kept in ``CapturePlan.notes``)."""
    import logging

    logging.getLogger("svflash").warning(message)


@dataclass
class CaptureOptions:
    """The contents of ``capture.yaml`` (all optional); ranges and choices in the field metadata
    are checked by ``read_capture_options``."""
    units: str = field(default="unit", metadata={"choices": UNITS})
    colour_space: str = field(default="srgb", metadata={"choices": COLOUR_SPACES})
    exposures: Dict[str, float] = field(default_factory=dict)
    brackets: Union[Dict[str, List[str]], str] = field(default_factory=dict)
    saturation: float = field(default=0.99, metadata={"range": (0.0, 1.0), "positive": True})  # of full scale,
    # integer files; an EXR has none: its clip level is found from the pixels (radiometry.clip_level)
    black: float = field(default=0.002, metadata={"range": (0.0, 1.0)})
    tags: Dict[str, dict] = field(default_factory=dict)  # per file: exposure_time, iso, f_number, flash_ev ...
    exposure_factors: List[str] = field(default_factory=lambda: ["time", "iso", "aperture"],  # what exposure is
                                        metadata={"item_choices": tuple(EXPOSURE_FACTORS)})
    raw_white_balance: Optional[List[float]] = None  # R, G, B multipliers for RAW; None = the camera's as-shot
    raw_colour: str = field(default="camera", metadata={"choices": RAW_COLOURS})  # camera RGB or linear sRGB
    response: str = ""  # 8-bit decoding: "" (colour_space), "recover" (from a bracket) or a 256x3 CSV
    bracket_gap_seconds: float = field(default=2.0, metadata={"range": (0.0, None)})  # `brackets: auto`: most
    # seconds between one photo's end and the next


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key written twice in one mapping (YAML keeps the last)."""

    def construct_mapping(self, node, deep=False):
        keys = [self.construct_object(key, deep=deep) for key, _ in node.value]
        twice = sorted({str(key) for key in keys if keys.count(key) > 1})
        if twice:
            raise yaml.constructor.ConstructorError(None, None, f"`{twice[0]}` is written twice (the second "
                                                    "would silently win); keep one", node.start_mark)
        return super().construct_mapping(node, deep=deep)


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        reason = " ".join(str(error).split())
        raise CaptureError(f"{path}: not valid YAML ({reason}); fix or rewrite the file") from None
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: must hold a mapping of keys to values")
    return data


def _vector(path: Path, key: str, value, length: int) -> np.ndarray:
    array = _numbers(value)
    if array is None or array.shape != (length,) or not np.isfinite(array).all():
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
        flash["falloff"] = _falloff_table(path, falloff)
    return flash


def _falloff_table(path: Path, falloff) -> tuple:
    """flash.yaml's ``falloff`` as (angles in radians, values): angles increasing in [0, 180)
    degrees, values finite and >= 0, not all 0."""
    if not isinstance(falloff, dict) or set(falloff) != {"angles_deg", "values"}:
        raise CaptureError(f"{path}: `falloff` must have `angles_deg` and `values` lists of equal length")
    angles = _numbers(falloff["angles_deg"])
    values = _numbers(falloff["values"])
    if angles is None or values is None or angles.shape != values.shape or angles.size < 2 or \
            (np.diff(angles) <= 0).any():
        raise CaptureError(f"{path}: `falloff.angles_deg` must increase and match `falloff.values` in length")
    if not np.isfinite(angles).all() or angles[0] < 0 or angles[-1] >= 180:
        raise CaptureError(f"{path}: `falloff.angles_deg` must be finite angles from the camera axis in [0, 180), "
                           f"got {falloff['angles_deg']!r}")
    if not np.isfinite(values).all() or (values < 0).any() or not (values > 0).any():
        raise CaptureError(f"{path}: `falloff.values` must be finite, >= 0 and not all 0 (the flash's relative "
                           f"intensity at each angle, 1 on the axis), got {falloff['values']!r}")
    return np.radians(angles), values


def _numbers(value) -> Optional[np.ndarray]:
    """A flat float array of a list of numbers, or None when it is not one."""
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                        for v in value):
        return None
    return np.asarray(value, dtype=np.float64)


def _default_of(key: str):
    """The default of ``CaptureOptions``' field ``key``."""
    spec = CaptureOptions.__dataclass_fields__[key]
    return spec.default_factory() if spec.default_factory is not dataclasses.MISSING else spec.default


def read_capture_options(path: Path) -> CaptureOptions:
    """``capture.yaml`` (defaults when it is absent); a wrong key, type or value is an error
    naming the file, the key and what is allowed."""
    from svflash.config import ConfigError, validate_fields

    if not path.is_file():
        return CaptureOptions()
    data = _read_yaml(path)
    known = set(CaptureOptions.__dataclass_fields__)
    unknown = set(data) - known
    if unknown:
        raise CaptureError(f"{path}: unknown keys {sorted(unknown)}; allowed: {', '.join(sorted(known))}")
    empty = [key for key, value in data.items() if value is None and _default_of(key) is not None]
    if empty:
        raise CaptureError(f"{path}: `{empty[0]}` has no value (an empty line in YAML is null); give it a value or "
                           f"remove the line for the default ({_default_of(empty[0])!r})")
    options = CaptureOptions(**data)
    for key in ("exposures", "tags"):
        if not isinstance(getattr(options, key), dict):
            raise CaptureError(f"{path}: `{key}` must be a mapping of file names, got {getattr(options, key)!r}")
    if not isinstance(options.exposure_factors, list):
        raise CaptureError(f"{path}: `exposure_factors` must be a list such as [time, iso, aperture]")
    try:
        validate_fields(options)
    except ConfigError as error:
        raise CaptureError(f"{path}: {error}") from None
    bad = {name: value for name, value in options.exposures.items()
           if isinstance(value, bool) or not isinstance(value, (int, float))
           or not (math.isfinite(value) and value > 0)}
    if bad:
        name, value = next(iter(bad.items()))
        raise CaptureError(f"{path}: exposure of {name} must be a positive number, got {value!r}")
    if isinstance(options.brackets, str) and options.brackets != "auto":
        raise CaptureError(f"{path}: brackets={options.brackets!r}; write `auto` (group by timestamp and name "
                           "sequence) or a mapping {name: [file, file, ...]}")
    if not isinstance(options.brackets, (str, dict)) or (isinstance(options.brackets, dict) and not all(
            isinstance(files, list) and files and all(isinstance(f, str) for f in files)
            for files in options.brackets.values())):
        raise CaptureError(f"{path}: `brackets` must be `auto` or a mapping {{name: [file, file, ...]}}")
    white = options.raw_white_balance
    if white is not None and (_numbers(white) is None or len(white) not in (3, 4) or
                              not (np.isfinite(white).all() and min(white) > 0)):
        raise CaptureError(f"{path}: raw_white_balance must be 3 positive numbers (R, G, B multipliers), "
                           f"got {options.raw_white_balance!r}")
    if options.black >= options.saturation:
        raise CaptureError(f"{path}: black={options.black} must be below saturation={options.saturation}")
    return options


def is_photo_file(path: Path) -> bool:
    """A regular file with a photo suffix, not hidden (``._x.exr`` resource forks, partial writes)."""
    return path.suffix.lower() in PHOTO_SUFFIXES and not path.name.startswith(".") and path.is_file()


def list_images(images_dir: Path) -> List[Path]:
    if not images_dir.is_dir():
        raise CaptureError(f"{images_dir}: missing; put the photos in an `images/` folder")
    files = sorted(p for p in images_dir.iterdir() if is_photo_file(p))
    if not files:
        raise CaptureError(f"{images_dir}: holds no photos ({', '.join(IMAGE_SUFFIXES)} or camera RAW)")
    return files


def bracket_groups(files: List[Path], options: CaptureOptions, options_path: Path) -> Dict[str, List[Path]]:
    """Photo name -> its files (one file, or a bracket listed in ``capture.yaml``; a bracket's
    photo is named after its first file)."""
    by_name = {f.name: f for f in files}
    grouped: Dict[str, List[Path]] = {}
    used = set()
    manifest = options.brackets if isinstance(options.brackets, dict) else {}
    for group, members in manifest.items():
        missing = [m for m in members if m not in by_name]
        if missing:
            raise CaptureError(f"{options_path}: bracket {group!r} lists {missing}, not found in images/")
        grouped[members[0]] = [by_name[m] for m in members]
        used.update(members)
    for f in files:
        if f.name not in used:
            grouped[f.name] = [f]
    return dict(sorted(grouped.items()))


@dataclass
class CapturePlan:
    """What a capture directory holds before any pixel is read.

    Attributes:
        groups: photo name -> its files (one, or a bracket).
        tags: file name -> its exposure metadata (tags with overrides applied).
        exposures: file name -> relative exposure its values are divided by.
        flash_gain: file name -> flash intensity factor 2**flash_ev.
        notes: the warnings raised while planning (also logged), and those ``load_capture`` adds.
        clipped: EXR file name -> the level it is clipped flat at (``radiometry.clip_level``),
            filled by ``load_capture``: its pixels there count as saturated.
    """
    root: Path
    options: CaptureOptions
    options_path: Path
    flash: dict
    groups: Dict[str, List[Path]]
    tags: Dict[str, PhotoTags]
    exposures: Dict[str, float]
    flash_gain: Dict[str, float]
    notes: List[str] = field(default_factory=list)
    clipped: Dict[str, float] = field(default_factory=dict)


def _file_tags(files: List[Path], options: CaptureOptions, root: Path, options_path: Path) -> Dict[str, PhotoTags]:
    """Tags of every file (read only from formats that carry EXIF), with the overrides applied."""
    overrides: Dict[str, dict] = {}
    csv_path = root / "exposures.csv"
    try:
        if csv_path.is_file():
            overrides.update(read_exposures_csv(csv_path))
        for name, values in options.tags.items():
            if not isinstance(values, dict):
                raise TagError(f"{options_path}: tags.{name} must be a mapping such as {{exposure_time: 0.01}}")
            overrides.setdefault(name, {}).update(parse_overrides(str(options_path), name, values))
    except TagError as error:
        raise CaptureError(str(error)) from error
    names = {f.name for f in files}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise CaptureError(f"{options_path if options.tags else csv_path}: gives tags for {unknown[:5]}, "
                           "not found in images/")
    return {f.name: apply_overrides(read_tags(f) if f.suffix.lower() in TAGGED_SUFFIXES else PhotoTags(),
                                    overrides.get(f.name, {}))
            for f in files}


def _tag_exposures(files: List[Path], tags: Dict[str, PhotoTags], options: CaptureOptions,
                   options_path: Path, notes: List[str]) -> Dict[str, float]:
    """Relative exposures: capture.yaml's ``exposures`` when given, else from the tags."""
    if options.exposures:
        unknown = sorted(set(options.exposures) - {f.name for f in files})
        if unknown:
            raise CaptureError(f"{options_path}: gives exposures for {unknown[:5]}, not found in images/")
        return {f.name: float(options.exposures.get(f.name, 1.0)) for f in files}
    names = [f.name for f in files]
    try:
        values, absent = relative_exposures(names, [tags[n] for n in names], options.exposure_factors, options_path)
    except TagError as error:
        raise CaptureError(str(error)) from error
    raws = [f.name for f in files if is_raw(f)]
    for factor in absent:
        if raws:
            notes.append(missing_factor_message(EXPOSURE_FACTORS[factor], raws, options_path) +
                         "; counting it as equal for every photo, which is right only if they were all shot alike")
    return dict(zip(names, values.tolist()))


PLACEHOLDER_FLASH = {"position": np.zeros(3), "intensity": np.ones(3)}  # what `check` assumes without flash.yaml


def plan_capture(root: str | Path, problems: Optional[List[str]] = None) -> CapturePlan:
    """Read capture.yaml, flash.yaml, the file list, tags, exposures and bracket groups (no pixels).

    ``problems``: when given (``svflash check``), each part that fails is appended to it as a
    message and replaced by its default (no capture.yaml, a placeholder flash, no photos, no
    tags, exposure 1, single photos), so that everything else is still planned; without it the
    first problem is raised.
    """
    def attempt(read, fallback):
        if problems is None:
            return read()
        try:
            return read()
        except CaptureError as error:
            problems.append(str(error))
            return fallback() if callable(fallback) else fallback

    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: capture directory not found")
    options_path = root / "capture.yaml"
    options = attempt(lambda: read_capture_options(options_path), CaptureOptions)
    flash = attempt(lambda: read_flash(root / "flash.yaml"), dict(PLACEHOLDER_FLASH))
    files = attempt(lambda: list_images(root / "images"), list)
    notes: List[str] = []
    tags = attempt(lambda: _file_tags(files, options, root, options_path), lambda: {f.name: PhotoTags() for f in files})
    exposures = attempt(lambda: _tag_exposures(files, tags, options, options_path, notes),
                        lambda: {f.name: 1.0 for f in files})
    if options.brackets == "auto":
        automatic = group_brackets([f.name for f in files], [tags[f.name].timestamp for f in files],
                                   [tags[f.name].exposure_time for f in files], [exposures[f.name] for f in files],
                                   options.bracket_gap_seconds)
        options = CaptureOptions(**{**options.__dict__, "brackets": {g[0]: g for g in automatic if len(g) > 1}})
    groups = attempt(lambda: bracket_groups(files, options, options_path), lambda: {f.name: [f] for f in files})
    not_fired = [f.name for f in files if tags[f.name].flash_fired is False]
    if not_fired:
        notes.append(f"{some_of(not_fired)}: the file's tags say the flash did not fire; svflash models every "
                     "photo as lit by flash.yaml's flash: remove ambient-only photos (or move them to no_flash/ for "
                     "`svflash check`), or set `tags: {NAME: {flash_fired: true}}` in capture.yaml if the tag is wrong")
    eight_bit = [f.name for f in files if _is_eight_bit(f)]
    if eight_bit and options.colour_space == "srgb":
        how = ("the response recovered from the bracket" if options.response == "recover" else
               f"the response curve {options.response}" if options.response else "the inverse sRGB curve")
        notes.append(f"{len(eight_bit)} photos ({eight_bit[0]} ...) are 8-bit JPEG/PNG, not linear: decoded with "
                     f"{how}; a camera's tone curve differs from it, so shoot RAW for measurement "
                     "(or set `response: recover` in capture.yaml with an exposure bracket)")
    for note in notes:
        _warn(note)
    flash_gain = {f.name: 2.0 ** tags[f.name].flash_ev for f in files}
    return CapturePlan(root, options, options_path, flash, groups, tags, exposures, flash_gain, notes)


def capture_inputs(plan: CapturePlan) -> List[Path]:
    """Every file a run reads from the capture: its photos, the capture folder's own files
    (flash.yaml, capture.yaml, exposures.csv, a mesh, a response table ...) and everything
    under ``masks/`` and ``sparse/``, sorted (the resume fingerprint's files)."""
    root = plan.root
    files = {f for members in plan.groups.values() for f in members}
    files.update(p for p in root.iterdir() if p.is_file())
    for folder in (root / "masks", root / "sparse"):
        if folder.is_dir():
            files.update(p for p in folder.rglob("*") if p.is_file())
    return sorted(files)


def _is_eight_bit(path: Path) -> bool:
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        return True
    if suffix == ".png":
        with open(path, "rb") as handle:
            header = handle.read(25)
        return len(header) == 25 and header[24] == 8
    return False


def response_table(plan: CapturePlan) -> Optional[np.ndarray]:
    """The ``(256, 3)`` response that decodes the plan's 8-bit photos: None (inverse sRGB / linear),
    a CSV, or recovered; read once per capture and given to ``photo_radiance``."""
    response = plan.options.response
    if not response:
        return None
    if response == "recover":
        bracket = next((files for files in plan.groups.values() if len(files) > 1 and _is_eight_bit(files[0])), None)
        if bracket is None:
            raise CaptureError(f"{plan.options_path}: `response: recover` needs an exposure bracket of 8-bit photos "
                               "(list it under `brackets:` or use `brackets: auto`)")
        from svflash.io.images import read_raster
        codes = np.stack([read_raster(f)[0] for f in bracket])
        return recover_response(codes, np.array([plan.exposures[f.name] for f in bracket]))
    path = plan.root / response
    try:
        table = np.loadtxt(path, delimiter=",", ndmin=2)
    except (OSError, ValueError) as error:
        raise CaptureError(f"{plan.options_path}: response={response!r}: cannot read {path} ({error}); give a CSV "
                           "of 256 rows x 3 columns (linear value per code value), or `recover`") from error
    if table.shape != (256, 3) or (np.diff(table, axis=0) < 0).any():
        raise CaptureError(f"{path}: a response must be 256 rows x 3 columns, non-decreasing; got {table.shape}")
    return table


def photo_radiance(plan: CapturePlan, name: str, response: Optional[np.ndarray] = None):
    """One photo of ``plan`` (``name``: a key of ``plan.groups``; a bracket merged) as
    ``load_capture`` reads it: linear radiance ``(H, W, 3)`` divided by its exposure, and its
    confidence ``(H, W)`` (0 = clipped). ``response``: ``response_table(plan)``."""
    try:
        return _load_photo(plan.groups[name], plan.options, plan.exposures, response)
    except ImageError as error:
        raise CaptureError(str(error)) from error


def mask_file(plan: CapturePlan, name: str, masks_dir: Optional[Path] = None) -> Optional[Path]:
    """The mask file ``load_capture`` reads for photo ``name`` from ``masks_dir`` (default
    ``DIR/masks``): None without that folder; a ``CaptureError`` when the folder lacks it."""
    members = plan.groups[name]
    group = next((g for g, files in plan.options.brackets.items() if files and files[0] == members[0].name), None)
    return _mask_path(plan.root / "masks" if masks_dir is None else Path(masks_dir), members[0], group)


def _read_file(path: Path, options: CaptureOptions, response: Optional[np.ndarray]):
    """One file as linear ``(H, W, 3)`` plus its known-saturated ``(H, W)`` mask (None if unknown)."""
    if response is not None and _is_eight_bit(path):   # never a RAW file (JPEG, 8-bit PNG)
        from svflash.io.images import read_raster
        codes, _ = read_raster(path)
        if codes.shape[-1] == 1:
            codes = np.repeat(codes, 3, axis=-1)
        return apply_response(codes, response), codes.max(-1) >= round(255 * options.saturation)
    return read_photo(path, options.colour_space, options.raw_white_balance, options.raw_colour)


def _load_photo(members: List[Path], options: CaptureOptions, exposures: Dict[str, float],
                response: Optional[np.ndarray] = None, clipped: Optional[Dict[str, float]] = None):
    """One photo's radiance and confidence from its files (``exposures``: the plan's, per file).

    An EXR file has no saturation level of its own: where it is clipped flat (``clip_level``: a
    JPEG or TIFF converted to EXR, a clamping renderer), its pixels at that level count as
    saturated, as those at ``options.saturation`` of an integer file do; ``clipped``, when given,
    gets file name -> clip level of each such file."""
    read = [_read_file(m, options, response) for m in members]
    images = [image for image, _ in read]
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        raise CaptureError(f"bracket {[m.name for m in members]} mixes image sizes {sorted(shapes)}")
    relative = np.array([exposures[m.name] for m in members])
    known = [mask for _, mask in read]
    if all(mask is not None for mask in known) and is_raw(members[0]):
        saturated = np.stack(known)
        if len(members) == 1:
            return images[0] / relative[0], (~saturated[0]).astype(np.float32)
        return merge_exposures(np.stack(images), relative, 1.0 + 1e-6, options.black, saturated=saturated)
    if response is not None and all(mask is not None for mask in known):
        saturated = np.stack(known)
        return merge_exposures(np.stack(images), relative, float(response.max()) * (1 + 1e-6),
                               options.black if len(members) > 1 else 0.0, saturated=saturated)
    if members[0].suffix.lower() == ".exr":
        levels = [clip_level(image) if m.suffix.lower() == ".exr" else None for m, image in zip(members, images)]
        if clipped is not None:
            clipped.update({m.name: level for m, level in zip(members, levels) if level is not None})
        saturated = np.stack([np.zeros(image.shape[:2], bool) if level is None else image.max(-1) >= level
                              for image, level in zip(images, levels)])
        if len(members) == 1:
            return images[0] / relative[0], (~saturated[0]).astype(np.float32)
        return merge_exposures(np.stack(images), relative, np.inf, options.black, saturated=saturated)
    return merge_exposures(np.stack(images), relative, options.saturation,
                           options.black if len(members) > 1 else 0.0)


def _falloff_tensors(flash: dict, dtype):
    if "falloff" not in flash:
        return None, None
    angles, values = flash["falloff"]
    return torch.as_tensor(angles, dtype=dtype), torch.as_tensor(values, dtype=dtype)


class _PhotoStack:
    """The capture's photos ``(K, C, H, W)`` and confidences ``(K, H, W)``, allocated once in the
    capture's dtype and filled photo by photo (no list of photos and stacked copy: the peak memory
    of loading is the capture's own): tensors, or, when they would take more than
    ``max_memory_gb``, ``PhotoStore`` files in a new folder under ``cache_dir`` (the system's
    temporary folder when None). A photo of another size than the first is not stored (the loader
    refuses it once every size is known)."""

    def __init__(self, count: int, first_shape: tuple, dtype: torch.dtype, max_memory_gb: float,
                 cache_dir: Optional[Path]):
        import math
        import tempfile

        from svflash.photo_store import PhotoStore

        height, width, channels = first_shape
        self.gigabytes = count * (channels + 1) * height * width * torch.finfo(dtype).bits / 8 / 2 ** 30
        self.folder: Optional[Path] = None
        self.grey: List[bool] = []  # per stored photo: is_grey
        if math.isfinite(max_memory_gb) and self.gigabytes > max_memory_gb:
            if cache_dir is not None:
                Path(cache_dir).mkdir(parents=True, exist_ok=True)
            self.folder = Path(tempfile.mkdtemp(prefix="svflash_photos_", dir=cache_dir))
            self.photos = PhotoStore.create(self.folder / "photos.bin", count, (channels, height, width), dtype,
                                            remove_folder=True)
            self.confidence = PhotoStore.create(self.folder / "confidence.bin", count, (height, width), dtype,
                                                remove_folder=True)
        else:
            self.photos = torch.empty((count, channels, height, width), dtype=dtype)
            self.confidence = torch.empty((count, height, width), dtype=dtype)

    def put(self, index: int, radiance: np.ndarray, confidence: np.ndarray, source: Path) -> None:
        """Store photo ``index`` (read from ``source``): ``radiance`` ``(H, W, C)``, ``confidence`` ``(H, W)``."""
        self.grey.append(radiance.shape[2] == 3 and is_grey(radiance))  # here, not again from a file later
        if radiance.shape[:2] != tuple(self.photos.shape[2:]):
            return
        if radiance.shape[2] != self.photos.shape[1]:
            raise CaptureError(f"{source}: has {radiance.shape[2]} colour channels, the first photo "
                               f"{self.photos.shape[1]}; export every photo the same way")
        if isinstance(self.photos, torch.Tensor):
            self.photos[index].copy_(torch.from_numpy(np.ascontiguousarray(radiance)).permute(2, 0, 1))
            self.confidence[index].copy_(torch.from_numpy(np.ascontiguousarray(confidence)))
        else:
            self.photos.write(index, radiance.transpose(2, 0, 1))
            self.confidence.write(index, confidence)


def load_capture(root: str | Path, *, dtype: torch.dtype = torch.float32, device="cpu",
                 progress: bool = False, plan: Optional[CapturePlan] = None,
                 max_photo_memory_gb: float = float("inf"), cache_dir: Optional[str | Path] = None) -> Capture:
    """Read a capture directory into a ``Capture`` (all photos in the training split).

    ``plan``: the directory's ``plan_capture(root)`` when the caller has it already (not re-read).
    Photos and confidences that would take more than ``max_photo_memory_gb`` stay in files (a
    ``PhotoStore`` each, in a new folder under ``cache_dir``, default the system's temporary
    folder; removed when the capture is gone) and are read one at a time; the default holds them.
    """
    from svflash.progress import progress_bar

    plan = plan if plan is not None else plan_capture(root)
    root, options, flash, groups = plan.root, plan.options, plan.flash, plan.groups
    plan.clipped.clear()  # filled photo by photo below
    response = response_table(plan)
    model_dir = find_model_dir(root)
    if model_dir is None:
        raise CaptureError(f"{root}: no COLMAP model in sparse/0 (cameras, images, points3D as .txt or .bin); "
                           "run SfM (e.g. `colmap mapper`) and put its model there")
    try:
        poses = read_model(model_dir)
    except ColmapError as error:
        raise CaptureError(str(error)) from error

    flash_problem = flash_distance_problem(np.asarray(flash["position"], np.float64),
                                           np.stack([pose.world_to_camera for pose in poses.values()]))
    if flash_problem:
        units = "" if options.units == "unit" else f" (capture.yaml: units {options.units})"
        raise CaptureError(f"{root / 'flash.yaml'}: {flash_problem}{units}")
    names, masks, intrinsics, extrinsics, gains = [], [], [], [], []
    stack: Optional[_PhotoStack] = None
    sizes: Dict[str, tuple] = {}
    pose_sizes: Dict[str, tuple] = {}
    mask_errors: List[str] = []
    for name, members in progress_bar(groups.items(), "reading photos", progress, total=len(groups)):
        pose = next((poses[m.name] for m in members if m.name in poses), None)
        if pose is None:
            raise CaptureError(f"{members[0]}: has no pose in {model_dir}; remove the photo or re-run SfM with it")
        clipped: Dict[str, float] = {}
        try:
            radiance, confidence = _load_photo(members, options, plan.exposures, response, clipped)
        except ImageError as error:
            raise CaptureError(str(error)) from error
        height, width = radiance.shape[:2]
        sizes[name] = (width, height)
        pose_sizes[name] = (members[0], (pose.width, pose.height))
        gains.append(plan.flash_gain[members[0].name])
        mask_path = mask_file(plan, name)
        if mask_path is not None:
            try:
                mask = read_mask(mask_path)
            except ImageError as error:
                raise CaptureError(str(error)) from error
            if mask.shape != (height, width):
                mask_errors.append(f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]}, its photo is "
                                   f"{width}x{height}; masks must match their photos")
                mask = np.ones((height, width), bool)
        else:
            mask = np.ones((height, width), bool)
        problem = photo_problem(radiance, confidence, mask, options.saturation,
                                max(clipped.values()) if clipped else None)
        plan.clipped.update(clipped)
        if problem:
            raise CaptureError(f"{members[0]}: {problem}")
        if stack is None:  # the first photo fixes the size; one of another size is refused after the loop
            stack = _PhotoStack(len(groups), radiance.shape, dtype, max_photo_memory_gb,
                                None if cache_dir is None else Path(cache_dir))
        stack.put(len(names), radiance, confidence, members[0])
        names.append(name)
        masks.append(torch.from_numpy(mask))
        intrinsics.append(pose.intrinsics)
        extrinsics.append(pose.world_to_camera)

    size = _common_size(sizes)
    if mask_errors:
        raise CaptureError(mask_errors[0])
    assert stack is not None  # plan_capture refuses a capture without photos
    exr_files = [f.name for files in groups.values() for f in files if f.suffix.lower() == ".exr"]
    for note in mask_notes(names, masks, root / "masks") + grey_notes(names, stack.grey) + \
            clip_notes(plan.clipped, exr_files):
        plan.notes.append(note)
        _warn(note)
    for name, (first, pose_size) in pose_sizes.items():
        if pose_size != size:
            raise CaptureError(f"{first}: is {size[0]}x{size[1]} but its COLMAP camera is "
                               f"{pose_size[0]}x{pose_size[1]}; use the images the model was made from")
    count = len(names)
    cameras = Cameras(torch.as_tensor(np.stack(intrinsics), dtype=dtype),
                      torch.as_tensor(np.stack(extrinsics), dtype=dtype), size[0], size[1])
    angles, values = _falloff_tensors(flash, dtype)
    flash_model = Flash(torch.as_tensor(flash["position"], dtype=dtype).expand(count, 3).clone(),
                        torch.as_tensor(flash["intensity"], dtype=dtype).expand(count, 3) *
                        torch.as_tensor(gains, dtype=dtype).unsqueeze(-1),
                        angles, values)
    capture = Capture(names=tuple(names), photos=stack.photos, masks=torch.stack(masks),
                      cameras=cameras, flash=flash_model, train=torch.ones(count, dtype=torch.bool),
                      confidence=stack.confidence, units=options.units, source=str(root))
    return capture.to(device=device)


FLASH_DISTANCE_LIMIT = 3.0   # a flash further from the lens than 3x the object is not a flash capture


def object_distance(world_to_camera: np.ndarray) -> float:
    """The cameras' median distance to the point nearest all their optical axes (least squares;
    the object they look at), or, where the axes are nearly parallel, to the centres' mean;
    0 with fewer than 3 cameras. ``world_to_camera`` ``(K, 4, 4)`` OpenCV poses."""
    from svflash.types import camera_centres

    if len(world_to_camera) < 3:
        return 0.0
    centres = camera_centres(world_to_camera)                                   # (K, 3)
    axes = world_to_camera[:, 2, :3]                                            # (K, 3): R^T e_z, unit
    projector = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]           # (K, 3, 3)
    normal = projector.sum(0)
    if np.linalg.cond(normal) < 1e6:
        target = np.linalg.solve(normal, np.einsum("kij,kj->i", projector, centres))
    else:
        target = centres.mean(0)
    return float(np.median(np.linalg.norm(centres - target, axis=1)))


def flash_distance_problem(position: np.ndarray, world_to_camera: np.ndarray) -> Optional[str]:
    """Why flash.yaml's ``position`` ``(3,)`` or ``(K, 3)`` (camera frame) cannot be in the poses'
    units, or None: it lies more than ``FLASH_DISTANCE_LIMIT`` times the object's distance
    (:func:`object_distance`) from the lens, as millimetres in a capture in metres do."""
    offset = float(np.linalg.norm(np.reshape(position, (-1, 3)), axis=1).max())
    distance = object_distance(world_to_camera)
    if distance <= 0 or offset <= FLASH_DISTANCE_LIMIT * distance:
        return None
    return (f"the flash is {offset:.4g} from the lens, {offset / distance:.0f}x the cameras' distance to the object "
            f"({distance:.3g}); give its position in the units of the poses (sparse/), not millimetres or "
            "centimetres")


NEGATIVE_TOLERANCE = 0.01  # negatives down to 1% of a photo's peak pass: noise around a subtracted black level


def photo_problem(radiance: np.ndarray, confidence: np.ndarray, mask: np.ndarray, saturation: float,
                  exr_clip: Optional[float] = None) -> Optional[str]:
    """Why a photo cannot be used, judged inside its mask, or None: values clearly below 0
    (radiance cannot be negative), all 0 (a black photo), or every pixel clipped.

    Args:
        radiance: ``(H, W, 3)`` linear; confidence: ``(H, W)`` (0 = clipped); mask: ``(H, W)`` bool.
        saturation: capture.yaml's (integer files); exr_clip: the level an EXR photo is clipped
            flat at (``radiometry.clip_level``), None for other files or none found.
    """
    if not mask.any():
        return None  # an empty mask is a warning (mask_notes), all empty an error
    inside = radiance[mask]
    peak, lowest = float(inside.max()), float(inside.min())
    if lowest < -NEGATIVE_TOLERANCE * max(peak, 0.0):
        count = int((inside < -NEGATIVE_TOLERANCE * max(peak, 0.0)).any(-1).sum())
        return (f"{count} pixels inside its mask are negative (down to {lowest:.3g}; its peak is {peak:.3g}): a photo "
                "must hold linear radiance >= 0; re-export it without an offset")
    if peak <= 0.0 and (~mask).any() and float(radiance[~mask].max()) > 0.0:
        return ("every pixel inside its mask is 0 but the photo is lit outside it: is the mask inverted? (masks are "
                "nonzero = object, 0 = background)")
    if peak <= 0.0:
        return ("every pixel inside its mask is 0 (an all-black photo: the flash did not fire, the lens was covered "
                "or the exposure is wrong); remove the photo or shoot it again")
    if not (confidence[mask] > 0).any() and exr_clip is not None:
        return (f"every pixel inside its mask is clipped (the EXR is flat at {clip_level_text(exr_clip)}: made from a "
                "clipped source or by a clamping renderer); export linear EXR without clamping, shoot it darker, "
                "or remove it")
    if not (confidence[mask] > 0).any():
        return (f"every pixel inside its mask is clipped (saturated; capture.yaml's saturation is {saturation}); "
                "shoot it darker (exposure or flash power), add a darker bracket, or remove it")
    return None


def clip_notes(clipped: Dict[str, float], exr_files: List[str]) -> List[str]:
    """One warning for the EXR files clipped flat (``clipped``: file name -> clip level) among
    ``exr_files`` (every EXR file of the capture), or none."""
    if not clipped:
        return []
    levels = [clip_level_text(level) for level in sorted(set(clipped.values()))]
    at = levels[0] if len(levels) == 1 else f"{levels[0]} to {levels[-1]}"
    return [f"{len(clipped)} of {len(exr_files)} EXR photos are clipped flat at {at} (e.g. {sorted(clipped)[0]}): "
            "those pixels are left out; export linear EXR without clamping to keep the highlights"]


def mask_notes(names: List[str], masks: List[torch.Tensor], masks_dir: Path) -> List[str]:
    """Warnings for photos whose mask is empty; an error when every mask is."""
    empty = [name for name, mask in zip(names, masks) if not bool(mask.any())]
    if empty and len(empty) == len(names):
        raise CaptureError(f"{masks_dir}: every mask is empty (no nonzero pixel); a mask marks the object with "
                           "nonzero values: fix the masks, or remove masks/ to use whole photos")
    if not empty:
        return []
    return [f"{some_of(empty)}: the mask is empty, so the photo adds nothing; fix its mask in {masks_dir} or "
            "remove the photo"]


def is_grey(radiance: np.ndarray) -> bool:
    """Whether a photo ``(H, W, 3)`` has three equal channels (a single-channel image read as RGB)."""
    first, second, third = radiance[..., 0], radiance[..., 1], radiance[..., 2]
    return bool(np.array_equal(first, second) and np.array_equal(second, third))


def grey_notes(names: List[str], grey: List[bool]) -> List[str]:
    """A warning when some photos are grey (``grey[k]``: ``is_grey`` of photo k) and others colour."""
    greys = [name for name, flag in zip(names, grey) if flag]
    if not greys or len(greys) == len(names):
        return []
    return [f"{some_of(greys)}: grey (a single-channel image, or three equal channels) among "
            f"{len(names) - len(greys)} colour photos; it is used as the same value in R, G and B: "
            "re-export it in colour"]


def _common_size(sizes: Dict[str, tuple]) -> tuple:
    """The one (width, height) of all photos; an error naming the photos of other sizes."""
    from collections import Counter

    counts = Counter(sizes.values())
    common = counts.most_common(1)[0][0]
    odd = [f"{name} ({w}x{h})" for name, (w, h) in sizes.items() if (w, h) != common]
    if odd:
        raise CaptureError(f"{', '.join(odd[:10])}: not the size of the other {counts[common]} photos "
                           f"({common[0]}x{common[1]}); all photos must have one size: remove or re-export them")
    return common


def _mask_path(masks_dir: Path, photo: Path, group: Optional[str] = None) -> Optional[Path]:
    """The mask of a photo: ``masks/<stem>.<ext>``, or for a bracket ``masks/<group>.<ext>``."""
    if not masks_dir.is_dir():
        return None
    for stem in [photo.stem] + ([group] if group else []):
        for suffix in MASK_SUFFIXES:
            candidate = masks_dir / f"{stem}{suffix}"
            if candidate.is_file():
                return candidate
    raise CaptureError(f"{masks_dir}: has no mask for {photo.name} (expected {photo.stem}.png); "
                       "add it, or remove masks/ to use whole photos")
