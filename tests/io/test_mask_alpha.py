"""Masks with an alpha channel (cut-out tools write RGBA PNGs): the alpha is the mask; grey and
RGB masks keep their meaning (nonzero in any channel = object)."""
import shutil

import cv2
import numpy as np
import pytest

from svflash.io.capture import load_capture
from svflash.io.images import read_mask


def disc(size=(12, 16), centre=(6, 8), radius=4.0) -> np.ndarray:
    rows, cols = np.mgrid[0:size[0], 0:size[1]]
    return (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2 <= radius ** 2


def write(path, data) -> None:
    assert cv2.imwrite(str(path), data)


def test_rgba_png_alpha_is_the_mask(tmp_path):
    inside = disc()
    rgba = np.zeros(inside.shape + (4,), np.uint8)
    rgba[..., :3] = 255                      # white everywhere: the colour says nothing
    rgba[..., 3] = np.where(inside, 255, 0)
    rgba[0, 0, 3] = 1                       # any nonzero alpha is object (soft edges of cut-outs)
    write(tmp_path / "cut.png", rgba)
    expected = inside.copy()
    expected[0, 0] = True
    assert np.array_equal(read_mask(tmp_path / "cut.png"), expected)


def test_sixteen_bit_rgba_and_grey_alpha(tmp_path):
    inside = disc()
    rgba = np.full(inside.shape + (4,), 65535, np.uint16)
    rgba[..., 3] = np.where(inside, 40000, 0)
    write(tmp_path / "deep.png", rgba)
    assert np.array_equal(read_mask(tmp_path / "deep.png"), inside)
    from PIL import Image

    grey_alpha = np.zeros(inside.shape + (2,), np.uint8)
    grey_alpha[..., 0] = 200
    grey_alpha[..., 1] = np.where(inside, 255, 0)
    Image.fromarray(grey_alpha, "LA").save(tmp_path / "la.png")
    assert np.array_equal(read_mask(tmp_path / "la.png"), inside)


def test_grey_and_rgb_masks_keep_their_meaning(tmp_path):
    inside = disc()
    write(tmp_path / "grey.png", np.where(inside, 255, 0).astype(np.uint8))
    assert np.array_equal(read_mask(tmp_path / "grey.png"), inside)
    rgb = np.zeros(inside.shape + (3,), np.uint8)
    rgb[..., 1] = np.where(inside, 7, 0)     # nonzero in any channel
    write(tmp_path / "rgb.png", rgb)
    assert np.array_equal(read_mask(tmp_path / "rgb.png"), inside)


def test_opaque_alpha_leaves_the_colour_as_the_mask(tmp_path):
    """An RGBA file whose alpha is 255 everywhere (an editor saving a black/white mask with alpha)
    says nothing with its alpha: its colour is the mask, as without the alpha."""
    inside = disc()
    rgba = np.zeros(inside.shape + (4,), np.uint8)
    rgba[..., :3] = np.where(inside, 255, 0)[..., None]
    rgba[..., 3] = 255
    write(tmp_path / "opaque.png", rgba)
    assert np.array_equal(read_mask(tmp_path / "opaque.png"), inside)


def test_a_capture_reads_rgba_masks_by_their_alpha(tmp_path, synthetic_capture):
    capture_dir = tmp_path / "capture"
    shutil.copytree(synthetic_capture, capture_dir)
    before = load_capture(capture_dir)
    for name in before.names:
        path = capture_dir / "masks" / f"{name.rsplit('.', 1)[0]}.png"
        mask = read_mask(path)
        rgba = np.zeros(mask.shape + (4,), np.uint8)
        rgba[..., :3] = 128                   # a grey photo-like colour everywhere
        rgba[..., 3] = np.where(mask, 255, 0)
        path.unlink()
        write(path, rgba)
    after = load_capture(capture_dir)
    assert np.array_equal(after.masks.numpy(), before.masks.numpy())
    assert 0 < after.masks.float().mean() < 1


@pytest.mark.parametrize("suffix", [".tif", ".png"])
def test_rgba_mask_with_other_suffixes(tmp_path, suffix):
    inside = disc()
    rgba = np.zeros(inside.shape + (4,), np.uint8)
    rgba[..., :3] = 255                       # white everywhere: only the alpha marks the object
    rgba[..., 3] = np.where(inside, 255, 0)
    write(tmp_path / f"m{suffix}", rgba)
    assert np.array_equal(read_mask(tmp_path / f"m{suffix}"), inside)


def test_a_jpeg_mask_is_read_without_its_compression_ringing(tmp_path):
    # "nonzero = object" took the faint values JPEG leaves around an outline for object (+13 % here)
    rows, columns = np.mgrid[:96, :96]
    truth = ((columns - 47.3) ** 2 + (rows - 45.1) ** 2) < 30 ** 2
    cv2.imwrite(str(tmp_path / "m.jpg"), truth.astype(np.uint8) * 255, [cv2.IMWRITE_JPEG_QUALITY, 75])
    assert (cv2.imread(str(tmp_path / "m.jpg"), -1) > 0).sum() > 1.1 * truth.sum()   # the ringing is there
    assert np.array_equal(read_mask(tmp_path / "m.jpg"), truth)
