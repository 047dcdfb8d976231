"""The units of what the report and the run's plots show: every numeric axis and table column
says what its numbers are in, as ``name (unit)``.

    with_unit("test RMSE", RADIANCE)          'test RMSE (linear radiance)'
    length_unit("m")                          ('mm', 1000.0): lengths shown in mm, scene values x 1000
    metric_label("hausdorff_mean", "mm")      'Hausdorff mean (mm)'
    key_label("brdf.cutoff_degrees")          'brdf.cutoff_degrees (degrees)'

Radiance is the photos' linear value (exposure and gain divided out), relative to the flash's
``intensity``; lengths are in the capture's units, shown in mm when ``capture.yaml`` gives
them (m, cm, mm) and as "scene units" when it does not.
"""
from __future__ import annotations

from typing import Dict, Tuple

__all__ = ["RADIANCE", "SECONDS", "DEGREES", "DECIBELS", "RELATIVE", "PER_STERADIAN", "COUNT", "NUMBER",
           "SCENE_UNITS", "with_unit", "length_unit", "metric_label", "key_unit", "key_label"]

RADIANCE = "linear radiance"
SECONDS = "s"
DEGREES = "degrees"
DECIBELS = "dB"
RELATIVE = "relative"
PER_STERADIAN = "1/sr"
COUNT = "count"
NUMBER = "number"  # an iteration's or a job's number
SCENE_UNITS = "scene units"
MM_PER_UNIT = {"m": 1000.0, "cm": 10.0, "mm": 1.0}

# metrics.json keys -> (name, unit); "length" stands for the capture's length unit
METRICS: Dict[str, Tuple[str, str]] = {
    "iteration": ("iteration", NUMBER), "best_iteration": ("kept iteration", NUMBER),
    "train_rmse": ("train RMSE", RADIANCE), "test_rmse": ("test RMSE", RADIANCE),
    "train_psnr_db": ("train PSNR", DECIBELS), "test_psnr_db": ("test PSNR", DECIBELS),
    "hausdorff_mean": ("Hausdorff mean", "length"), "hausdorff_max": ("Hausdorff max", "length"),
    "normal_angle_deg": ("normal angle", DEGREES), "seconds_total": ("run time", SECONDS)}
# config key endings -> unit (the last part of a dotted key)
KEY_SUFFIXES = (("_degrees", DEGREES), ("_deg", DEGREES), ("_mm", "mm"), ("_px", "px"), ("_db", DECIBELS),
                ("_seconds", SECONDS), ("_s", SECONDS), ("_fraction", RELATIVE), ("_count", COUNT))
COUNT_KEYS = ("max_iterations", "subdivisions", "patience", "samples", "iterations", "views", "resolution")


def with_unit(name: str, unit: str) -> str:
    """``name (unit)``: the form of every label that shows numbers."""
    return f"{name} ({unit})"


def length_unit(units: str = "") -> Tuple[str, float]:
    """How lengths in the capture's ``units`` (``capture.yaml``: m, cm, mm, or unit / '' when
    not known) are shown: ``(label, factor)``, mm and the factor to mm when the scale is known,
    else ``("scene units", 1.0)``."""
    factor = MM_PER_UNIT.get(str(units))
    return ("mm", factor) if factor is not None else (SCENE_UNITS, 1.0)


def metric_label(key: str, length: str = SCENE_UNITS) -> str:
    """The label of a ``metrics.json`` key with its unit (``length``: the unit of distances);
    an unknown key is shown as it is."""
    if key not in METRICS:
        return key
    name, unit = METRICS[key]
    return with_unit(name, length if unit == "length" else unit)


def key_unit(key: str) -> str:
    """The unit of a numeric config key, from its name: ``..._deg`` degrees, ``..._mm`` mm,
    ``num_...`` and counts of things ``count``; else "config units" (the key's own)."""
    last = key.split(".")[-1].lower()
    for suffix, unit in KEY_SUFFIXES:
        if last.endswith(suffix):
            return unit
    if last.startswith("num_") or last in COUNT_KEYS:
        return COUNT
    return "config units"


def key_label(key: str, numeric: bool = True) -> str:
    """A swept config key as an axis or column label: with its unit when its values are
    numbers (``key_unit``), as it is when they are options (text)."""
    return with_unit(key, key_unit(key)) if numeric else key
