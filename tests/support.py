"""Helpers shared by the tests (not fixtures: those are in conftest.py). Import as
``from support import ...``: a module of its own name, since ``conftest`` is ambiguous once
sub-folders have conftest files too."""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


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
