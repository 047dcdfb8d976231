"""Shared fixtures: small synthetic captures written by `svflash synth` (made once per session)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("SVFLASH_GL", "osmesa")

from support import FINISHED_RUN_OVERRIDES, REPO, SHARED_DATA, make_synthetic, register_plugin_distribution  # noqa: F401


@pytest.fixture(scope="session")
def synthetic_capture(tmp_path_factory) -> Path:
    """A 10-photo 96x96 EXR capture of a bumpy sphere with ground truth."""
    return make_synthetic(tmp_path_factory.mktemp("capture") / "bumpy")


@pytest.fixture(scope="session")
def small_scene():
    from svflash.testing import small_scene as make

    return make()


@pytest.fixture(scope="session")
def finished_run(synthetic_capture, tmp_path_factory):
    """A finished tiny `svflash run` (2 bases, one iteration) of ``synthetic_capture``."""
    from svflash.api import run

    output = tmp_path_factory.mktemp("report") / "run"
    run(synthetic_capture, output, FINISHED_RUN_OVERRIDES)
    return output
