"""Base colours and data textures of the exported skin.

The default base colour of a step is the skin albedo the renderer draws for it
(:func:`skin_colour`: :meth:`SkinAppearance.albedo` of the step's field textures, the same
call as :class:`decaysim.render.scene.FrameRenderer`), so an export shows the colours of the
renders. The alternatives are a false-colour bake of one field (:func:`false_colour`) and a
caller's linear albedo (:func:`albedo_colour`). The chromophore fields themselves travel as
data textures (:func:`field_data`).

Colours are sRGB-encoded [1] in [0, 1], shape (R, C, 3), image row 0 at the top; data textures
are linear [1]. The exporters (:mod:`decaysim.io.export`) quantise and store them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from decaysim.optics.appearance.skin import FIELDS, SkinAppearance
from decaysim.optics.colour import srgb_encode

# Matplotlib colour map of false-colour bakes (perceptually uniform, sRGB encoded): dark blue
# (low) - green - yellow (high), linear in the field between the range's ends.
FALSE_COLOUR_MAP = "viridis"


def skin_colour(
    textures: Mapping[str, np.ndarray], appearance: SkinAppearance
) -> np.ndarray | None:
    """sRGB-encoded skin albedo [1], shape (R, C, 3), of a step's field textures (name -> (R, C)
    image): the linear-sRGB :meth:`SkinAppearance.albedo` clipped to [0, 1] as the renderer
    uses it, then sRGB-encoded. None when the textures hold none of the skin
    :data:`~decaysim.optics.appearance.skin.FIELDS` (nothing changes the skin's colour)."""
    if not any(name in textures for name in FIELDS):
        return None
    return srgb_encode(np.clip(appearance.albedo(dict(textures)), 0.0, 1.0))


def field_data(textures: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The skin chromophore fields of ``textures`` as data textures: name (in
    :data:`~decaysim.optics.appearance.skin.FIELDS`, all fractions [1]) -> (R, C) values
    clipped to [0, 1]."""
    return {
        name: np.clip(np.asarray(textures[name], dtype=np.float64), 0.0, 1.0)
        for name in FIELDS
        if name in textures
    }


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
    return srgb_encode(np.clip(albedo, 0.0, 1.0))
