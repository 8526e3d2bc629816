"""Base colours of the exported skin: a false-colour bake of one field texture, or a linear
albedo sRGB-encoded.

Both give sRGB-encoded colours [1] in [0, 1], shape (R, C, 3), image row 0 at the top; the
exporters (:mod:`decaysim.io.export`) quantise and store them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from decaysim.optics.colour import srgb_encode

# Fields baked as false colour when the caller names none: the first one the textures have.
DEFAULT_FIELDS = ("haemoglobin_saturation", "moisture")
# Matplotlib colour map of false-colour bakes (perceptually uniform, sRGB encoded): dark blue
# (low) - green - yellow (high), linear in the field between the range's ends.
FALSE_COLOUR_MAP = "viridis"


def default_field(textures: Mapping[str, np.ndarray]) -> str | None:
    """The first of :data:`DEFAULT_FIELDS` that ``textures`` (name -> image) has, or None."""
    return next((f for f in DEFAULT_FIELDS if f in textures), None)


def false_colour(
    image: np.ndarray, field_range: tuple[float, float] | None = None
) -> tuple[np.ndarray, tuple[float, float]]:
    """False colour of a field texture ``image`` [field units], shape (R, C), in
    :data:`FALSE_COLOUR_MAP`, linear from ``field_range`` (low, high) [field units] (default:
    the image's minimum and maximum; a constant image maps to the low end).

    Returns the sRGB-encoded colours [1], shape (R, C, 3), and the range used.
    """
    from matplotlib import colormaps

    image = np.asarray(image).astype(np.float64)
    lo, hi = field_range if field_range is not None else (float(image.min()), float(image.max()))
    scale = (image - lo) / (hi - lo) if hi > lo else np.zeros_like(image)
    return colormaps[FALSE_COLOUR_MAP](np.clip(scale, 0, 1))[..., :3], (lo, hi)


def albedo_colour(albedo) -> np.ndarray:
    """sRGB-encoded colours [1], shape (R, C, 3), of a linear sRGB reflectance ``albedo`` [1],
    shape (R, C, 3) (clipped to [0, 1]); ValueError unless it is finite with that shape."""
    albedo = np.asarray(albedo, dtype=np.float64)
    if albedo.ndim != 3 or albedo.shape[2] != 3 or not np.isfinite(albedo).all():
        raise ValueError(
            f"albedo must be a finite (R, C, 3) linear sRGB array, got shape {albedo.shape}"
        )
    return srgb_encode(albedo)
