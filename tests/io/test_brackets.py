"""Exposure brackets: grouping by timestamp and name sequence, the camera response recovered
from the real Canon bracket (EXIF 1/8, 1, 8 s), merging, and 8-bit captures."""
from __future__ import annotations

import shutil
from datetime import datetime, timedelta

import numpy as np
import pytest
from support import SHARED_DATA

from svflash.io.capture import load_capture, plan_capture
from svflash.io.colmap import read_model, write_model
from svflash.io.exif import read_tags
from svflash.io.images import read_raster
from svflash.io.radiometry import (
    apply_response,
    group_brackets,
    merge_exposures,
    name_sequence,
    recover_response,
    srgb_response,
)

BRACKET = [SHARED_DATA / "hdr_brackets" / f"IMG_260{i}.jpg" for i in range(3)]


@pytest.fixture(scope="module")
def bracket():
    codes = np.stack([read_raster(f)[0] for f in BRACKET])
    times = np.array([read_tags(f).exposure_time for f in BRACKET])
    return codes, times, recover_response(codes, times)


def test_exif_exposures_of_the_real_bracket():
    tags = [read_tags(f) for f in BRACKET]
    assert [t.exposure_time for t in tags] == pytest.approx([1 / 8, 1, 8])
    assert all(t.iso == 100 and t.f_number == 8 for t in tags)
    assert tags[0].timestamp == datetime(2015, 9, 19, 3, 39, 20)


def test_recovered_response_is_monotone_and_spans_the_range(bracket):
    _, _, response = bracket
    assert response.shape == (256, 3)
    assert (np.diff(response, axis=0) >= 0).all()
    assert (response[250] > 20 * response[20]).all()  # a real dynamic range, not a flat curve
    assert np.allclose(response[128], srgb_response()[128])  # the documented scale


def _reexposure_errors(codes, times, response):
    linear = np.stack([apply_response(c, response) for c in codes])
    radiance, confidence = merge_exposures(linear, times, float(response.max()) * (1 + 1e-6), float(response[5].max()),
                                           saturated=codes.max(-1) >= 250)
    errors = []
    for e in range(len(times)):
        usable = ((codes[e] >= 10) & (codes[e] <= 245)).all(-1)
        errors.append(np.median(np.abs(radiance * times[e] - linear[e])[usable] / linear[e][usable]))
    return np.array(errors), radiance, confidence


def test_merged_radiance_reexposed_matches_each_photo(bracket):
    codes, times, response = bracket
    errors, radiance, confidence = _reexposure_errors(codes, times, response)
    assert (errors < 0.03).all(), errors
    assert confidence.mean() > 0.9 and radiance.shape == codes.shape[1:]
    # the inverse sRGB curve is not this camera's: its radiance ratios are far less consistent
    srgb_errors, _, _ = _reexposure_errors(codes, times, srgb_response())
    assert (srgb_errors[:2] > 5 * errors[:2]).all(), (errors, srgb_errors)


def test_merge_agrees_with_opencv_merge_debevec(bracket):
    import cv2

    codes, times, response = bracket
    _, radiance, confidence = _reexposure_errors(codes, times, response)
    reference = cv2.createMergeDebevec().process([np.ascontiguousarray(c[..., ::-1]) for c in codes],
                                                 times.astype(np.float32),
                                                 np.ascontiguousarray(response[:, None, ::-1], dtype=np.float32))
    reference = reference[..., ::-1]
    valid = (confidence > 0)[..., None] & (reference > 0)
    assert np.median(np.abs(radiance - reference)[valid] / reference[valid]) < 0.02


def test_merge_ignores_saturated_and_near_black_samples():
    truth = np.array([[0.001, 0.05, 0.4]])[..., None].repeat(3, -1)  # (1, 3, 3): dark, mid, bright pixels
    exposures = np.array([0.25, 1.0, 4.0])
    images = np.clip(truth[None] * exposures[:, None, None, None], 0, 1)  # 4x clips the bright pixel
    radiance, confidence = merge_exposures(images, exposures, saturation=0.99, black=0.002)
    assert np.allclose(radiance, truth, rtol=1e-6) and (confidence == 1).all()
    saturated = np.zeros(images.shape[:3], bool)
    saturated[1, 0, 1] = True
    images[1, 0, 1] = 0.9  # a wrong value flagged as clipped must not be used
    radiance, _ = merge_exposures(images, exposures, 0.99, 0.002, saturated=saturated)
    assert np.allclose(radiance[0, 1], truth[0, 1], rtol=1e-6)


def test_grouping_by_timestamp_and_name_sequence():
    start = datetime(2020, 1, 1, 12, 0, 0)
    names = ["IMG_0010.jpg", "IMG_0011.jpg", "IMG_0012.jpg", "IMG_0013.jpg", "IMG_0014.jpg", "IMG_0016.jpg",
             "IMG_0017.jpg"]
    stamps = [start, start, start + timedelta(seconds=1), start + timedelta(seconds=30), start + timedelta(seconds=30),
              start + timedelta(seconds=31), start + timedelta(seconds=31)]
    times = [0.01, 0.1, 1.0, 0.01, 0.1, 0.01, 0.1]
    groups = group_brackets(names, stamps, times, times)
    # 10-12 one bracket; 13-14 (after a 30 s pause); 16 breaks the frame sequence; 16-17 one more
    assert groups == [names[:3], names[3:5], names[5:7]]
    repeated = group_brackets(names[:3], stamps[:3], [0.01, 0.01, 0.1], [0.01, 0.01, 0.1])
    assert repeated == [names[:1], names[1:3]]  # a repeated exposure starts a new pose
    assert group_brackets(names[:2], [None, None], times[:2], times[:2]) == [names[:1], names[1:2]]
    assert name_sequence("IMG_2601.jpg") == ("IMG_", 2601) and name_sequence("a.png") == ("a", None)


def test_real_bracket_groups_by_timestamp():
    tags = [read_tags(f) for f in BRACKET]
    names = [f.name for f in BRACKET]
    groups = group_brackets(names, [t.timestamp for t in tags], [t.exposure_time for t in tags],
                            [t.exposure_time for t in tags])
    assert groups == [names]


@pytest.fixture()
def jpeg_capture(tmp_path, synthetic_capture):
    """The real bracket as a one-pose capture (a borrowed pose; geometry is not the point)."""
    root = tmp_path / "jpeg"
    (root / "images").mkdir(parents=True)
    for f in BRACKET:
        shutil.copy(f, root / "images")
    shutil.copy(synthetic_capture / "flash.yaml", root)
    pose = next(iter(read_model(synthetic_capture / "sparse" / "0").values()))
    write_model(root / "sparse" / "0", [BRACKET[0].name], pose.intrinsics[None], pose.world_to_camera[None], 640, 426)
    return root


def test_jpeg_capture_with_auto_brackets_and_recovered_response(jpeg_capture, bracket):
    (jpeg_capture / "capture.yaml").write_text("brackets: auto\nresponse: recover\n")
    plan = plan_capture(jpeg_capture)
    assert any("8-bit JPEG/PNG, not linear: decoded with the response recovered" in note for note in plan.notes)
    assert list(plan.groups) == ["IMG_2600.jpg"] and len(plan.groups["IMG_2600.jpg"]) == 3
    # exposure = t * ISO/100 / N^2
    assert plan.exposures["IMG_2601.jpg"] == pytest.approx(1.0 / 64)
    capture = load_capture(jpeg_capture)
    assert capture.names == ("IMG_2600.jpg",) and capture.photos.shape == (1, 3, 426, 640)
    codes, times, response = bracket
    _, radiance, _ = _reexposure_errors(codes, times * 1.0 / 64, response)
    loaded = capture.photos[0].permute(1, 2, 0).numpy()
    assert np.median(np.abs(loaded - radiance) / radiance) < 1e-3  # same merge (the response refitted at 1/64 scale)
    assert 0.9 < float(capture.confidence.mean()) < 1.0


def test_jpeg_capture_default_is_inverse_srgb_with_a_warning(jpeg_capture, caplog):
    (jpeg_capture / "capture.yaml").write_text(
        "brackets: {IMG_2600: [IMG_2600.jpg, IMG_2601.jpg, IMG_2602.jpg]}\n")
    capture = load_capture(jpeg_capture)
    assert "are 8-bit JPEG/PNG, not linear: decoded with the inverse sRGB curve" in caplog.text
    assert capture.names == ("IMG_2600.jpg",)
