"""The stage contracts (svflash.contracts): every built-in stage keeps its kind's, check_stage
catches a stage breaking each rule (with a real exception, also under ``python -O``), cleans up
after itself, and the README's table is the data's."""
import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from support import faulty_stage

from svflash import registry
from svflash.contracts import BRDF_MODEL_OPTIONAL, BRDF_MODEL_REQUIRED, CONTRACTS, contract_table
from svflash.stage import STATE_FIELDS
from svflash.testing import StageContractError, check_stage
from svflash.types import State

REPO = Path(__file__).resolve().parents[1]
MODEL = {"fresnel": "constant", "ior": 1.5, "cutoff_degrees": 60.0}
# smaller configs for the slow built-ins (the checks run each stage 7 times)
QUICK = {("init", "visual_hull"): {"resolution": 32, "target_vertices": 1500},
         ("init", "colmap"): {"resolution": 32, "target_vertices": 1500},
         ("init", "mvs"): {"resolution": 32, "target_vertices": 1500},
         ("init", "auto"): {"resolution": 32, "target_vertices": 1500},
         ("brdf", "basis"): {"num_basis": 2}, ("brdf", "free_diffuse"): {"num_basis": 2}}
BUILT_IN = [info for info in registry.list_stages() if info.distribution == "svflash"]


@pytest.mark.parametrize("info", BUILT_IN, ids=[f"{info.kind}/{info.name}" for info in BUILT_IN])
def test_every_built_in_stage_keeps_its_contract(small_scene, info):
    config = info.cls.Config(**QUICK.get((info.kind, info.name), {}))
    report = check_stage(info.cls, config=config, scene=small_scene)
    assert set(report.values()) == {"passed"}, report


def faulty(kind, body, outputs=None, prepare=None):
    """An unregistered ``kind`` stage whose ``__call__`` is ``body(capture, state)``, declaring
    every State field in ``outputs`` unless told otherwise (so only the contract check fails)."""
    return faulty_stage(kind, body, STATE_FIELDS if outputs is None else outputs, prepare)


def mesh_of(capture, truth):
    return State(vertices=truth.vertices.to(capture.dtype), faces=truth.faces)


def infinite_vertex(state):
    vertices = state.vertices.clone()
    vertices[3, 0] = float("inf")  # (a NaN would fail the determinism check first: NaN != NaN)
    return state.replace(vertices=vertices, observations=None)


def negative_weight(state):
    weights = state.weights.clone()
    weights[5] = 0.0
    weights[5, :2] = torch.tensor([1.5, -0.5], dtype=weights.dtype)  # still sums to 1
    return state.replace(weights=weights)


def unsorted(state):
    obs = state.observations
    return state.replace(observations=obs.select(torch.arange(len(obs) - 1, -1, -1)))


def normals(state, scale=1.0):
    return state.replace(normals=scale * state.geometric_normals())


BROKEN = {
    # rule: (kind, body(capture, state, truth), the field named, words of the message)
    "produces": ("normals", lambda c, s, t: s.replace(normals=None), "normals", "is None"),
    "vertices finite": ("geometry", lambda c, s, t: infinite_vertex(s), "vertices", "NaN or infinite"),
    "faces present": ("init", lambda c, s, t: State(vertices=t.vertices.to(c.dtype),
                                                     faces=torch.zeros(0, 3, dtype=torch.long)), "faces", "empty"),
    "normals unit": ("normals", lambda c, s, t: normals(s, 2.0), "normals", "unit"),
    "basis non-negative": ("brdf", lambda c, s, t: s.replace(basis=s.basis - 1.0, brdf_model=MODEL), "basis",
                           "non-negative"),
    "weights on the simplex": ("weights", lambda c, s, t: s.replace(weights=0.5 * s.weights), "weights", "simplex"),
    "weights non-negative": ("weights", lambda c, s, t: negative_weight(s), "weights", "non-negative; row 5"),
    "basis with weights": ("geometry", lambda c, s, t: s.replace(weights=None, observations=None), "basis",
                           "State.weights is not"),
    "brdf_model keys": ("brdf", lambda c, s, t: s.replace(brdf_model={**MODEL, "roughness": 0.1}), "brdf_model",
                        "roughness"),
    "brdf_model complete": ("brdf", lambda c, s, t: s.replace(brdf_model={"fresnel": "constant"}), "brdf_model",
                            "lacks ior, cutoff_degrees"),
    "brdf_model fresnel": ("brdf", lambda c, s, t: s.replace(brdf_model={**MODEL, "fresnel": "exact"}), "brdf_model",
                           "fresnel='exact'"),
    "observations sorted": ("observe", lambda c, s, t: unsorted(s), "observations", "sorted"),
    "observations photos": ("observe", lambda c, s, t: s.replace(observations=dataclasses.replace(
        s.observations, num_photos=len(c) + 1)), "observations", "photos"),
    "init iteration": ("init", lambda c, s, t: mesh_of(c, t).replace(iteration=1), "iteration", "0"),
    "geometry drops observations": ("geometry", lambda c, s, t: s.replace(vertices=s.vertices * 1.01), "observations",
                                    "old mesh"),
}


@pytest.mark.parametrize("rule", list(BROKEN))
def test_check_stage_catches_a_stage_breaking(small_scene, rule):
    kind, body, field, words = BROKEN[rule]
    truth = small_scene[1]
    stage = faulty(kind, lambda capture, state: body(capture, state, truth))
    with pytest.raises(StageContractError) as caught:
        check_stage(stage, scene=small_scene)
    error = caught.value
    assert (error.stage, error.check, error.field) == ("Faulty (%s=faulty)" % kind, "contract", field)
    message = str(error)
    assert message.startswith(f"Faulty ({kind}=faulty) failed check 'contract': State.{field} ") and words in message


def test_outputs_must_name_what_the_kind_sets(small_scene):
    stage = faulty("brdf", lambda capture, state: state.replace(brdf_model=MODEL), outputs=("basis", "weights"))
    with pytest.raises(StageContractError, match="interface.*outputs must name brdf_model"):
        check_stage(stage, scene=small_scene)
    geometry = faulty("geometry", lambda capture, state: state.replace(observations=None), outputs=("vertices",))
    with pytest.raises(StageContractError, match="outputs must name observations"):
        check_stage(geometry, scene=small_scene)


def test_prepare_is_called_as_the_pipeline_calls_it(small_scene):
    truth = small_scene[1]
    calls = []

    def recording(cls, capture_dir, output_dir, cfg=None, progress=True):
        calls.append((Path(capture_dir), Path(output_dir), cfg, progress))
        return capture_dir

    stage = faulty("init", lambda capture, state: mesh_of(capture, truth), prepare=recording)
    assert check_stage(stage, scene=small_scene)["prepare"] == "passed"
    (capture_dir, output_dir, cfg, progress), = calls
    assert capture_dir == Path(small_scene[0].source) and cfg == stage.Config() and progress is False
    assert not output_dir.exists()  # a temporary output folder, removed

    def writes_into_capture(cls, capture_dir, output_dir, cfg=None, progress=True):
        (Path(capture_dir) / "sfm_scratch.txt").write_text("x")
        return capture_dir

    stage = faulty("init", lambda capture, state: mesh_of(capture, truth), prepare=writes_into_capture)
    try:
        with pytest.raises(StageContractError, match="prepare.*changed files in the capture directory"):
            check_stage(stage, scene=small_scene)
    finally:
        (Path(small_scene[0].source) / "sfm_scratch.txt").unlink(missing_ok=True)
    stage = faulty("init", lambda capture, state: mesh_of(capture, truth),
                   prepare=lambda cls, capture_dir, *rest, **kw: None)
    with pytest.raises(StageContractError, match="prepare.. must return the capture directory to load, got None"):
        check_stage(stage, scene=small_scene)
    stage = faulty("normals", lambda capture, state: normals(state), prepare=recording)
    with pytest.raises(StageContractError, match="a normals stage must not override prepare"):
        check_stage(stage, scene=small_scene)


def test_python_and_numpy_generators_are_seeded(small_scene):
    import random

    def noisy(capture, state):
        noise = torch.as_tensor(np.random.standard_normal(state.vertices.shape) + random.random(), dtype=state.dtype)
        return normals(state.replace(vertices=state.vertices + 1e-9 * noise))

    stage = faulty("normals", noisy, outputs=("normals", "vertices"))
    assert set(check_stage(stage, scene=small_scene).values()) == {"passed"}


def test_timings_in_info_are_not_compared(small_scene):
    import time

    stage = faulty("normals", lambda capture, state: normals(state).replace(info={"fit_seconds": time.perf_counter()}))
    assert set(check_stage(stage, scene=small_scene).values()) == {"passed"}


def test_check_stage_leaves_no_temporary_folder(tmp_path, monkeypatch):
    import tempfile

    from svflash_plugins.init_mesh import MeshInit

    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    assert set(check_stage(MeshInit).values()) == {"passed"}  # its own scene, prepare()'s output folder
    assert list(folder.iterdir()) == []


def test_unknown_checks_to_skip_are_refused():
    with pytest.raises(ValueError, match="skip=.'contracts'.: no such check"):
        check_stage(faulty("normals", lambda capture, state: normals(state)), skip=("contracts",))


def test_the_contract_is_enforced_under_python_O(tmp_path, small_scene):
    # the scene is rendered here: under -O pyrender's OSMesa platform cannot make its context current
    # (pyrender/platforms/osmesa.py calls OSMesaMakeCurrent inside an assert)
    torch.save(small_scene, tmp_path / "scene.pt")
    script = textwrap.dedent("""
        from dataclasses import dataclass
        import torch
        from svflash.stage import Stage
        from svflash.testing import StageContractError, check_stage

        class Halved(Stage):
            @dataclass
            class Config:
                scale: float = 0.5
            outputs = ("weights",)
            def __call__(self, capture, state):
                return state.replace(weights=self.cfg.scale * state.weights)

        Halved.kind, Halved.name = "weights", "halved"
        assert False, "asserts must be off"
        try:
            check_stage(Halved, scene=torch.load("scene.pt", weights_only=False))
        except StageContractError as error:
            print("caught:", error)
        else:
            print("not caught")
    """)
    done = subprocess.run([sys.executable, "-O", "-c", script], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path, env={**os.environ, "TMPDIR": str(tmp_path)})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "caught: Halved (weights=halved) failed check 'contract': State.weights rows must lie on the simplex" \
        in done.stdout, done.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.pt"]  # nothing left in the temporary folder


def test_brdf_model_keys_are_brdf_model_fields():
    from svflash.brdf import BrdfModel

    fields = {f.name for f in dataclasses.fields(BrdfModel)} - {"num_bins"}
    assert set(BRDF_MODEL_REQUIRED) | set(BRDF_MODEL_OPTIONAL) == fields


def test_every_kind_has_a_contract():
    assert tuple(CONTRACTS) == registry.KINDS


def test_the_readme_table_is_the_contract_data():
    readme = (REPO / "README.md").read_text()
    assert contract_table() in readme, "README.md's Stage contracts table differs from svflash.contracts." \
        "contract_table(); paste its output into the README"
