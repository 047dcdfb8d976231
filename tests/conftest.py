"""Shared fixtures: small synthetic captures written by `svflash synth` (made once per session)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("SVFLASH_GL", "osmesa")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def make_synthetic(directory: Path, **overrides) -> Path:
    from svflash.synth import SynthOptions, make_capture

    options = SynthOptions(out=str(directory), num_photos=10, resolution=96, subdivisions=3, seed=3)
    for key, value in overrides.items():
        setattr(options, key, value)
    make_capture(options, progress=False)
    return directory


@pytest.fixture(scope="session")
def synthetic_capture(tmp_path_factory) -> Path:
    """A 10-photo 96x96 EXR capture of a bumpy sphere with ground truth."""
    return make_synthetic(tmp_path_factory.mktemp("capture") / "bumpy")


@pytest.fixture(scope="session")
def small_scene():
    from svflash.testing import small_scene as make

    return make()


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
