"""Exposure metadata of photos: EXIF/TIFF tags (exifread), per-image overrides, relative exposure.

Tags read: ExposureTime (s), ISOSpeedRatings, FNumber, FocalLength (mm), Flash (fired bit)
and DateTimeOriginal (else DateTime, with SubSecTimeOriginal). RAW files that are TIFF
containers (DNG, CR2, NEF, ARW, KDC ...) and JPEGs carry them; EXR and PNG usually carry none.

Overrides, per file name, win over the tags: ``capture.yaml``'s
``tags: {NAME: {exposure_time: 0.01, iso: 200, f_number: 8, flash_ev: -1}}`` and an
``exposures.csv`` in the capture directory with a ``name`` column and any of the columns
``exposure_time, iso, f_number, focal_length, flash_fired, flash_ev``.

Relative exposure (what a photo's values are divided by) multiplies the factors named in
``exposure_factors`` (default all three): ``time`` = ExposureTime in seconds,
``iso`` = ISO / 100, ``aperture`` = 1 / FNumber^2. A factor that no photo carries counts as 1
(with a warning for RAW files); one that only some photos carry is an error naming them.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from svflash.errors import UserError, some_of

__all__ = ["PhotoTags", "TagError", "TAG_KEYS", "EXPOSURE_FACTORS", "read_tags", "read_exposures_csv",
           "parse_overrides", "apply_overrides", "relative_exposures", "missing_factor_message"]

TAG_KEYS = ("exposure_time", "iso", "f_number", "focal_length", "flash_fired", "flash_ev")
EXPOSURE_FACTORS = {"time": "exposure_time", "iso": "iso", "aperture": "f_number"}
_TAG_NAMES = {"exposure_time": "ExposureTime", "iso": "ISOSpeedRatings", "f_number": "FNumber"}


class TagError(UserError, ValueError):
    """Exposure metadata is missing, inconsistent or malformed; the message names the file and key."""


@dataclass(frozen=True)
class PhotoTags:
    """One photo's exposure metadata (None where unknown)."""
    exposure_time: Optional[float] = None
    iso: Optional[float] = None
    f_number: Optional[float] = None
    focal_length: Optional[float] = None
    flash_fired: Optional[bool] = None
    flash_ev: float = 0.0
    timestamp: Optional[datetime] = None

    def as_dict(self) -> dict:
        values = dataclasses.asdict(self)
        values["timestamp"] = self.timestamp.isoformat() if self.timestamp else None
        return values


def _number(tag) -> Optional[float]:
    if tag is None:
        return None
    try:
        value = tag.values[0] if isinstance(tag.values, (list, tuple)) else tag.values
        number = float(value.num) / float(value.den) if hasattr(value, "den") else float(value)
    except (AttributeError, IndexError, TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def _timestamp(tags: Mapping) -> Optional[datetime]:
    for key, subsec in (("EXIF DateTimeOriginal", "EXIF SubSecTimeOriginal"), ("Image DateTime", "EXIF SubSecTime")):
        if key in tags:
            try:
                stamp = datetime.strptime(str(tags[key]).strip(), "%Y:%m:%d %H:%M:%S")
            except ValueError:
                continue
            digits = re.sub(r"\D", "", str(tags.get(subsec, "")))
            return stamp.replace(microsecond=int((digits + "000000")[:6])) if digits else stamp
    return None


def _tag(tags: Mapping, name: str):
    return tags.get(f"EXIF {name}", tags.get(f"Image {name}"))


def read_tags(path: str | Path) -> PhotoTags:
    """The exposure tags of an image file; an unreadable header or missing tags give None fields."""
    import logging

    import exifread

    logger = logging.getLogger("exifread")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        with open(path, "rb") as handle:
            tags = exifread.process_file(handle, details=False)
    except Exception:  # exifread raises assorted errors on files without (valid) EXIF
        tags = {}
    finally:
        logger.setLevel(level)
    flash = _tag(tags, "Flash")
    fired = None
    if flash is not None:
        try:
            fired = bool(int(flash.values[0]) & 1)
        except (IndexError, TypeError, ValueError):
            fired = None
    iso = _tag(tags, "ISOSpeedRatings") or _tag(tags, "PhotographicSensitivity")
    return PhotoTags(exposure_time=_number(_tag(tags, "ExposureTime")), iso=_number(iso),
                     f_number=_number(_tag(tags, "FNumber")), focal_length=_number(_tag(tags, "FocalLength")),
                     flash_fired=fired, timestamp=_timestamp(tags))


MAX_FLASH_EV = 10.0     # stops; cameras offer about +-3, and 2^1000 overflows to an infinite flash


def _parse_value(source: str, name: str, key: str, value) -> object:
    if key == "flash_fired":
        text = str(value).strip().lower()
        if text in ("1", "true", "yes", "y"):
            return True
        if text in ("0", "false", "no", "n"):
            return False
        raise TagError(f"{source}: {name}: flash_fired={value!r}; write true or false")
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not math.isfinite(number) or (key != "flash_ev" and number <= 0):
        kind = "a finite number" if key == "flash_ev" else "a positive number"
        raise TagError(f"{source}: {name}: {key}={value!r} must be {kind}")
    if key == "flash_ev" and abs(number) > MAX_FLASH_EV:
        raise TagError(f"{source}: {name}: flash_ev={value!r} is out of range; it must be between -{MAX_FLASH_EV} "
                       f"and {MAX_FLASH_EV} (flash exposure compensation in stops: the flash's output is "
                       "2^flash_ev times its level in flash.yaml)")
    return number


def parse_overrides(source: str, name: str, values: Mapping) -> dict:
    """Checked overrides of one file (``TAG_KEYS`` only, numbers positive, ``flash_fired`` a bool);
    empty values are dropped. ``source`` (the file they came from) and ``name`` go into errors."""
    unknown = set(values) - set(TAG_KEYS)
    if unknown:
        raise TagError(f"{source}: {name}: unknown keys {sorted(unknown)}; allowed: {', '.join(TAG_KEYS)}")
    return {key: _parse_value(source, name, key, value) for key, value in values.items()
            if value is not None and str(value).strip() != ""}


def read_exposures_csv(path: str | Path) -> Dict[str, dict]:
    """File name -> overrides from an exposures CSV (``name`` column + any of ``TAG_KEYS``)."""
    path = Path(path)
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows or "name" not in rows[0]:
        raise TagError(f"{path}: needs a header row with a `name` column and any of {', '.join(TAG_KEYS)}")
    return {row["name"].strip(): parse_overrides(str(path), row["name"].strip(),
                                                  {k: v for k, v in row.items() if k != "name"})
            for row in rows}


def apply_overrides(tags: PhotoTags, overrides: Mapping) -> PhotoTags:
    """``tags`` with the fields in ``overrides`` (already parsed) replaced."""
    return dataclasses.replace(tags, **dict(overrides)) if overrides else tags


def missing_factor_message(key: str, names: Sequence[str], options_path: str | Path) -> str:
    return (f"{some_of(names)}: no {_TAG_NAMES.get(key, key)} tag; add it per photo in {options_path} as "
            f"`tags: {{{names[0]}: {{{key}: ...}}}}` or as an `{key}` column of exposures.csv")


def relative_exposures(names: Sequence[str], tags: Sequence[PhotoTags], factors: Sequence[str],
                       options_path: str | Path) -> tuple[np.ndarray, List[str]]:
    """Each photo's relative exposure from its tags (see the module docstring).

    Returns:
        exposures ``(K,)`` and the names of factors that no photo carried (counted as 1).
    Raises:
        TagError naming the files that lack a factor some other photos carry.
    """
    exposures = np.ones(len(names))
    absent = []
    for factor in factors:
        if factor not in EXPOSURE_FACTORS:
            raise TagError(f"{options_path}: exposure_factors lists {factor!r}; choose from "
                           f"{', '.join(EXPOSURE_FACTORS)}")
        key = EXPOSURE_FACTORS[factor]
        values = [getattr(t, key) for t in tags]
        missing = [n for n, v in zip(names, values) if v is None]
        if len(missing) == len(names):
            absent.append(factor)
            continue
        if missing:
            raise TagError(missing_factor_message(key, missing, options_path) +
                           " (the other photos have it, so their exposures may differ)")
        values = np.asarray(values, dtype=np.float64)
        exposures *= {"time": values, "iso": values / 100.0, "aperture": 1.0 / values ** 2}[factor]
    return exposures, absent
