"""Colour maths shared by every consumer of linear colours (exports, pictures, comparison,
validation): the sRGB encoding, linear sRGB -> CIE L*a*b* and CIEDE2000 (colour-science)."""

from __future__ import annotations

import numpy as np


def srgb_encode(linear) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function: linear values [1], any shape, clipped to [0, 1],
    to sRGB-encoded values [1] in [0, 1], same shape (float64)."""
    c = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def linear_srgb_to_lab(rgb) -> np.ndarray:
    """CIE L*a*b* [1] of linear sRGB colours [1], shape (..., 3), D65 reference white (Y = 1)."""
    import colour

    white = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    xyz = colour.RGB_to_XYZ(
        np.asarray(rgb, float),
        "sRGB",
        illuminant=white,
        chromatic_adaptation_transform=None,
        apply_cctf_decoding=False,
    )
    return colour.XYZ_to_Lab(xyz, white)


def delta_e00(lab_a: np.ndarray, lab_b: np.ndarray) -> np.ndarray:
    """CIEDE2000 colour difference [1] of two CIE L*a*b* (D65) arrays (Sharma et al. 2005)."""
    import colour

    return colour.delta_E(lab_a, lab_b, method="CIE 2000")
