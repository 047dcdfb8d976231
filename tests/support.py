"""Helpers shared by the tests (not fixtures: those are in conftest.py). Import as
``from support import ...``: a module of its own name, since ``conftest`` is ambiguous once
sub-folders have conftest files too."""
from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
BLACK, WHITE = 200, 4000  # the raw levels of ``write_dng``'s files
FINISHED_RUN_OVERRIDES = ["brdf.num_basis=2", "pipeline.max_iterations=1", "progress=false"]  # conftest's finished_run


def make_synthetic(directory: Path, **overrides) -> Path:
    from svflash.synth import SynthOptions, make_capture

    options = SynthOptions(out=str(directory), num_photos=10, resolution=96, subdivisions=3, seed=3)
    for key, value in overrides.items():
        setattr(options, key, value)
    make_capture(options, progress=False)
    return directory


def register_plugin_distribution(plugin_dir: Path, root: Path) -> dict:
    """Make a plugin package an installed distribution on PYTHONPATH, without touching the
    environment: a dist-info (name, version and ``svflash.plugins`` entry points read from the
    plugin's setup.cfg) under ``root``, plus the package directory. Returns the environment
    for a subprocess."""
    import configparser

    parser = configparser.ConfigParser()
    parser.read(plugin_dir / "setup.cfg")
    name, version = parser["metadata"]["name"], parser["metadata"]["version"]
    info = root / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    entry_points = parser["options.entry_points"]["svflash.plugins"].strip()
    (info / "entry_points.txt").write_text(f"[svflash.plugins]\n{entry_points}\n")
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), str(plugin_dir)]))


def _rational(value: float) -> tuple:
    fraction = Fraction(value).limit_denominator(1_000_000)
    return fraction.numerator, fraction.denominator


def write_dng(path: Path, mosaic: np.ndarray, *, black: int = BLACK, white: int = WHITE,
              neutral=(1.0, 1.0, 1.0), exposure_time=None, iso=None, f_number=None) -> Path:
    """A minimal RGGB DNG (uncompressed CFA, 16-bit) with tifffile; rawpy reads it exactly."""
    import tifffile

    tags = [(33421, "H", 2, (2, 2)), (33422, "B", 4, (0, 1, 1, 2)), (50706, "B", 4, (1, 4, 0, 0)),
            (50708, "s", 0, "svflash test"), (50714, "H", 1, black), (50717, "H", 1, white),
            (50728, "2I", 3, tuple(v for n in neutral for v in _rational(n))),
            (50721, "2i", 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1))]
    if exposure_time is not None:
        tags.append((33434, "2I", 1, _rational(exposure_time)))
    if f_number is not None:
        tags.append((33437, "2I", 1, _rational(f_number)))
    if iso is not None:
        tags.append((34855, "H", 1, int(iso)))
    tifffile.imwrite(path, np.asarray(mosaic, np.uint16), photometric=32803, extratags=tags)
    return path


def uniform_mosaic(height: int, width: int, red: int, green: int, blue: int) -> np.ndarray:
    """``(H, W)`` RGGB mosaic with one raw value per colour."""
    mosaic = np.empty((height, width), np.uint16)
    mosaic[0::2, 0::2], mosaic[0::2, 1::2], mosaic[1::2, 0::2], mosaic[1::2, 1::2] = red, green, green, blue
    return mosaic


def as_png16(capture: Path, white=()) -> Path:
    """Turn a synthetic capture's EXR photos into linear 16-bit PNGs (clipped at 1), in place;
    the photos whose stem is in ``white`` become all 1 (clipped everywhere)."""
    from svflash.io.images import read_image, write_png

    for path in sorted((capture / "images").glob("*.exr")):
        image = np.ones_like(read_image(path)) if path.stem in white else read_image(path)
        write_png(path.with_suffix(".png"), image, srgb=False, bits=16)
        path.unlink()
    images = capture / "sparse" / "0" / "images.txt"
    images.write_text(images.read_text().replace(".exr", ".png"))
    return capture


def flash_capture(state, count: int = 24, resolution: int = 128, seed: int = 0):
    """A ``Capture`` of ``state`` rendered by the package's own renderer: ``count`` orbit cameras
    (0.35 m away, 30 deg field of view) of ``resolution``² pixels, each lit by its flash 2 cm
    beside the lens (intensity 0.15), masks from coverage, every photo a train photo."""
    import torch

    from svflash.render.observe import flash_positions
    from svflash.render.shade import PointLight, render_view
    from svflash.synth import orbit_cameras
    from svflash.types import Capture, Flash

    cameras = orbit_cameras(count, 0.35, resolution, 30.0, seed=seed)
    flash = Flash(torch.tensor([[0.02, 0.0, 0.0]] * count, dtype=torch.float64),
                  torch.full((count, 3), 0.15, dtype=torch.float64))
    blank = Capture(names=tuple(f"v{k}" for k in range(count)),
                    photos=torch.zeros(count, 3, resolution, resolution, dtype=torch.float64),
                    masks=torch.zeros(count, resolution, resolution, dtype=torch.bool), cameras=cameras, flash=flash,
                    train=torch.ones(count, dtype=torch.bool))
    lights = flash_positions(blank)
    photos, masks = zip(*[render_view(state, cameras.intrinsics[k], cameras.world_to_camera[k], resolution,
                                      resolution, PointLight(lights[k], flash.intensity[k])) for k in range(count)])
    return Capture(names=blank.names, photos=torch.stack(photos), masks=torch.stack(masks), cameras=cameras,
                   flash=flash, train=blank.train, units="m")


def faulty_stage(kind: str, body, outputs=("normals",), prepare=None) -> type:
    """An unregistered ``kind`` stage (``kind=faulty``, a ``scale`` key) whose ``__call__`` is
    ``body(capture, state)`` and ``prepare`` the given function (a classmethod), for the tests
    of ``svflash.testing.check_stage``."""
    from dataclasses import dataclass

    from svflash.stage import Stage

    class Faulty(Stage):
        @dataclass
        class Config:
            scale: float = 1.0

        def __call__(self, capture, state):
            return body(capture, state)

    Faulty.outputs = tuple(outputs)
    Faulty.kind, Faulty.name = kind, "faulty"
    if prepare is not None:
        Faulty.prepare = classmethod(prepare)
    return Faulty
