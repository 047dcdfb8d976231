"""RAW input: linear demosaic against closed forms on DNGs written with tifffile, the real RAW
files, exposure tags and their overrides, and bad input (corrupt, truncated, missing tags,
mixed sizes, no flash)."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from support import BLACK, SHARED_DATA, WHITE, uniform_mosaic, write_dng

from svflash.io.capture import CaptureError, load_capture, plan_capture
from svflash.io.colmap import read_model, write_model
from svflash.io.exif import read_tags
from svflash.io.images import ImageError, read_image, read_photo, write_png
from svflash.io.raw import read_raw, saturation_mask

RAW_DIR = SHARED_DATA / "raw"


def test_linear_pipeline_matches_the_closed_form(tmp_path):
    values = np.array([1000, 2000, 3000])
    path = write_dng(tmp_path / "a.dng", uniform_mosaic(64, 96, *values), neutral=(0.5, 1.0, 0.8))
    expected = (values - BLACK) / (WHITE - BLACK)
    fixed = read_raw(path, white_balance=[1.0, 1.0, 1.0])
    assert fixed.image.shape == (64, 96, 3) and fixed.black == (BLACK,) * 4 and fixed.white == WHITE
    assert np.abs(fixed.image - expected).max() < 1.5 / 65535
    # the camera white balance is 1 / AsShotNeutral, normalised so the smallest multiplier is 1
    camera = read_raw(path)
    assert np.allclose(camera.multipliers, [2.0, 1.0, 1.25], atol=1e-3)
    assert np.abs(camera.image - expected * [2.0, 1.0, 1.25]).max() < 2 / 65535
    assert not camera.saturated.any()
    assert read_image(path).shape == (64, 96, 3)
    # linear sRGB primaries: still linear in the raw values (twice the signal, twice the output)
    dim = np.array([500, 700, 800])  # low enough that twice the signal clips nowhere
    single, twice = (read_raw(write_dng(tmp_path / f"{k}.dng", uniform_mosaic(64, 96, *(k * (dim - BLACK) + BLACK)),
                                        neutral=(0.5, 1.0, 0.8)), colour="srgb").image for k in (1, 2))
    assert single.mean() > 0.05 and np.allclose(twice, 2 * single, rtol=2e-3, atol=2 / 65535)


def test_saturation_mask_covers_the_demosaic_footprint(tmp_path):
    mosaic = uniform_mosaic(64, 64, 1000, 1000, 1000)
    mosaic[10, 20] = WHITE
    mosaic[40, 41] = WHITE + 50
    raw = read_raw(write_dng(tmp_path / "s.dng", mosaic), white_balance=[1, 1, 1])
    reference = np.zeros((64, 64), bool)
    for row, column in ((10, 20), (40, 41)):
        for i in range(64):
            for j in range(64):
                reference[i, j] |= abs(i - row) <= 1 and abs(j - column) <= 1
    assert (raw.saturated == reference).all()
    assert (saturation_mask(mosaic, WHITE, radius=0) == (mosaic >= WHITE)).all()


def test_read_photo_is_the_one_reader_of_raw_and_other_images(tmp_path):
    """read_photo reads a RAW file as read_raw does (its options, its saturation mask), and
    read_image is it without the mask; another image comes without one."""
    mosaic = uniform_mosaic(64, 64, 1000, 2000, 3000)
    mosaic[10, 20] = WHITE
    path = write_dng(tmp_path / "p.dng", mosaic, neutral=(0.5, 1.0, 0.8))
    for options in ((None, "camera"), ([1.0, 1.0, 1.0], "camera"), (None, "srgb")):
        raw = read_raw(path, *options)
        image, saturated = read_photo(path, "linear", *options)
        assert np.array_equal(image, raw.image) and np.array_equal(saturated, raw.saturated) and saturated.any()
    assert np.array_equal(read_image(path), read_raw(path).image)
    write_png(tmp_path / "p.png", np.full((4, 6, 3), 0.5, np.float32))
    image, saturated = read_photo(tmp_path / "p.png")
    assert saturated is None and np.array_equal(image, read_image(tmp_path / "p.png"))
    with pytest.raises(ImageError, match="no such file"):
        read_photo(tmp_path / "missing.dng")


def test_tags_read_from_a_dng(tmp_path):
    path = write_dng(tmp_path / "t.dng", uniform_mosaic(64, 64, 500, 500, 500), exposure_time=1 / 50, iso=400,
                     f_number=5.6)
    tags = read_tags(path)
    assert tags.exposure_time == pytest.approx(0.02) and tags.iso == 400 and tags.f_number == pytest.approx(5.6)
    assert read_tags(write_dng(tmp_path / "u.dng", uniform_mosaic(64, 64, 1, 1, 1))).exposure_time is None


def test_real_kodak_kdc():
    raw = read_raw(RAW_DIR / "kodak_dc50.kdc")
    assert raw.image.shape == (512, 768, 3) and raw.white == 16383
    assert 0 < raw.image.mean() < 1 and np.isfinite(raw.image).all()
    tags = read_tags(RAW_DIR / "kodak_dc50.kdc")
    assert tags.exposure_time == pytest.approx(87 / 20000) and tags.f_number == pytest.approx(6.2)
    assert tags.flash_fired is False and tags.timestamp.year == 1997


def test_real_blackmagic_dng():
    raw = read_raw(RAW_DIR / "blackmagic.dng")
    assert raw.image.shape == (2176, 4128, 3) and raw.black == (512,) * 4
    assert raw.pattern == ((0, 1), (3, 2))  # RGGB (LibRaw numbers the second green 3)
    assert 0 < raw.image.mean() < 1
    assert read_tags(RAW_DIR / "blackmagic.dng").exposure_time is None


@pytest.mark.parametrize("how", ["truncated_kdc", "truncated_dng", "garbage"])
def test_corrupt_or_truncated_raw_names_the_file(tmp_path, how):
    if how == "truncated_kdc":
        data = (RAW_DIR / "kodak_dc50.kdc").read_bytes()
        path = tmp_path / "cut.kdc"
        path.write_bytes(data[: len(data) // 2])
    elif how == "truncated_dng":
        data = write_dng(tmp_path / "whole.dng", uniform_mosaic(64, 64, 900, 900, 900)).read_bytes()
        path = tmp_path / "cut.dng"
        path.write_bytes(data[: len(data) - 1000])
    else:
        path = tmp_path / "garbage.nef"
        path.write_bytes(b"not a raw file" * 100)
    with pytest.raises(ImageError) as error:
        read_raw(path)
    assert str(path) in str(error.value) and "remove it" in str(error.value)


# ----------------------------------------------------------------------------- RAW captures

RADIANCE = np.array([0.02, 0.04, 0.03])


def raw_capture(root: Path, synthetic: Path, exposures, *, size=None, flash=True, untagged_time=0.01) -> Path:
    """A capture of uniform DNGs: photo k has raw values radiance * exposure_k (the tags' t * ISO/100 / N^2,
    with t = ``untagged_time`` where the tag is left out) scaled to the sensor range, with the synthetic
    capture's poses and masks."""
    poses = read_model(synthetic / "sparse" / "0")
    names = sorted(poses)[: len(exposures)]
    (root / "images").mkdir(parents=True)
    shutil.copytree(synthetic / "masks", root / "masks")
    if flash:
        shutil.copy(synthetic / "flash.yaml", root / "flash.yaml")
    dng_names = []
    for name, tags in zip(names, exposures):
        exposure = np.prod([tags.get("exposure_time") or untagged_time, (tags.get("iso") or 100) / 100,
                            1 / (tags.get("f_number") or 1) ** 2])
        values = np.round(BLACK + RADIANCE * exposure * 1000 * (WHITE - BLACK)).astype(int)
        height, width = size if (size and name == names[-1]) else (96, 96)
        dng = Path(name).stem + ".dng"
        write_dng(root / "images" / dng, uniform_mosaic(height, width, *values), **tags)
        dng_names.append(dng)
    write_model(root / "sparse" / "0", dng_names, np.stack([poses[n].intrinsics for n in names]),
                np.stack([poses[n].world_to_camera for n in names]), 96, 96)
    (root / "capture.yaml").write_text("units: m\nraw_white_balance: [1, 1, 1]\n")
    return root


EXPOSURES = [dict(exposure_time=1 / 50, iso=100, f_number=1.0), dict(exposure_time=1 / 100, iso=200, f_number=1.0),
             dict(exposure_time=1 / 25, iso=100, f_number=2.0)]


def test_raw_capture_divides_out_time_iso_and_aperture(tmp_path, synthetic_capture):
    root = raw_capture(tmp_path / "c", synthetic_capture, EXPOSURES)
    capture = load_capture(root)
    assert capture.names == ("view_000.dng", "view_001.dng", "view_002.dng")
    expected = RADIANCE * 1000  # value = (raw - black) / (white - black) = radiance * exposure * 1000
    for k in range(3):
        assert np.allclose(capture.photos[k].mean((1, 2)).numpy(), expected, rtol=3e-3)
    assert (capture.confidence == 1).all()


def test_flash_ev_and_exposure_overrides(tmp_path, synthetic_capture):
    tags = [dict(EXPOSURES[0]), dict(EXPOSURES[1]), {"iso": 100, "f_number": 1.0}]  # no ExposureTime on the last
    root = raw_capture(tmp_path / "c", synthetic_capture, tags)
    with pytest.raises(CaptureError) as error:
        load_capture(root)
    assert "view_002.dng: no ExposureTime tag" in str(error.value) and "exposure_time" in str(error.value)
    (root / "exposures.csv").write_text("name,exposure_time,flash_ev\nview_002.dng,0.5,-1\n")
    capture = load_capture(root)
    assert np.allclose(capture.photos[2].mean((1, 2)).numpy(), RADIANCE * 1000 * 0.01 / 0.5, rtol=3e-3)
    intensity = yaml.safe_load((root / "flash.yaml").read_text())["intensity"]
    assert np.allclose(capture.flash.intensity[2].numpy(), np.array(intensity) / 2)
    assert np.allclose(capture.flash.intensity[0].numpy(), intensity)
    (root / "capture.yaml").write_text("raw_white_balance: [1, 1, 1]\ntags: {view_002.dng: {exposure_time: 0.04}}\n")
    (root / "exposures.csv").unlink()
    assert np.allclose(load_capture(root).photos[2].mean((1, 2)).numpy(), RADIANCE * 1000 * 0.01 / 0.04, rtol=3e-3)


def test_missing_exposure_on_every_raw_is_a_warning_naming_the_key(tmp_path, synthetic_capture, caplog):
    root = raw_capture(tmp_path / "c", synthetic_capture, [{}, {}])
    capture = load_capture(root)
    assert len(capture) == 2
    assert any(r.levelname == "WARNING" and
               re.search(r"view_000.dng, view_001.dng: no ExposureTime tag.*`tags: \{view_000.dng: \{exposure_time",
                         r.getMessage()) for r in caplog.records)


def test_mixed_sizes_name_the_odd_files(tmp_path, synthetic_capture):
    root = raw_capture(tmp_path / "c", synthetic_capture, EXPOSURES, size=(64, 80))
    with pytest.raises(CaptureError) as error:
        load_capture(root)
    assert "view_002.dng (80x64): not the size of the other 2 photos (96x96)" in str(error.value)
    assert "view_000" not in str(error.value)


def test_truncated_raw_in_a_capture_names_only_it_and_the_rest_loads(tmp_path, synthetic_capture):
    root = raw_capture(tmp_path / "c", synthetic_capture, EXPOSURES)
    bad = root / "images" / "view_001.dng"
    bad.write_bytes(bad.read_bytes()[:3000])
    with pytest.raises(CaptureError) as error:
        load_capture(root)
    assert "view_001.dng: truncated" in str(error.value) and "view_000" not in str(error.value)
    bad.unlink()
    assert load_capture(root).names == ("view_000.dng", "view_002.dng")


def test_no_flash(tmp_path, synthetic_capture, caplog):
    root = raw_capture(tmp_path / "c", synthetic_capture, EXPOSURES[:2], flash=False)
    with pytest.raises(CaptureError, match="flash.yaml: missing"):
        load_capture(root)
    kodak = tmp_path / "k"
    (kodak / "images").mkdir(parents=True)
    shutil.copy(RAW_DIR / "kodak_dc50.kdc", kodak / "images")
    shutil.copy(synthetic_capture / "flash.yaml", kodak)
    plan = plan_capture(kodak)
    assert "kodak_dc50.kdc: the file's tags say the flash did not fire" in caplog.text
    assert plan.exposures["kodak_dc50.kdc"] == pytest.approx(87 / 20000 / 6.2 ** 2)
    assert any("ISOSpeedRatings" in note for note in plan.notes)


def test_real_files_together_missing_exposure_then_mixed_sizes(tmp_path, synthetic_capture):
    root = tmp_path / "real"
    (root / "images").mkdir(parents=True)
    for name in ("kodak_dc50.kdc", "blackmagic.dng"):
        shutil.copy(RAW_DIR / name, root / "images")
    shutil.copy(synthetic_capture / "flash.yaml", root)
    pose = next(iter(read_model(synthetic_capture / "sparse" / "0").values()))
    write_model(root / "sparse" / "0", ["blackmagic.dng", "kodak_dc50.kdc"], np.stack([pose.intrinsics] * 2),
                np.stack([pose.world_to_camera] * 2), 768, 512)
    with pytest.raises(CaptureError) as error:  # the Kodak has ExposureTime, the Blackmagic none
        load_capture(root)
    assert "blackmagic.dng: no ExposureTime tag" in str(error.value) and "exposure_time" in str(error.value)
    (root / "exposures.csv").write_text("name,exposure_time,f_number\nblackmagic.dng,0.01,6.2\n")
    with pytest.raises(CaptureError, match=r"\(4128x2176\): not the size of the other 1 photos \(768x512\)|"
                                           r"\(768x512\): not the size of the other 1 photos \(4128x2176\)"):
        load_capture(root)


def mosaic_capture(source: Path, target: Path, gain: float = 2.5) -> Path:
    """A linear-EXR capture re-made as RGGB DNGs (values = radiance * gain, tagged t = 1 s, ISO 100 * gain, f/1)."""
    shutil.copytree(source, target, ignore=shutil.ignore_patterns("images", "sparse", "capture.yaml"))
    (target / "images").mkdir()
    poses = read_model(source / "sparse" / "0")
    names = sorted(poses)
    for name in names:
        value = read_image(source / "images" / name) * gain
        mosaic = np.empty(value.shape[:2])
        mosaic[0::2, 0::2], mosaic[0::2, 1::2] = value[0::2, 0::2, 0], value[0::2, 1::2, 1]
        mosaic[1::2, 0::2], mosaic[1::2, 1::2] = value[1::2, 0::2, 1], value[1::2, 1::2, 2]
        raw = np.clip(np.round(512 + mosaic * (16383 - 512)), 0, 16383)
        write_dng(target / "images" / (Path(name).stem + ".dng"), raw, black=512, white=16383, exposure_time=1.0,
                  iso=100 * gain, f_number=1.0)
    write_model(target / "sparse" / "0", [Path(n).stem + ".dng" for n in names],
                np.stack([poses[n].intrinsics for n in names]), np.stack([poses[n].world_to_camera for n in names]),
                poses[names[0]].width, poses[names[0]].height)
    (target / "capture.yaml").write_text("units: m\nraw_white_balance: [1, 1, 1]\n")
    return target


def test_mosaiced_capture_reads_back_the_radiance(tmp_path, synthetic_capture):
    import torch

    raw = load_capture(mosaic_capture(synthetic_capture, tmp_path / "dng"))
    reference = load_capture(synthetic_capture)
    inside = reference.masks.unsqueeze(1).expand_as(reference.photos) & (raw.confidence > 0).unsqueeze(1)
    error = (raw.photos - reference.photos)[inside]
    assert error.mean().abs() < 0.02 * reference.photos[inside].mean()  # no bias: exposure divided out right
    assert error.abs().mean() < 0.1 * reference.photos[inside].mean()  # bilinear demosaic of a smooth image
    import rawpy
    from scipy.ndimage import binary_dilation

    clipped = 0
    for k, name in enumerate(raw.names):  # confidence 0 exactly on the clipped samples' 3x3 demosaic footprint
        with rawpy.imread(str(tmp_path / "dng" / "images" / name)) as file:
            footprint = binary_dilation(file.raw_image_visible >= file.white_level, structure=np.ones((3, 3), bool))
        clipped += int(footprint.sum())
        assert torch.equal(raw.confidence[k], torch.from_numpy(np.where(footprint, 0.0, 1.0)).to(raw.confidence.dtype))
    assert 0 < clipped < 0.5 * raw.confidence.numel()  # the gain clips some highlights, not most of the photos


@pytest.mark.slow
def test_raw_capture_runs_through_the_pipeline(tmp_path, synthetic_capture):
    from svflash.api import run

    capture = mosaic_capture(synthetic_capture, tmp_path / "dng")
    overrides = ["pipeline.max_iterations=1", "progress=false"]
    from_raw = run(capture, tmp_path / "raw", overrides)["iterations"][0]
    from_exr = run(synthetic_capture, tmp_path / "exr", overrides)["iterations"][0]
    # the same photos through RAW (14-bit, bilinear demosaic) fit about as well as the linear EXRs
    assert from_raw["test_psnr_db"] > from_exr["test_psnr_db"] - 3.0, (from_raw, from_exr)


def test_raw_bracket_merges_around_clipped_samples(tmp_path, synthetic_capture):
    root = raw_capture(tmp_path / "c", synthetic_capture, EXPOSURES[:1])
    radiance = np.full((96, 96), 0.5)
    radiance[40:60, 30:50] = 3.0  # a highlight that clips in the long exposure
    for name, time in (("view_000.dng", 1 / 4), ("view_000_long.dng", 1.0)):
        raw = np.clip(np.round(BLACK + radiance * time * (WHITE - BLACK)), 0, WHITE)
        write_dng(root / "images" / name, raw, exposure_time=time, iso=100, f_number=1.0)
    (root / "capture.yaml").write_text("raw_white_balance: [1, 1, 1]\n"
                                       "brackets: {view_000: [view_000.dng, view_000_long.dng]}\n")
    capture = load_capture(root)
    assert capture.names == ("view_000.dng",)
    error = np.abs(capture.photos[0].numpy() - radiance).max(0)
    edge = np.zeros_like(radiance, bool)
    edge[38:62, 28:52] = True
    edge[42:58, 32:48] = False  # the demosaic blurs the patch's edge over 2 pixels, in either exposure
    assert error[~edge].max() < 2e-3 * radiance.max()  # clipped samples ignored, not averaged in
    assert (capture.confidence == 1).all()
