"""Colour encodings shared by the consumers of linear colours (exports, pictures)."""

from __future__ import annotations

import numpy as np


def srgb_encode(linear) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function: linear values [1], any shape, clipped to [0, 1],
    to sRGB-encoded values [1] in [0, 1], same shape (float64)."""
    c = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)
