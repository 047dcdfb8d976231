"""Checkpoints as data (issue 17, item 4): an NPZ of tensors and a versioned JSON, read without
unpickling; an older svflash's pickle, another format version or damaged files are refused in
one line that names the file and the fix, and nothing in the output changes."""
from __future__ import annotations

import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from support import FINISHED_RUN_OVERRIDES

from svflash.io.checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    LEGACY_FILE,
    RECORD_FILE,
    CheckpointError,
    decode,
    encode,
    read_checkpoint,
    write_checkpoint,
)
from svflash.types import State


def full_state(state: State) -> State:
    """``state`` (with observations) with every other field set too: normals, iteration,
    brdf_model and an info dict nesting what a stage could put there."""
    info = {"count": 7, "flag": True, "none": None, "ratio": 0.1 + 0.2, "nan": float("nan"), "inf": float("inf"),
            "pair": (1, "two"), "nested": {"list": [1.5, {"deep": -float("inf")}], 3: "int key", "$odd": 1},
            "tensor": torch.arange(6, dtype=torch.int32).reshape(2, 3), "half": torch.tensor([1.5, -2.25]).bfloat16(),
            "array": np.linspace(0.0, 1.0, 5), "scalar": np.float32(0.5)}
    return state.replace(normals=state.geometric_normals(), iteration=4, info=info,
                         brdf_model={"fresnel": "schlick", "ior": 1.5, "cutoff_degrees": 60.0})


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and \
        a.contiguous().view(torch.uint8).numpy().tobytes() == b.contiguous().view(torch.uint8).numpy().tobytes()


def assert_same(a, b):
    """Equal values of the same types, tensors and arrays bit for bit (NaN equals NaN)."""
    assert type(a) is type(b), (a, b)
    if isinstance(a, torch.Tensor):
        assert same_bits(a, b)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, float) and a != a:
        assert b != b
    elif hasattr(a, "__dataclass_fields__"):
        for name in a.__dataclass_fields__:
            assert_same(getattr(a, name), getattr(b, name))
    else:
        assert a == b


def test_a_state_with_every_field_comes_back_bit_for_bit(tmp_path, small_scene):
    _, truth = small_scene
    state = full_state(truth)
    best = truth.to(dtype=torch.float32).replace(normals=None, basis=None, weights=None, observations=None)
    metrics = {"iterations": [{"iteration": 1, "test_rmse": 0.25, "hausdorff_max": float("inf")}], "stopped": None}
    write_checkpoint(tmp_path, state, metrics, best)
    again, metrics_again, best_again = read_checkpoint(tmp_path)
    assert again.info["scalar"] == 0.5 and type(again.info["scalar"]) is float  # numpy scalars: numbers
    assert_same(again, state.replace(info={**state.info, "scalar": 0.5}))
    assert again.info["half"].dtype == torch.bfloat16 and again.vertices.dtype == torch.float64
    assert again.faces.dtype == torch.int64 and again.observations.vertex.dtype == torch.int64
    assert best_again.vertices.dtype == torch.float32
    assert best_again.normals is None and best_again.basis is None and best_again.weights is None
    assert best_again.observations is None
    assert_same(best_again, best)
    assert_same(metrics_again, metrics)


def test_the_files_hold_no_pickle(tmp_path, small_scene, monkeypatch):
    _, truth = small_scene
    write_checkpoint(tmp_path, full_state(truth), {"iterations": []}, None)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["iteration_4.npz", RECORD_FILE]
    with np.load(tmp_path / "iteration_4.npz", allow_pickle=False) as arrays:
        assert all(not arrays[key].dtype.hasobject for key in arrays.files)
    with zipfile.ZipFile(tmp_path / "iteration_4.npz") as archive:
        assert all(name.endswith(".npy") for name in archive.namelist())
    text = (tmp_path / RECORD_FILE).read_text()
    record = json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} is not JSON"))
    assert record["format"] == FORMAT and record["version"] == FORMAT_VERSION == 1
    assert record["iteration"] == 4 and record["arrays"] == "iteration_4.npz"
    assert not any(mark in text for mark in ("pickle", "__reduce__", "torch._utils", "\\u0080"))

    def refuse(*args, **kwargs):
        raise AssertionError("a checkpoint was unpickled")
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    assert read_checkpoint(tmp_path)[0].iteration == 4


def test_a_new_checkpoint_replaces_the_arrays_of_the_last(tmp_path, small_scene):
    _, truth = small_scene
    for iteration in (1, 2):
        write_checkpoint(tmp_path, truth.replace(iteration=iteration, observations=None), {}, None)
    (tmp_path / "iteration_9.npz").write_bytes(b"a half-written later checkpoint, never committed")
    write_checkpoint(tmp_path, truth.replace(iteration=3, observations=None), {}, None)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["iteration_3.npz", RECORD_FILE]
    assert read_checkpoint(tmp_path)[0].iteration == 3


def test_no_checkpoint_is_none(tmp_path):
    assert read_checkpoint(tmp_path) is None
    (tmp_path / "iteration_1.npz").write_bytes(b"not committed")  # no latest.json: the write did not finish
    assert read_checkpoint(tmp_path) is None


class Tripwire:
    """Unpickling this creates ``marker``: the proof that a pickle was loaded."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def write_legacy(folder: Path, marker: Path) -> Path:
    """An older svflash's checkpoint: a pickled ``latest.pt`` (this one runs code when loaded)."""
    folder.mkdir(parents=True, exist_ok=True)
    torch.save({"state": Tripwire(marker), "metrics": {}, "best": None}, folder / LEGACY_FILE)
    return folder / LEGACY_FILE


def test_an_older_pickled_checkpoint_is_refused_unread(tmp_path):
    legacy = write_legacy(tmp_path / "checkpoints", tmp_path / "ran")
    with pytest.raises(CheckpointError, match="a checkpoint of an older svflash") as raised:
        read_checkpoint(tmp_path / "checkpoints")
    assert str(raised.value).startswith(f"{legacy}: ")
    assert not (tmp_path / "ran").exists()


def committed(tmp_path: Path, state: State) -> tuple[Path, dict]:
    write_checkpoint(tmp_path, state.replace(observations=None), {"iterations": []}, None)
    return tmp_path / RECORD_FILE, json.loads((tmp_path / RECORD_FILE).read_text())


def refusal(folder: Path) -> str:
    with pytest.raises(CheckpointError) as raised:
        read_checkpoint(folder)
    return str(raised.value)


@pytest.mark.parametrize("version, said", [(2, "format version 2 (a newer svflash made it)"),
                                           (0, "format version 0 (another svflash"),
                                           ("1", "format version '1'"), (None, "format version None")])
def test_another_format_version_is_refused(tmp_path, small_scene, version, said):
    path, record = committed(tmp_path, small_scene[1])
    record["version"] = version
    path.write_text(json.dumps(record))
    message = refusal(tmp_path)
    assert message.startswith(f"{path}: ") and said in message and "reads version 1 only" in message


def test_a_truncated_or_missing_npz_is_refused(tmp_path, small_scene):
    path, record = committed(tmp_path, small_scene[1])
    arrays = tmp_path / record["arrays"]
    arrays.write_bytes(arrays.read_bytes()[:1000])
    message = refusal(tmp_path)
    assert message.startswith(f"{arrays}: ") and "truncated or changed" in message
    arrays.unlink()
    assert refusal(tmp_path).startswith(f"{arrays}: the arrays of the checkpoint latest.json cannot be read")


@pytest.mark.parametrize("damage, said", [
    (lambda record: record.update(format="something-else"), "not an svflash checkpoint"),
    (lambda record: record.update(arrays="../../elsewhere.npz"), "names no arrays file"),
    (lambda record: record["state"]["fields"]["vertices"].update(shape=[1, 3]), "has shape"),
    (lambda record: record["state"]["fields"]["vertices"].update(dtype="float32"), "the record says float32"),
    (lambda record: record["state"]["fields"]["vertices"].update({"$tensor": "t99"}), "'t99' is missing"),
    (lambda record: record["state"]["fields"].update(renamed=1), "State has no field renamed"),
    (lambda record: record["state"]["fields"].pop("vertices"), "malformed $dataclass"),
    (lambda record: record["state"]["fields"].update(iteration={"$eval": "1"}), "unknown tag $eval"),
    (lambda record: record.update(state=[]), "no state and metrics"),
])
def test_a_damaged_record_is_refused(tmp_path, small_scene, damage, said):
    path, record = committed(tmp_path, small_scene[1])
    damage(record)
    path.write_text(json.dumps(record))
    message = refusal(tmp_path)
    assert message.startswith(f"{path}: ") and said in message, message


def test_a_pickled_array_is_refused_unread(tmp_path, small_scene):
    """Even an NPZ whose SHA-256 matches its record is read with ``allow_pickle=False``."""
    import hashlib
    import io

    path, record = committed(tmp_path, small_scene[1])
    buffer = io.BytesIO()
    np.savez(buffer, t0=np.array([Tripwire(tmp_path / "ran")], dtype=object))
    (tmp_path / record["arrays"]).write_bytes(buffer.getvalue())
    record["sha256"] = hashlib.sha256(buffer.getvalue()).hexdigest()
    path.write_text(json.dumps(record))
    assert "the checkpoint is damaged" in refusal(tmp_path)
    assert not (tmp_path / "ran").exists()


def test_encode_keeps_odd_keys_and_values_as_data():
    arrays: dict = {}
    value = {"$tensor": "not a tag", 1: [None, ()], "text": "x"}
    encoded = encode(value, arrays)
    assert json.loads(json.dumps(encoded, allow_nan=False)) == encoded and arrays == {}
    assert decode(encoded, arrays) == value
    assert encode(object, arrays) == repr(object)  # not data: kept as its text (info is for logs)


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("how", ["interrupted", "more iterations"])
def test_a_run_over_an_older_checkpoint_stops_in_one_line_and_keeps_the_output(
        how, tmp_path, synthetic_capture, finished_run, capsys):
    """An older svflash's unfinished run (its pickle, no metrics.json) or its finished run
    resumed with more iterations: exit 2, one line naming latest.pt and the fix, no file
    changed, nothing unpickled, no fresh start over it."""
    from svflash.cli import main

    out = shutil.copytree(finished_run, tmp_path / "out")
    shutil.rmtree(out / "checkpoints")
    write_legacy(out / "checkpoints", tmp_path / "ran")
    overrides = list(FINISHED_RUN_OVERRIDES)
    if how == "interrupted":
        (out / "metrics.json").unlink()
    else:
        overrides = [o for o in overrides if not o.startswith("pipeline.max_iterations=")] + \
            ["pipeline.max_iterations=2"]
    before = snapshot(out)
    status = main(["run", f"capture={synthetic_capture}", f"output={out}", *overrides])
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert status == 2 and "Traceback" not in captured.err, captured.err[-2000:]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"svflash: error: {out / 'checkpoints' / LEGACY_FILE}: a checkpoint of an older svflash")
    assert "resume is not possible" in lines[0] and "pipeline.resume=false" in lines[0]
    assert snapshot(out) == before and not (out / ".previous_run").exists()
    assert not (tmp_path / "ran").exists()
