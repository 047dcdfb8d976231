"""svflash.brdf.BrdfModel, the one type of the BRDF model's options, and the files that must not change."""
import dataclasses
import hashlib
import json
import math

import pytest
import torch

from svflash import registry
from svflash.brdf import BrdfModel, BrdfModelError
from svflash.brdf.options import KEYS, model_problem
from svflash.io.checkpoint import RECORD_FILE, pack, read_checkpoint
from svflash.io.result import load_result, save_mesh, save_result
from svflash.types import State

# What svflash wrote before BrdfModel (commit 60abf55), for a 2-basis, 3-bin state of brdf=basis and
# of brdf=free_diffuse (schlick, cut-off 45 degrees, one diffuse basis, a fitted retro): the
# State.brdf_model records, basis.json and the checkpoint's record without its sha256.
OLD_RECORDS = {
    "basis": {"cutoff_degrees": 60.0, "fresnel": "constant", "ior": 1.5},
    "free_diffuse": {"cutoff_degrees": 45.0, "fresnel": "schlick", "ior": 1.7, "diffuse_bases": 1,
                     "retro": [0.25, -0.5]},
}
OLD_TABLES = ('"basis":[{"diffuse":[0.5,0.25,0.5],"specular":[[2.0,1.0,0.25],[1.0,0.5,0.125],[2.0,1.0,0.25]]},'
              '{"diffuse":[0.0,0.0,0.0],"specular":[[8.0,2.0,0.5],[4.0,1.0,0.25],[8.0,2.0,0.5]]}]')
OLD_HEADER = ('{"format":"svflash-basis","version":1,"num_basis":2,"num_bins":3,"channels":["r","g","b"],'
              '"node_angles_deg":[0.0,22.5,90.0],"ndf_mapping":"theta_h(j) = (j / (M - 1))^2 * 90 deg, linear '
              'interpolation in j",')
OLD_BASIS_JSON = {
    "basis": OLD_HEADER + '"cutoff_deg":60.0,"fresnel":"constant","ior":1.5,' + OLD_TABLES + "}",
    "free_diffuse": OLD_HEADER + '"cutoff_deg":45.0,"fresnel":"schlick","ior":1.7,' + OLD_TABLES +
    ',"diffuse_bases":1,"retro":[0.25,-0.5]}',
}
OLD_CHECKPOINT = ('{"format":"svflash-checkpoint","version":1,"arrays":"iteration_2.npz","iteration":2,"state":'
                  '{"$dataclass":"State","fields":{"vertices":{"$tensor":"t0","dtype":"float64","shape":[4,3]},'
                  '"faces":{"$tensor":"t1","dtype":"int64","shape":[4,3]},"basis":{"$tensor":"t2","dtype":'
                  '"float64","shape":[2,3,4]},"weights":{"$tensor":"t3","dtype":"float64","shape":[4,2]},'
                  '"iteration":2,"brdf_model":MODEL,"info":{}}},"best":null,"metrics":{"iterations":[]}}')


def old_text(name: str) -> str:
    """The basis.json text the old save_result wrote (json.dumps(document, indent=1))."""
    return json.dumps(json.loads(OLD_BASIS_JSON[name]), indent=1)


def tetrahedron(brdf_model: dict) -> State:
    basis = torch.tensor([[[0.5, 2.0, 1.0, 0.25]] * 3, [[0.0, 8.0, 2.0, 0.5]] * 3], dtype=torch.float64)
    basis[:, 1] *= 0.5
    return State(vertices=torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64),
                 faces=torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), basis=basis,
                 weights=torch.tensor([[0.75, 0.25], [0.5, 0.5], [1, 0], [0, 1]], dtype=torch.float64),
                 iteration=2, brdf_model=brdf_model)


EXPECTED = {"basis": BrdfModel(num_bins=3),
            "free_diffuse": BrdfModel(num_bins=3, cutoff_degrees=45.0, fresnel="schlick", ior=1.7, diffuse_bases=1,
                                      retro=(0.25, -0.5))}


def test_the_defaults_are_the_papers_model():
    model = BrdfModel()
    assert (model.num_bins, model.cutoff_degrees, model.fresnel, model.ior, model.diffuse_bases, model.retro) == \
        (90, 60.0, "constant", 1.5, 0, (0.0, 0.0))
    assert model.cutoff == math.radians(60.0)
    assert model.brdf_kwargs() == {"cutoff": math.radians(60.0), "fresnel": "constant", "ior": 1.5,
                                   "retro": (0.0, 0.0)}
    assert BrdfModel.from_dict({}) == model and model.as_dict() == OLD_RECORDS["basis"]
    assert {f.name for f in dataclasses.fields(BrdfModel)} == set(KEYS) | {"num_bins"}


def test_the_built_in_stages_record_what_they_did():
    """The brdf stages' State.brdf_model, key order and types included (the checkpoints' JSON)."""
    basis = registry.get_stage("brdf", "basis")({})
    assert list(basis.model().as_dict().items()) == list(OLD_RECORDS["basis"].items())
    free = registry.get_stage("brdf", "free_diffuse")({"cutoff_degrees": 45.0, "fresnel": "schlick", "ior": 1.7})
    record = free.model((0.25, -0.5), 1).as_dict()
    assert list(record.items()) == list(OLD_RECORDS["free_diffuse"].items()) and isinstance(record["retro"], list)
    assert free.model().diffuse_bases == 3 and free.model().retro == (0.0, 0.0)


@pytest.mark.parametrize("name", sorted(OLD_RECORDS))
def test_a_record_round_trips(name):
    record = OLD_RECORDS[name]
    model = BrdfModel.from_dict(record, num_bins=3)
    assert model == EXPECTED[name] == BrdfModel.of(tetrahedron(record))
    assert list(model.as_dict().items()) == list(record.items())
    assert model.as_dict(["ior", "fresnel"]) == {"fresnel": record["fresnel"], "ior": record["ior"]}


@pytest.mark.parametrize("model, words", [
    ({"fresnel": "constant", "roughness": 0.1}, r"has unknown keys \['roughness'\]; allowed: fresnel, ior, cutoff"),
    ({"fresnel": "exact"}, "fresnel='exact'; use one of constant, schlick"),
    ({"ior": "1.5"}, "ior='1.5' must be a finite number"),
    ({"cutoff_degrees": math.nan}, "cutoff_degrees=nan must be a finite number"),
    ({"diffuse_bases": True}, "diffuse_bases=True must be an int"),
    ({"retro": [0.1]}, r"retro=\[0.1\] must be two numbers"),
])
def test_a_bad_record_is_refused_with_the_contracts_words(model, words):
    with pytest.raises(BrdfModelError, match="brdf_model " + words):
        BrdfModel.from_dict(model)
    assert isinstance(BrdfModelError("x"), ValueError)
    with pytest.raises(BrdfModelError, match="BrdfModel: "):
        BrdfModel(retro=(0.1, 0.2, 0.3))
    assert model_problem({"diffuse_bases": 2}, bases=2).startswith("diffuse_bases=2 must be an int from 0")
    assert model_problem(OLD_RECORDS["free_diffuse"], bases=2) is None


@pytest.mark.parametrize("name", sorted(OLD_RECORDS))
def test_an_old_result_loads_and_is_written_back_the_same(name, tmp_path):
    old = tmp_path / "old"
    state = tetrahedron({})
    save_mesh(old / "mesh.ply", state.vertices, state.faces, state.normals, state.weights)
    (old / "basis.json").write_text(old_text(name))
    loaded, options = load_result(old, dtype=torch.float64)
    assert options is loaded.brdf_model and BrdfModel.of(loaded) == EXPECTED[name]
    save_result(tmp_path / "again", loaded)
    assert (tmp_path / "again" / "basis.json").read_text() == old_text(name)
    save_result(tmp_path / "fitted", tetrahedron(OLD_RECORDS[name]))   # what the stage's record writes
    assert (tmp_path / "fitted" / "basis.json").read_text() == old_text(name)


@pytest.mark.parametrize("name", sorted(OLD_RECORDS))
def test_an_old_checkpoint_loads_and_is_written_the_same(name, tmp_path):
    expected = OLD_CHECKPOINT.replace("MODEL", json.dumps(OLD_RECORDS[name], separators=(",", ":")))
    record, data = pack(tetrahedron(OLD_RECORDS[name]), {"iterations": []}, None, "iteration_2.npz")
    assert record.pop("sha256") == hashlib.sha256(data).hexdigest()
    assert json.dumps(record, separators=(",", ":")) == expected
    old = {**json.loads(expected), "sha256": hashlib.sha256(data).hexdigest()}
    (tmp_path / "iteration_2.npz").write_bytes(data)
    (tmp_path / RECORD_FILE).write_text(json.dumps(old, indent=1))
    state, metrics, best = read_checkpoint(tmp_path)
    assert list(state.brdf_model.items()) == list(OLD_RECORDS[name].items()) and best is None
    assert BrdfModel.of(state) == EXPECTED[name]
