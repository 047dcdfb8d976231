"""Helpers shared by the report tests."""
from __future__ import annotations

import io

import numpy as np


def decode_png(data: bytes) -> np.ndarray:
    """PNG bytes -> ``(H, W, C)`` uint8 (raises if not a PNG)."""
    from PIL import Image

    image = Image.open(io.BytesIO(data))
    assert image.format == "PNG"
    return np.asarray(image.convert("RGB"))
