"""A finished tiny `svflash run` (2 bases, one iteration) on the session's synthetic capture."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def finished_run(synthetic_capture, tmp_path_factory):
    from svflash.api import run

    output = tmp_path_factory.mktemp("report") / "run"
    run(synthetic_capture, output, ["brdf.num_basis=2", "pipeline.max_iterations=1", "progress=false"])
    return output
