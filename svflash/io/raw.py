"""Camera RAW files (DNG, CR2, NEF, ARW, RAF, RW2, KDC ...) read as linear RGB with rawpy.

The pipeline is LibRaw's, asked for linear output:
``postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, demosaic_algorithm=LINEAR,
user_flip=0, adjust_maximum_thr=0)`` (the last keeps LibRaw from taking a bright photo's data
maximum as its white level, which would rescale it), with the camera's as-shot white balance
(``use_camera_wb``) or a fixed ``user_wb``, and the output either in the camera's own RGB (``colour="camera"``, default:
each channel stays a pure linear function of its raw samples) or in linear sRGB primaries
(``colour="srgb"``, LibRaw's camera matrix; channels mix and negatives clip at 0).

Values come back as ``(raw - black) / (white - black) * wb_c`` (the smallest white-balance
multiplier is 1), so 1.0 is the sensor's white level in the least-amplified channel. A pixel
is *saturated* where any raw sample of its demosaic footprint (the 3x3 neighbourhood that
bilinear demosaicing reads) is at or above the white level, or where the output clipped.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from svflash.io.images import ImageError

__all__ = ["RAW_SUFFIXES", "RawImage", "is_raw", "read_raw", "saturation_mask", "white_balance_multipliers"]

RAW_SUFFIXES = (".dng", ".kdc", ".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf",
                ".rw2", ".orf", ".pef", ".srw", ".3fr", ".erf", ".mef", ".mos", ".mrw", ".x3f", ".iiq", ".dcr")
RAW_COLOURS = ("camera", "srgb")


@dataclass(frozen=True)
class RawImage:
    """A demosaiced RAW photo.

    Attributes:
        image: ``(H, W, 3)`` float32 linear RGB, 1.0 = white level (before exposure is divided out).
        saturated: ``(H, W)`` bool, True where a raw sample in the pixel's footprint clipped.
        black: per-channel black levels (raw units) in the CFA's colour order.
        white: the white level (raw units).
        multipliers: the ``(3,)`` white-balance multipliers applied (R, G, B; smallest = 1).
        pattern: the CFA colour indices of the 2x2 tile (``raw_pattern``), e.g. ``[[0, 1], [3, 2]]``.
    """
    image: np.ndarray
    saturated: np.ndarray
    black: tuple
    white: int
    multipliers: tuple
    pattern: tuple


def is_raw(path: str | Path) -> bool:
    return Path(path).suffix.lower() in RAW_SUFFIXES


def saturation_mask(raw: np.ndarray, white: float, radius: int = 1) -> np.ndarray:
    """Pixels whose ``(2 radius + 1)^2`` neighbourhood holds a raw sample >= ``white``.

    Args:
        raw: ``(H, W)`` raw mosaic values.
    Returns:
        ``(H, W)`` bool.
    """
    from scipy.ndimage import binary_dilation

    clipped = np.asarray(raw) >= white
    if radius <= 0 or not clipped.any():
        return clipped
    return binary_dilation(clipped, structure=np.ones((2 * radius + 1,) * 2, bool))


def white_balance_multipliers(camera: Sequence[float], user: Optional[Sequence[float]]) -> np.ndarray:
    """The ``(3,)`` R, G, B multipliers LibRaw applies, normalised so the smallest is 1.

    Args:
        camera: the file's as-shot multipliers (``camera_whitebalance``, 4 values R G B G2).
        user: a fixed white balance (3 values R G B, or 4), or None for the camera's.
    """
    values = np.asarray(user if user is not None else camera, dtype=np.float64)[:3]
    if not (values > 0).all():  # LibRaw falls back to no white balance when the file has none
        values = np.ones(3)
    return values / values.min()


def tiff_data_end(path: Path) -> Optional[int]:
    """The byte just past the last image strip or tile a TIFF-based RAW (DNG, CR2, NEF, ARW, KDC
    ...) points to, over every IFD and SubIFD; None when the file is not a TIFF container."""
    import logging

    import tifffile

    logger = logging.getLogger("tifffile")
    level = logger.level
    logger.setLevel(logging.CRITICAL)  # tifffile logs every tag of a truncated file it cannot read
    try:
        with tifffile.TiffFile(str(path)) as tiff:
            end = 0
            pending = list(tiff.pages)
            while pending:
                page = pending.pop()
                offsets, counts = getattr(page, "dataoffsets", ()), getattr(page, "databytecounts", ())
                if offsets:
                    end = max(end, max(int(o) + int(c) for o, c in zip(offsets, counts)))
                pending.extend(getattr(page, "pages", None) or [])
            return end
    except Exception:  # not TIFF-based (CR3, RAF, X3F ...) or a header tifffile cannot parse
        return None
    finally:
        logger.setLevel(level)


def _check_complete(path: Path) -> None:
    """Refuse a TIFF-based RAW whose image data runs past the end of the file (LibRaw only warns)."""
    end = tiff_data_end(path)
    size = path.stat().st_size
    if end is not None and end > size:
        raise ImageError(f"{path}: truncated: its image data ends at byte {end} but the file has {size} bytes; "
                         "re-copy it from the camera or remove it")


def _open(path: Path):
    import rawpy

    try:
        raw = rawpy.imread(str(path))
    except Exception as error:  # rawpy's LibRaw*Error, OSError
        raise ImageError(f"{path}: not a readable RAW file ({type(error).__name__}: {_text(error)}); "
                         "check that the file is complete (re-copy it from the camera) or remove it") from error
    return raw


def _text(error: Exception) -> str:
    text = error.args[0] if error.args else str(error)
    return text.decode(errors="replace") if isinstance(text, bytes) else str(text)


def read_raw(path: str | Path, white_balance: Optional[Sequence[float]] = None, colour: str = "camera") -> RawImage:
    """Read a RAW file as linear RGB with its saturation mask (see the module docstring).

    Args:
        white_balance: fixed R, G, B (or R, G, B, G2) multipliers; None uses the camera's.
        colour: ``"camera"`` (camera RGB) or ``"srgb"`` (linear sRGB primaries).
    Raises:
        ImageError naming the file when it cannot be opened or decoded (corrupt, truncated).
    """
    import rawpy

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: no such file")
    if colour not in RAW_COLOURS:
        raise ImageError(f"raw colour {colour!r}: choose one of {', '.join(RAW_COLOURS)}")
    user_wb = None
    if white_balance is not None:
        user_wb = [float(v) for v in white_balance]
        if len(user_wb) == 3:
            user_wb = user_wb + [user_wb[1]]
    _check_complete(path)
    with _open(path) as raw:
        try:
            mosaic = raw.raw_image_visible.copy()
            white = int(raw.white_level)
            black = tuple(int(b) for b in raw.black_level_per_channel)
            pattern = tuple(tuple(int(v) for v in row) for row in raw.raw_pattern)
            camera_wb = list(raw.camera_whitebalance)
            output = raw.postprocess(
                gamma=(1, 1), no_auto_bright=True, output_bps=16, user_flip=0, adjust_maximum_thr=0.0,
                demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR,
                use_camera_wb=user_wb is None, use_auto_wb=False, user_wb=user_wb,
                output_color=rawpy.ColorSpace.raw if colour == "camera" else rawpy.ColorSpace.sRGB)
        except Exception as error:
            raise ImageError(f"{path}: the RAW data cannot be decoded ({type(error).__name__}: {_text(error)}); "
                             "the file is probably truncated or corrupt: re-copy it or remove it") from error
    if output.ndim != 3 or output.shape[:2] != mosaic.shape:
        raise ImageError(f"{path}: demosaiced to {output.shape}, expected {mosaic.shape} x 3; "
                         "only 2x2 Bayer sensors are supported")
    image = output[..., :3].astype(np.float32) / 65535.0
    saturated = saturation_mask(mosaic, white) | (output[..., :3] >= 65535).any(-1)
    return RawImage(image=image, saturated=saturated, black=black, white=white,
                    multipliers=tuple(white_balance_multipliers(camera_wb, user_wb)), pattern=pattern)
