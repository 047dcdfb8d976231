"""The capture directory format: reading, brackets, and errors that name the file and the fix."""
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from support import make_synthetic

from svflash.io.capture import CaptureError, load_capture
from svflash.io.colmap import read_model, write_model
from svflash.io.images import linear_to_srgb, read_image, srgb_to_linear, write_exr, write_png


def copy_capture(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def test_loads_photos_poses_flash_and_masks(synthetic_capture):
    capture = load_capture(synthetic_capture)
    assert len(capture) == 10 and capture.photos.shape == (10, 3, 96, 96)
    assert capture.units == "m" and capture.source == str(synthetic_capture)
    flash = yaml.safe_load((synthetic_capture / "flash.yaml").read_text())
    assert torch.allclose(capture.flash.position[0], torch.tensor(flash["position"], dtype=torch.float32))
    poses = read_model(synthetic_capture / "sparse" / "0")
    assert np.allclose(capture.cameras.world_to_camera[3].numpy(), poses[capture.names[3]].world_to_camera, atol=1e-6)
    photo = read_image(synthetic_capture / "images" / capture.names[3])
    assert np.allclose(capture.photos[3].permute(1, 2, 0).numpy(), photo)
    assert capture.masks.any() and not capture.masks.all()


def test_binary_colmap_model_reads_the_same(tmp_path, synthetic_capture):
    capture = copy_capture(synthetic_capture, tmp_path / "c")
    text = read_model(capture / "sparse" / "0")
    names = sorted(text)
    write_model(tmp_path / "bin", names, np.stack([text[n].intrinsics for n in names]),
                np.stack([text[n].world_to_camera for n in names]), 96, 96, binary=True)
    binary = read_model(tmp_path / "bin")
    assert (tmp_path / "bin" / "images.bin").is_file()
    for name in names:
        assert np.allclose(binary[name].world_to_camera, text[name].world_to_camera)


def test_exposure_brackets_with_clipping_merge_to_the_radiance(tmp_path):
    exr = make_synthetic(tmp_path / "exr", num_photos=3, noise=0.0)
    bracketed = make_synthetic(tmp_path / "png", num_photos=3, noise=0.0, format="png16", exposures=[8.0, 1.0])
    options = yaml.safe_load((bracketed / "capture.yaml").read_text())
    assert len(options["brackets"]) == 3
    reference = load_capture(exr)
    merged = load_capture(bracketed)
    assert merged.names == tuple(n.replace(".exr", "_e0.png") for n in reference.names)
    bright = read_image(bracketed / "images" / "view_000_e0.png", "linear")
    assert (bright >= 0.999).any(), "the long exposure must clip somewhere for this test"
    inside = reference.masks
    error = (merged.photos - reference.photos).abs().amax(1)[inside]
    assert error.max() < 2e-4  # 16-bit quantisation of the short exposure where the long one clipped
    assert (merged.confidence[inside] == 1).all()


def test_srgb_round_trip_and_8bit_reading(tmp_path):
    values = np.linspace(0, 1, 256)
    assert np.allclose(srgb_to_linear(linear_to_srgb(values)), values, atol=1e-12)
    image = np.random.default_rng(0).uniform(0, 1, (5, 7, 3))
    write_png(tmp_path / "a.png", image)
    back = read_image(tmp_path / "a.png", "srgb")
    assert np.abs(back - image).max() < 0.01
    linear = read_image(tmp_path / "a.png", "linear")
    assert np.allclose(linear, np.round(linear_to_srgb(image) * 255) / 255, atol=1e-6)


def break_capture(base: Path, tmp_path: Path, how: str) -> Path:
    capture = copy_capture(base, tmp_path / how)
    if how == "missing_images":
        shutil.rmtree(capture / "images")
    elif how == "image_without_pose":
        shutil.copy(capture / "images" / "view_000.exr", capture / "images" / "extra_photo.exr")
    elif how == "unreadable":
        (capture / "images" / "view_002.exr").write_bytes(b"not an exr at all")
    elif how == "truncated":
        data = (capture / "images" / "view_002.exr").read_bytes()
        (capture / "images" / "view_002.exr").write_bytes(data[: len(data) // 3])
    elif how == "mask_size":
        write_png(capture / "masks" / "view_001.png", np.ones((10, 12)), srgb=False)
    elif how == "missing_mask":
        (capture / "masks" / "view_001.png").unlink()
    elif how == "nan":
        image = read_image(capture / "images" / "view_004.exr")
        image[3, 4, 1] = np.nan
        write_exr(capture / "images" / "view_004.exr", image)
    elif how == "no_flash":
        (capture / "flash.yaml").unlink()
    elif how == "bad_flash":
        (capture / "flash.yaml").write_text("position: [0, 0]\nintensity: [1, 1, 1]\n")
    elif how == "no_model":
        shutil.rmtree(capture / "sparse")
    elif how == "bad_units":
        (capture / "capture.yaml").write_text("units: furlong\n")
    return capture


@pytest.mark.parametrize("how, message", [
    ("missing_images", "images: missing; put the photos in an `images/` folder"),
    ("image_without_pose", "extra_photo.exr: has no pose in"),
    ("unreadable", "view_002.exr: cannot be read"),
    ("truncated", "view_002.exr: cannot be read"),
    ("mask_size", "view_001.png: mask is 12x10, its photo is 96x96"),
    ("missing_mask", "has no mask for view_001.exr (expected view_001.png)"),
    ("nan", "view_004.exr: 1 pixels are NaN or infinite"),
    ("no_flash", "flash.yaml: missing. Write it with `position: [x, y, z]`"),
    ("bad_flash", "`position` must be a list of 3 finite numbers"),
    ("no_model", "no COLMAP model in sparse/0"),
    ("bad_units", "units='furlong' is not allowed; choose one of: m, cm, mm, unit"),
])
def test_bad_input_names_the_file_and_the_fix(tmp_path, synthetic_capture, how, message):
    capture = break_capture(synthetic_capture, tmp_path, how)
    with pytest.raises(CaptureError) as error:
        load_capture(capture)
    assert message in str(error.value)


def test_bad_capture_through_the_cli_is_one_line(tmp_path, synthetic_capture, capsys):

    capture = break_capture(synthetic_capture, tmp_path, "mask_size")
    import subprocess
    import sys
    result = subprocess.run([sys.executable, "-m", "svflash.cli", "run", f"capture={capture}",
                             f"output={tmp_path / 'out'}"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2
    assert "view_001.png: mask is 12x10" in result.stderr
    assert "Traceback" not in result.stderr
