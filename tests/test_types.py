import dataclasses

import pytest
import torch

from svflash.types import Cameras, Capture, Flash, Observations, ShapeError, State


def make_cameras(count=2, width=8, height=6):
    intrinsics = torch.eye(3).expand(count, 3, 3).clone()
    return Cameras(intrinsics, torch.eye(4).expand(count, 4, 4).clone(), width, height)


def make_capture(count=2, width=8, height=6):
    return Capture(names=[f"v{k}.exr" for k in range(count)], photos=torch.zeros(count, 3, height, width),
                   masks=torch.ones(count, height, width, dtype=torch.bool), cameras=make_cameras(count, width, height),
                   flash=Flash(torch.zeros(count, 3), torch.ones(count, 3)), train=torch.ones(count, dtype=torch.bool))


def test_capture_checks_consistent_sizes():
    capture = make_capture()
    assert len(capture) == 2
    with pytest.raises(ShapeError, match="Capture"):
        dataclasses.replace(capture, photos=torch.zeros(3, 3, 6, 8))
    with pytest.raises(ShapeError, match="W"):
        dataclasses.replace(capture, masks=torch.ones(2, 6, 9, dtype=torch.bool))
    with pytest.raises(ShapeError, match="bool"):
        dataclasses.replace(capture, masks=torch.ones(2, 6, 8))
    with pytest.raises(ShapeError, match="unique"):
        dataclasses.replace(capture, names=["a", "a"])


def test_capture_is_frozen_and_subsets():
    capture = make_capture(4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        capture.photos = None
    sub = capture.subset(torch.tensor([True, False, True, False]))
    assert sub.names == ("v0.exr", "v2.exr") and sub.photos.shape[0] == 2 and len(sub.cameras) == 2


def test_state_checks_shapes_and_indices():
    vertices = torch.rand(4, 3)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    state = State(vertices, faces, weights=torch.full((4, 2), 0.5), basis=torch.rand(2, 3, 91))
    with pytest.raises(ShapeError, match="weights"):
        state.replace(weights=torch.rand(5, 2))
    with pytest.raises(ShapeError, match="B"):
        state.replace(basis=torch.rand(3, 3, 91))
    with pytest.raises(ShapeError, match="faces index"):
        State(vertices, torch.tensor([[0, 1, 7]]))
    with pytest.raises(ShapeError, match="floating"):
        State(vertices.long(), faces)


def test_to_changes_dtype_of_floats_only():
    state = State(torch.rand(3, 3), torch.tensor([[0, 1, 2]]))
    double = state.to(dtype=torch.float64)
    assert double.vertices.dtype == torch.float64 and double.faces.dtype == torch.long
    capture = make_capture().to(dtype=torch.float64)
    assert capture.photos.dtype == torch.float64 and capture.masks.dtype == torch.bool
    assert capture.cameras.intrinsics.dtype == torch.float64


def test_observations_offsets_and_selection():
    n = 5
    obs = Observations(vertex=torch.tensor([0, 0, 1, 3, 3]), photo=torch.tensor([0, 1, 1, 0, 1]),
                       pixel=torch.zeros(n, 2), radiance=torch.zeros(n, 3), light=torch.zeros(n, 3),
                       view=torch.zeros(n, 3), light_distance=torch.ones(n), irradiance=torch.ones(n, 3),
                       cos_light=torch.ones(n), cos_view=torch.ones(n), confidence=torch.ones(n),
                       num_vertices=4, num_photos=2)
    assert obs.counts_per_vertex().tolist() == [2, 1, 0, 2]
    assert obs.offsets().tolist() == [0, 2, 3, 3, 5]
    assert obs.in_photos(torch.tensor([False, True])).vertex.tolist() == [0, 1, 3]
    with pytest.raises(ShapeError, match="N"):
        dataclasses.replace(obs, cos_view=torch.ones(4))


def test_camera_centres():
    cameras = make_cameras(1)
    pose = torch.eye(4)
    pose[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    cameras = dataclasses.replace(cameras, world_to_camera=pose[None])
    assert torch.allclose(cameras.centres, torch.tensor([[-1.0, -2.0, -3.0]]))


def test_permute_rows_in_place_matches_indexing():
    import random

    from svflash.types import permute_rows_in_place

    generator = random.Random(3)
    for count in (1, 2, 3, 8, 25):
        for _ in range(10):
            order = list(range(count))
            generator.shuffle(order)
            rows = torch.randn(count, 2, 3)
            expected = rows[torch.tensor(order)].clone()
            storage = rows.data_ptr()
            assert torch.equal(permute_rows_in_place(rows, order), expected)
            assert rows.data_ptr() == storage          # in place


def test_train_first_puts_training_photos_first_and_their_subset_is_a_view():
    from svflash.testing import small_scene

    capture, _ = small_scene(num_photos=6, resolution=16)
    train = torch.tensor([False, True, True, False, True, True])
    before = capture.with_split(train)
    confidences = before.confidence if before.confidence is not None else [None] * len(before)
    copy = {name: (before.photos[k].clone(), None if confidences[k] is None else confidences[k].clone(),
                   before.masks[k].clone(), before.cameras.world_to_camera[k].clone(),
                   before.flash.intensity[k].clone())
            for k, name in enumerate(before.names)}
    ordered = before.train_first()
    assert ordered.names == tuple(before.names[i] for i in (1, 2, 4, 5, 0, 3))
    assert ordered.train.tolist() == [True] * 4 + [False] * 2
    for k, name in enumerate(ordered.names):   # every photo keeps its own pixels, mask, camera and flash
        photo, confidence, mask, pose, intensity = copy[name]
        assert torch.equal(ordered.photos[k], photo) and torch.equal(ordered.masks[k], mask)
        assert torch.equal(ordered.cameras.world_to_camera[k], pose)
        assert torch.equal(ordered.flash.intensity[k], intensity)
        if confidence is not None:
            assert torch.equal(ordered.confidence[k], confidence)
    train_only = ordered.subset(ordered.train)
    assert train_only.photos.data_ptr() == ordered.photos.data_ptr()           # a view: no copy of the photos
    assert train_only.names == ordered.names[:4] and torch.equal(train_only.photos, ordered.photos[:4])
    scattered = ordered.subset(torch.tensor([0, 2]))
    assert torch.equal(scattered.photos, ordered.photos[[0, 2]])              # other subsets are still right
