"""PNG files of data and colour textures (Pillow), written atomically.

The values are stored as given, quantised to 8 or 16 bits: colour textures arrive sRGB-encoded
(:mod:`decaysim.optics.appearance.base_colour`), data textures (normal maps, coverage, the
chromophore fields) as linear data in [0, 1]; nothing here applies a transfer function, so a
value ``x`` reads back as ``round(x * (2**bits - 1)) / (2**bits - 1)``.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from decaysim.io.atomic import atomic_file

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_bytes(values: np.ndarray, *, bits: int = 8) -> bytes:
    """A PNG of ``values`` [1] in [0, 1] (clipped), shape (R, C) (grey) or (R, C, 3) (RGB).

    ``bits``: 8, or 16 for grey images (Pillow writes 16-bit PNGs only with one channel).
    ValueError for other shapes, bit depths or non-finite values.
    """
    from PIL import Image

    values = np.asarray(values, dtype=np.float64)
    if values.ndim not in (2, 3) or (values.ndim == 3 and values.shape[2] != 3):
        raise ValueError(f"PNG values must have shape (R, C) or (R, C, 3), got {values.shape}")
    if bits not in (8, 16) or (bits == 16 and values.ndim == 3):
        raise ValueError(f"PNG bits = {bits}; allowed: 8, or 16 for grey images")
    if not np.isfinite(values).all():
        raise ValueError("PNG values must be finite")
    scaled = np.round(np.clip(values, 0.0, 1.0) * (2**bits - 1))
    image = Image.fromarray(scaled.astype(np.uint16 if bits == 16 else np.uint8))
    buffer = io.BytesIO()
    image.save(buffer, format="png")
    return buffer.getvalue()


def write_png(path: str | os.PathLike, values: np.ndarray, *, bits: int = 8) -> Path:
    """Write :func:`png_bytes` of ``values`` to ``path`` atomically; returns the path."""
    data = png_bytes(values, bits=bits)
    with atomic_file(path) as fh:
        fh.write(data)
    return Path(path)


def read_png(path: str | os.PathLike) -> np.ndarray:
    """The values [1] of a grey or RGB PNG (8 or 16 bits), shape (R, C) or (R, C, 3)."""
    from PIL import Image

    with Image.open(path) as image:
        wide = image.mode.startswith("I")
        data = np.asarray(image)
    return data / (65535.0 if wide else 255.0)
