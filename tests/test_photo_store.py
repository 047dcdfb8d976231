"""Photos kept in a file (svflash.photo_store.PhotoStore, pipeline.max_photo_memory_gb): reads and
indexing agree with the same values in a tensor, the file goes with the last store, and a run
with its photos in files gives the same result as one holding them."""
import gc
import json

import numpy as np
import pytest
import torch

from svflash.io.capture import load_capture
from svflash.photo_store import PhotoStore


def filled_store(tmp_path, rows, dtype=torch.float32):
    store = PhotoStore.create(tmp_path / "rows.bin", len(rows), tuple(rows.shape[1:]), dtype)
    for k, row in enumerate(rows):
        store.write(k, row.numpy())
    return store


def test_reads_and_indexing_match_a_tensor(tmp_path):
    rows = torch.randn(7, 3, 5, 4, generator=torch.Generator().manual_seed(0))
    store = filled_store(tmp_path, rows)
    assert store.shape == rows.shape and store.dim() == 4 and len(store) == 7 and store.is_floating_point()
    for k in range(7):
        assert torch.equal(store[k], rows[k])
    mask = torch.tensor([True, False, True, True, False, False, True])
    for key in (slice(1, 5), slice(None, None, 2), torch.tensor([6, 0, 3]), mask, [2, 2, 5]):
        picked = store[key]
        expected = rows[key] if not isinstance(key, list) else rows[torch.tensor(key)]
        assert picked.shape == expected.shape and torch.equal(picked.dense(), expected)
    assert torch.equal(store[mask][torch.tensor([2, 0])].dense(), rows[mask][torch.tensor([2, 0])])   # views of views
    assert store.to(dtype=torch.float64)[3].dtype == torch.float64
    assert torch.equal(store.to(dtype=torch.float64)[3], rows[3].double())
    assert torch.equal(torch.stack(list(store)), rows)
    with pytest.raises(IndexError):
        store[torch.tensor([True, False])]
    with pytest.raises(ValueError):
        store.write(0, np.zeros((3, 5, 5), np.float32))


def test_the_file_goes_with_the_last_store(tmp_path):
    store = filled_store(tmp_path, torch.ones(3, 2, 2))
    path = store.path
    view = store[1:]
    del store
    gc.collect()
    assert path.is_file() and torch.equal(view[0], torch.ones(2, 2))   # a view still reads it
    del view
    gc.collect()
    assert not path.exists()


def test_a_capture_in_files_equals_the_capture_in_memory(tmp_path):
    from support import REPO

    root = REPO / "tests" / "data" / "bumpy_sphere"
    held = load_capture(root)
    filed = load_capture(root, max_photo_memory_gb=0.0, cache_dir=tmp_path / "cache")
    assert isinstance(filed.photos, PhotoStore) and isinstance(filed.confidence, PhotoStore)
    assert isinstance(held.photos, torch.Tensor)
    assert filed.photos.path.parent.parent == tmp_path / "cache"
    assert filed.names == held.names and filed.photos.shape == held.photos.shape
    for k in range(len(held)):
        assert torch.equal(filed.photos[k], held.photos[k]) and torch.equal(filed.confidence[k], held.confidence[k])
    split = torch.arange(len(held)) % 3 != 0
    ordered = filed.with_split(split).train_first()
    train = ordered.subset(ordered.train)
    assert isinstance(train.photos, PhotoStore) and len(train) == int(split.sum())
    for k, name in enumerate(train.names):
        assert torch.equal(train.photos[k], held.photos[held.names.index(name)])


def test_a_run_with_its_photos_in_files_gives_the_same_result(tmp_path, synthetic_capture):
    from svflash.cli import main

    outputs = {}
    for name, extra in (("memory", []), ("files", ["pipeline.max_photo_memory_gb=0",
                                                   f"pipeline.cache_dir={tmp_path / 'cache'}"])):
        outputs[name] = tmp_path / name
        assert main(["run", f"capture={synthetic_capture}", f"output={outputs[name]}", "pipeline.max_iterations=1",
                     "progress=false", *extra]) == 0
    for result in ("mesh.ply", "basis.json"):
        assert (outputs["memory"] / result).read_bytes() == (outputs["files"] / result).read_bytes(), result
    first = [json.loads((outputs[n] / "metrics.json").read_text())["iterations"][0] for n in ("memory", "files")]
    assert first[0]["test_rmse"] == first[1]["test_rmse"]
    assert list((tmp_path / "cache").iterdir()) == []        # the files went with the run


def test_a_cache_folder_that_cannot_be_made_is_one_line(tmp_path, synthetic_capture, capsys):
    from svflash.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    code = main(["run", f"capture={synthetic_capture}", f"output={tmp_path / 'out'}", "progress=false",
                 "pipeline.max_photo_memory_gb=0", f"pipeline.cache_dir={blocker}"])
    error = capsys.readouterr().err
    assert code == 2 and "Traceback" not in error
    assert f"pipeline.cache_dir={blocker}: is a file; give a folder" in error
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("limit", [float("inf"), 0.0])
def test_a_grey_photo_among_colour_ones_is_named_held_or_in_files(tmp_path, limit):
    """The grey check runs as each photo is read (not over the stored photos again)."""
    import shutil

    from support import REPO

    from svflash.io.capture import plan_capture
    from svflash.io.images import read_image, write_exr

    capture = tmp_path / "capture"
    shutil.copytree(REPO / "tests" / "data" / "bumpy_sphere", capture)
    photo = capture / "images" / "view_004.exr"
    image = read_image(photo)
    write_exr(photo, np.repeat(image.mean(axis=-1, keepdims=True), 3, axis=-1).astype(np.float32))
    plan = plan_capture(capture)
    load_capture(capture, plan=plan, max_photo_memory_gb=limit, cache_dir=tmp_path / "cache")
    grey = [note for note in plan.notes if "grey" in note]
    assert len(grey) == 1 and grey[0].startswith("view_004.exr: grey") and "among 29 colour photos" in grey[0]
