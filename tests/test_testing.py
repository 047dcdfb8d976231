"""The conformance suite passes good stages and catches the faults it promises to catch."""
import pytest
import torch
from support import faulty_stage

from svflash import registry
from svflash.testing import check_stage


@pytest.mark.parametrize("kind, name", [("init", "mesh"), ("observe", "pyrender")])
def test_builtin_stages_conform(small_scene, kind, name):
    report = check_stage(registry.get_stage(kind, name), scene=small_scene)
    assert set(report.values()) == {"passed"}


def stage(body, outputs=("normals",)):
    return faulty_stage("normals", body, outputs)


def test_catches_in_place_modification(small_scene):
    def body(capture, state):
        state.vertices.mul_(1.0 + 1e-3)
        return state
    with pytest.raises(AssertionError, match="inputs_untouched"):
        check_stage(stage(body), scene=small_scene)


def test_a_stage_that_modifies_its_inputs_leaves_the_callers_scene_as_it_was(small_scene):
    # the checks run on copies: a faulty plugin must not change the scene its author passed in
    # (a session fixture, shared with later tests)
    capture, state = small_scene
    before = [state.vertices.clone(), capture.photos.clone(), state.observations.radiance.clone()]

    def body(capture, state):
        state.vertices.mul_(1.0 + 1e-3)
        capture.photos.mul_(2.0)
        state.observations.radiance.zero_()
        return state
    with pytest.raises(AssertionError, match="inputs_untouched"):
        check_stage(stage(body), scene=small_scene)
    assert torch.equal(state.vertices, before[0])
    assert torch.equal(capture.photos, before[1])
    assert torch.equal(state.observations.radiance, before[2])


def test_catches_undeclared_outputs(small_scene):
    def body(capture, state):
        return state.replace(weights=state.weights.flip(1))
    with pytest.raises(AssertionError, match="declared_outputs.*weights"):
        check_stage(stage(body), scene=small_scene)


def test_catches_dtype_changes(small_scene):
    def body(capture, state):
        return state.replace(normals=state.geometric_normals().float())
    with pytest.raises(AssertionError, match="device_and_dtype"):
        check_stage(stage(body), scene=small_scene)


def test_catches_nondeterminism(small_scene):
    def body(capture, state):
        noise = torch.randn(state.vertices.shape, dtype=state.dtype,
                            generator=torch.Generator().manual_seed(torch.seed()))
        return state.replace(normals=state.geometric_normals() + 1e-3 * noise)
    with pytest.raises(AssertionError, match="deterministic"):
        check_stage(stage(body), scene=small_scene)


def test_catches_a_finish_that_changes_more_than_the_vertices(small_scene):
    """A geometry stage's finish may move vertices only; another kind may not have one."""
    geometry = faulty_stage("geometry", lambda capture, state: state.replace(observations=None),
                            outputs=("vertices", "observations"))
    report = check_stage(geometry, scene=small_scene)                       # the default finish passes
    assert report["finish"] == "passed"
    geometry.finish = lambda self, capture, state: state.replace(faces=state.faces.flip(1))
    with pytest.raises(AssertionError, match="finish.*faces"):
        check_stage(geometry, scene=small_scene)
    geometry.finish = lambda self, capture, state: state.replace(vertices=state.vertices * float("nan"))
    with pytest.raises(AssertionError, match="finish.*finite"):
        check_stage(geometry, scene=small_scene)
    normals = stage(lambda capture, state: state.replace(normals=state.geometric_normals()))
    normals.finish = lambda self, capture, state: state
    with pytest.raises(AssertionError, match="must not override finish"):
        check_stage(normals, scene=small_scene)
