"""Reading and writing images as linear float arrays ``(H, W, C)``.

EXR through OpenEXR (linear by definition); PNG, TIFF and JPEG through OpenCV (8 and
16 bit), decoded from sRGB or taken as linear according to ``colour_space``; camera RAW files
through ``svflash.io.raw.read_raw``. ``read_photo`` is the one reader of a photo (and of its
saturation, which a RAW file gives); ``read_image`` is it without the saturation.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from svflash.errors import UserError
from svflash.io.outputs import atomic_path

__all__ = ["ImageError", "IMAGE_SUFFIXES", "read_image", "read_photo", "read_raster", "write_exr", "write_png",
           "encode_png", "srgb_to_linear", "linear_to_srgb", "read_mask"]

IMAGE_SUFFIXES = (".exr", ".png", ".tif", ".tiff", ".jpg", ".jpeg")


class ImageError(UserError, ValueError):
    """An image file cannot be read or holds invalid values."""


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """Inverse sRGB transfer function on values in [0, 1]."""
    values = np.clip(values, 0.0, 1.0)
    return np.where(values <= 0.04045, values / 12.92, ((values + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """sRGB transfer function; input clipped to [0, 1]."""
    values = np.clip(values, 0.0, 1.0)
    return np.where(values <= 0.0031308, values * 12.92, 1.055 * values ** (1 / 2.4) - 0.055)


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path)) as exr:
        channels = exr.channels()
        if "RGB" in channels:
            pixels = channels["RGB"].pixels
        elif "RGBA" in channels:
            pixels = channels["RGBA"].pixels[..., :3]
        elif {"R", "G", "B"} <= set(channels):
            pixels = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
        elif "Y" in channels:
            pixels = channels["Y"].pixels[..., None]
        else:
            raise ImageError(f"{path}: no RGB or Y channels (found {', '.join(channels)})")
    return np.asarray(pixels, dtype=np.float32)


def _read_raster(path: Path) -> tuple[np.ndarray, float]:
    import cv2

    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise ImageError(f"{path}: not a readable image (corrupt or unsupported); re-export it as PNG, TIFF or EXR")
    if data.ndim == 3:
        data = data[..., :3][..., ::-1]  # BGR(A) -> RGB
    else:
        data = data[..., None]
    if data.dtype == np.uint8:
        scale = 255.0
    elif data.dtype == np.uint16:
        scale = 65535.0
    elif data.dtype in (np.float32, np.float64):
        scale = 1.0
    else:
        raise ImageError(f"{path}: unsupported sample type {data.dtype}; use 8/16-bit integers or float")
    return np.ascontiguousarray(data), scale


def read_raster(path: str | Path) -> tuple[np.ndarray, float]:
    """The stored samples of a PNG/TIFF/JPEG, ``(H, W, C)`` RGB order, and their full scale
    (255, 65535, or 1 for float)."""
    return _read_raster(Path(path))


def read_image(path: str | Path, colour_space: str = "srgb") -> np.ndarray:
    """Read ``path`` as linear float32 ``(H, W, C)`` (:func:`read_photo` without the saturation).

    Args:
        colour_space: ``"srgb"`` or ``"linear"``; ignored for EXR (always linear), float
            TIFFs and camera RAW files (read linearly by ``svflash.io.raw``, camera colour
            and white balance).
    """
    return read_photo(path, colour_space)[0]


def read_photo(path: str | Path, colour_space: str = "srgb", white_balance: Optional[Sequence[float]] = None,
               raw_colour: str = "camera") -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Read ``path`` as linear float32 ``(H, W, C)`` and its known-saturated ``(H, W)`` bool mask
    (None when the file does not tell): the one way a photo is read, camera RAW files included.

    Args:
        colour_space: ``"srgb"`` or ``"linear"``; ignored for EXR (always linear), float
            TIFFs and camera RAW files.
        white_balance, raw_colour: of a camera RAW file (``svflash.io.raw.read_raw``: None for
            the camera's as-shot white balance; ``"camera"`` RGB or ``"srgb"``), which comes
            with its saturation mask.
    """
    from svflash.io.raw import is_raw, read_raw

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: no such file")
    if is_raw(path):
        photo = read_raw(path, white_balance, raw_colour)
        return photo.image, photo.saturated
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise ImageError(f"{path}: unsupported image type {suffix!r}; use one of {', '.join(IMAGE_SUFFIXES)}")
    try:
        if suffix == ".exr":
            image = _read_exr(path)
        else:
            raw, scale = _read_raster(path)
            image = raw.astype(np.float32) / scale
            if scale != 1.0 and colour_space == "srgb":
                image = srgb_to_linear(image).astype(np.float32)
    except ImageError:
        raise
    except Exception as error:
        raise ImageError(f"{path}: cannot be read ({type(error).__name__}: {error}); "
                         "check the file is complete") from error
    if not np.isfinite(image).all():
        bad = int((~np.isfinite(image)).any(axis=-1).sum())
        raise ImageError(f"{path}: {bad} pixels are NaN or infinite; repair or re-export the image")
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    return image, None


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask image as bool ``(H, W)`` (nonzero = object; for a JPEG, whose compression
    leaves faint values around the outline, above half of white).

    A grey or colour image: nonzero in any channel is object. An image with an alpha channel
    (RGBA or grey + alpha PNG/TIFF, as cut-out tools write them): its alpha is the mask (nonzero =
    object), unless the alpha is opaque everywhere, which says nothing: then its colour is, as for
    an image without alpha.
    """
    import cv2

    path = Path(path)
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.suffix.lower() != ".exr" else _read_exr(path)
    if data is None:
        raise ImageError(f"{path}: mask is not a readable image; write it as an 8-bit PNG (nonzero = object)")
    if data.ndim == 3 and data.shape[-1] in (2, 4):  # OpenCV: grey + alpha, BGRA; alpha last
        alpha = data[..., -1]
        if (alpha < np.iinfo(alpha.dtype).max if np.issubdtype(alpha.dtype, np.integer) else alpha < 1.0).any():
            return alpha > 0
        data = data[..., :-1]
    if data.ndim == 3:
        data = data.max(axis=-1)
    if path.suffix.lower() in LOSSY_SUFFIXES:      # compression rings around the outline: half the top value
        return data > 0.5 * float(np.iinfo(data.dtype).max if np.issubdtype(data.dtype, np.integer) else 1.0)
    return data > 0


LOSSY_SUFFIXES = (".jpg", ".jpeg")


def write_exr(path: str | Path, image: np.ndarray) -> None:
    """Write float ``(H, W, 3)`` (or ``(H, W)``) as a linear float32 EXR."""
    import OpenEXR

    image = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    name = "RGB" if image.ndim == 3 else "Y"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as temporary, OpenEXR.File(header, {name: image}) as exr:
        exr.write(str(temporary))


def _png_data(image: np.ndarray, srgb: bool, bits: int, exposure: float) -> np.ndarray:
    """Linear ``(H, W, 3)`` / ``(H, W)`` -> the integer array OpenCV writes (BGR, clipped at 1)."""
    values = np.asarray(image, dtype=np.float64) * exposure
    values = linear_to_srgb(values) if srgb else np.clip(values, 0.0, 1.0)
    top = 255 if bits == 8 else 65535
    data = np.round(values * top).astype(np.uint8 if bits == 8 else np.uint16)
    return np.ascontiguousarray(data[..., ::-1] if data.ndim == 3 else data)


def write_png(path: str | Path, image: np.ndarray, *, srgb: bool = True, bits: int = 8,
              exposure: float = 1.0) -> None:
    """Write linear ``(H, W, 3)`` / ``(H, W)`` as PNG (sRGB-encoded by default), clipped at 1."""
    import cv2

    with atomic_path(path) as temporary:
        if not cv2.imwrite(str(temporary), _png_data(image, srgb, bits, exposure)):
            raise ImageError(f"{path}: could not write the PNG (is the disk full, or the folder read-only?)")


def encode_png(image: np.ndarray, *, srgb: bool = True, bits: int = 8, exposure: float = 1.0) -> bytes:
    """The bytes ``write_png`` would write (for embedding, e.g. glTF textures)."""
    import cv2

    ok, encoded = cv2.imencode(".png", _png_data(image, srgb, bits, exposure))
    if not ok:
        raise ImageError("PNG encoding failed")
    return encoded.tobytes()
