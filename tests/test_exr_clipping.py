"""EXR photos clipped flat (a JPEG/TIFF converted to EXR, a clamping renderer): ``clip_level``
finds the level, ``load_capture`` leaves those pixels out (confidence 0) with one warning per
capture, and ``svflash check`` lists them; genuine float renders are left alone."""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from support import REPO, make_synthetic

from svflash.io.capture import CaptureError, load_capture
from svflash.io.images import read_image, write_exr
from svflash.io.radiometry import CLIP_BAND, CLIP_PLATEAU_PIXELS, clip_level

CLIP_NOTE = "EXR photos are clipped flat"


def reference_clip_level(image: np.ndarray, min_pixels: int = CLIP_PLATEAU_PIXELS):
    """``clip_level`` the slow, obvious way: one pixel at a time."""
    image = image[..., None] if image.ndim == 2 else image
    height, width, channels = image.shape
    peak = max(float(image[y, x, c]) for y in range(height) for x in range(width) for c in range(channels))
    if peak <= 0:
        return None
    floor = float(np.float32(peak) * np.float32(1.0 - CLIP_BAND))
    at_peak = below = 0
    for y in range(height):
        for x in range(width):
            brightest = max(float(image[y, x, c]) for c in range(channels))
            if brightest == peak:
                at_peak += 1
            elif brightest >= floor:
                below += 1
    return peak if at_peak >= min_pixels and at_peak > below else None


def random_images():
    generator = np.random.default_rng(7)
    for case in range(40):
        height, width = generator.integers(3, 24, 2)
        image = (generator.uniform(0, 2, (height, width, 3)) ** 3).astype(np.float32)
        kind = case % 5
        if kind == 1:    # clipped at 1: a plateau of about half the pixels
            image = np.minimum(image, np.float32(1.0))
        elif kind == 2:  # exactly n pixels at the maximum, nothing just below it
            count = int(generator.integers(CLIP_PLATEAU_PIXELS - 2, CLIP_PLATEAU_PIXELS + 3))
            count = min(count, height * width)
            image = np.minimum(image, np.float32(0.5))
            flat = image.reshape(-1, 3)
            flat[generator.choice(height * width, count, replace=False), generator.integers(0, 3)] = 2.0
        elif kind == 3:  # a plateau outnumbered by the band just below it (a quantised smooth peak)
            image = np.minimum(image, np.float32(0.5))
            flat = image.reshape(-1, 3)
            chosen = generator.choice(height * width, min(height * width, 3 * CLIP_PLATEAU_PIXELS), replace=False)
            flat[chosen[:CLIP_PLATEAU_PIXELS], 0] = 2.0
            flat[chosen[CLIP_PLATEAU_PIXELS:], 1] = 2.0 * (1 - CLIP_BAND / 2)
        elif kind == 4:  # one channel (H, W), some of them black
            image = image[..., 0] * (case % 10 != 4)
        yield image


def test_clip_level_matches_a_per_pixel_count():
    found = {True: 0, False: 0}
    for image in random_images():
        expected = reference_clip_level(image)
        assert clip_level(image) == expected, image.shape
        found[expected is not None] += 1
    assert found[True] >= 8 and found[False] >= 8  # both outcomes exercised
    assert clip_level(np.zeros((8, 8, 3), np.float32)) is None
    assert clip_level(-np.ones((8, 8, 3), np.float32)) is None
    assert clip_level(np.ones((8, 8, 3), np.float32)) == 1.0  # flat everywhere: clipped everywhere
    assert clip_level(np.ones((8, 8, 3), np.float32), min_pixels=65) is None


def bumpy_sphere_photos():
    return [read_image(p) for p in sorted((REPO / "tests" / "data" / "bumpy_sphere" / "images").glob("*.exr"))]


def test_genuine_float_renders_have_no_clip_level_and_their_clipped_copies_do(synthetic_capture):
    photos = bumpy_sphere_photos() + [read_image(p) for p in sorted((synthetic_capture / "images").glob("*.exr"))]
    assert len(photos) == 40
    found = 0
    for image in photos:
        assert clip_level(image) is None
        assert clip_level(image.astype(np.float16).astype(np.float32)) is None  # stored as half floats
        quarter = np.float32(0.25 * image.max())
        assert clip_level(np.minimum(image, quarter)) == quarter
        bright = image * np.float32(2.0 / image.max())  # a brighter exposure, then clipped at 1
        over = int((bright.max(-1) > 1.0).sum())       # 9 to 531 pixels: a small highlight can be missed
        assert clip_level(bright) is None
        assert clip_level(np.minimum(bright, np.float32(1.0))) == (1.0 if over >= CLIP_PLATEAU_PIXELS else None)
        found += over >= CLIP_PLATEAU_PIXELS
    assert found >= 35


def test_a_smooth_peak_in_half_floats_is_not_a_plateau():
    """A broad noise-free highlight stored as half floats repeats its top value (here 64 pixels;
    16 to 20 in 2048² noise-free half-float `svflash synth` photos), but each step below it holds
    as many or more (here 491 pixels in the band)."""
    size = 512
    rows, cols = np.mgrid[0:size, 0:size] + 0.5
    peak = np.exp(-((rows - 250.3) ** 2 + (cols - 260.7) ** 2) / (2 * 200.0 ** 2))
    image = np.repeat(peak[..., None], 3, -1).astype(np.float16).astype(np.float32)
    assert (image.max(-1) == image.max()).sum() > 2 * CLIP_PLATEAU_PIXELS  # 64, and 491 in the band below
    assert clip_level(image) is None
    assert clip_level(np.minimum(image * np.float32(1.5), np.float32(1.0))) == 1.0


def brightened(capture: Path, clip: bool, dim: str = "view_004.exr") -> dict:
    """Rewrite the capture's photos with their peak at 4 (``dim``: at 0.8) and, with ``clip``,
    clipped at 1; returns file name -> the unclipped brightened photo."""
    photos = {}
    for path in sorted((capture / "images").glob("*.exr")):
        image = read_image(path)
        image = image * np.float32((0.8 if path.name == dim else 4.0) / image.max())
        photos[path.name] = image
        write_exr(path, np.minimum(image, np.float32(1.0)) if clip else image)
    return photos


def test_clipped_exr_pixels_get_confidence_0_with_one_warning(tmp_path, synthetic_capture, caplog):
    clipped_dir = shutil.copytree(synthetic_capture, tmp_path / "clipped")
    photos = brightened(clipped_dir, clip=True)
    with caplog.at_level(logging.WARNING, logger="svflash"):
        capture = load_capture(clipped_dir)
    notes = [r.getMessage() for r in caplog.records if CLIP_NOTE in r.getMessage()]
    assert notes == ["9 of 10 EXR photos are clipped flat at 1.0 (e.g. view_000.exr): those pixels are left out; "
                     "export linear EXR without clamping to keep the highlights"]
    for k, name in enumerate(capture.names):
        over = photos[name].max(-1) >= 1.0
        confidence = capture.confidence[k].numpy()
        assert np.array_equal(confidence, np.where(over, 0.0, 1.0).astype(np.float32)), name
        assert over.sum() == 0 if name == "view_004.exr" else over.sum() > 20
        assert np.array_equal(capture.photos[k].permute(1, 2, 0).numpy(), np.minimum(photos[name], 1.0))

    caplog.clear()
    unclipped_dir = shutil.copytree(synthetic_capture, tmp_path / "unclipped")
    brightened(unclipped_dir, clip=False)
    with caplog.at_level(logging.WARNING, logger="svflash"):
        capture = load_capture(unclipped_dir)
    assert bool((capture.confidence == 1).all())
    assert CLIP_NOTE not in caplog.text


def test_a_clipped_long_exposure_gives_way_to_the_short_one(tmp_path):
    capture = make_synthetic(tmp_path / "bracket", num_photos=3, exposures=[16.0, 1.0])
    files = sorted((capture / "images").glob("*.exr"))
    short = {}
    for path in files:
        image = read_image(path)
        if path.stem.endswith("_e1"):
            assert image.max() < 1.0  # the short exposure is not clipped
            short[path.stem[:-3]] = image
        else:
            assert (image.max(-1) > 1.0).sum() > 50
            write_exr(path, np.minimum(image, np.float32(1.0)))
    loaded = load_capture(capture)
    assert bool((loaded.confidence == 1).all())
    for k, name in enumerate(loaded.names):
        long = read_image(capture / "images" / name)
        flat = long.max(-1) >= 1.0
        radiance = loaded.photos[k].permute(1, 2, 0).numpy()
        stem = name.rsplit("_e", 1)[0]
        np.testing.assert_allclose(radiance[flat], short[stem][flat], rtol=1e-6)  # not averaged with 1/16


def test_an_exr_clipped_everywhere_in_its_mask_is_refused_in_one_line(tmp_path, synthetic_capture):
    capture = shutil.copytree(synthetic_capture, tmp_path / "c")
    write_exr(capture / "images" / "view_003.exr", np.ones((96, 96, 3), np.float32))
    with pytest.raises(CaptureError) as error:
        load_capture(capture)
    message = str(error.value)
    assert "\n" not in message and message.startswith(f"{capture / 'images' / 'view_003.exr'}: every pixel inside")
    assert "the EXR is flat at 1.0" in message and "without clamping" in message


def test_check_lists_the_clipped_exr_files(tmp_path, synthetic_capture, capsys):
    from svflash.commands.check import command_check

    capture = shutil.copytree(synthetic_capture, tmp_path / "c")
    (capture / "mesh.ply").unlink()  # no coverage maps: not what is tested here
    brightened(capture, clip=True)
    report_path = tmp_path / "report.json"
    assert command_check([f"capture={capture}", f"json={report_path}"]) == 0
    report = json.loads(report_path.read_text())
    assert report["clipped_exr"] == {f"view_{k:03d}.exr": 1.0 for k in range(10) if k != 4}
    assert report["saturated_fraction"]["view_000.exr"] > 0 and report["saturated_fraction"]["view_004.exr"] == 0
    assert sum(CLIP_NOTE in w for w in report["warnings"]) == 1
    out = capsys.readouterr().out
    assert "clipped flat (EXR, counted as saturated): 9 files, view_000.exr at 1.0, view_001.exr at 1.0" in out
