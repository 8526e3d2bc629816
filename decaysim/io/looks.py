"""What the exporters share: playback time, output names and the textures of each exported step.

Per exported step (:func:`step_looks`) a base-colour PNG (sRGB, 8 bit) and one data PNG per skin
chromophore field (linear 16-bit grey, :func:`decaysim.optics.appearance.base_colour.field_data`).
The base colour is, by default, the skin albedo the renderer draws for that step
(:func:`~decaysim.optics.appearance.base_colour.skin_colour`); ``field`` bakes one field in false
colour instead (one range over all exported steps, so colours compare across steps), and
``albedo`` (a linear sRGB array or a PNG) replaces it on every step. Texture image row 0 is
``v = 1`` (the top), as in :class:`decaysim.core.body.TextureOperator`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from decaysim.core.units import DAY
from decaysim.io.images import PNG_SIGNATURE, png_bytes
from decaysim.io.run_folder import RunFolder, Stage
from decaysim.optics.appearance.base_colour import (
    FALSE_COLOUR_MAP,
    albedo_colour,
    false_colour,
    field_data,
    skin_colour,
)
from decaysim.optics.colour import srgb_encode

# Surface look without the spectral skin model (shared with Mitsuba's principled BSDF).
SKIN_ROUGHNESS = 0.45
SKIN_SPECULAR = 0.35
FIELD_BITS = 16
"""Bit depth of the chromophore data textures."""


def playback_time(time_s, seconds_per_day: float) -> np.ndarray:
    """Playback time [s] of simulated times ``time_s`` [s] at ``seconds_per_day`` [s/day]."""
    if not seconds_per_day > 0:
        raise ValueError(
            f"seconds_per_day = {seconds_per_day}: must be > 0 [s of playback per day]"
        )
    return np.asarray(time_s, dtype=np.float64) / DAY * seconds_per_day


def output_path(path, suffixes: tuple[str, ...], what: str) -> Path:
    """``path`` as a Path; ValueError unless it ends in one of ``suffixes``."""
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"{path}: a {what} file name must end in {' or '.join(suffixes)}")
    return path


@dataclass(frozen=True)
class StepLook:
    """The textures of one exported step: ``base_colour`` (sRGB PNG bytes or None) and
    ``fields`` (name -> linear 16-bit grey PNG bytes of the chromophore field)."""

    base_colour: bytes | None
    fields: dict


@dataclass(frozen=True)
class Looks:
    """The textures of the exported steps, in step order, and how the base colours were made
    (``source``, JSON-ready)."""

    steps: list
    source: dict

    @property
    def has_base_colour(self) -> bool:
        return any(look.base_colour is not None for look in self.steps)


def step_looks(
    run: RunFolder,
    stages: list[Stage],
    *,
    field: str | None = None,
    albedo=None,
    field_range: tuple[float, float] | None = None,
) -> Looks | None:
    """The textures of ``stages`` (module docstring), or None when the skin has no UVs.

    ``albedo``: an (R, C, 3) linear sRGB reflectance array in [0, 1] or the path of a PNG (used
    as is). ``field``: a field texture of the steps baked in
    :data:`~decaysim.optics.appearance.base_colour.FALSE_COLOUR_MAP`, linear from
    ``field_range`` [field units] (default: its minimum and maximum over the steps). ValueError
    when a texture is asked for and the run has no UVs, or a step lacks ``field``.
    """
    if not run.body.skin.has_uv:
        if albedo is not None or field is not None:
            raise ValueError(f"{run.path}: the body's skin has no UVs, cannot export a texture")
        return None
    textures = [stage.textures() for stage in stages]
    fields = [
        {name: png_bytes(image, bits=FIELD_BITS) for name, image in field_data(t).items()}
        for t in textures
    ]
    if albedo is not None:
        if isinstance(albedo, (str, os.PathLike)):
            png = Path(albedo).read_bytes()
            if not png.startswith(PNG_SIGNATURE):
                raise ValueError(f"{albedo}: not a PNG file")
            source = {"albedo": str(albedo)}
        else:
            png = png_bytes(albedo_colour(albedo))
            source = {"albedo": "linear sRGB array, sRGB encoded"}
        colours = [png] * len(stages)
    elif field is not None:
        for stage, t in zip(stages, textures):
            if field not in t:
                raise ValueError(
                    f"{run.path}: step {stage.step} has no texture field {field!r}; it has: "
                    + (", ".join(sorted(t)) or "no textures")
                )
        if field_range is None:
            field_range = (
                min(float(t[field].min()) for t in textures),
                max(float(t[field].max()) for t in textures),
            )
        colours = [png_bytes(false_colour(t[field], field_range)[0]) for t in textures]
        source = {"field": field, "range": list(field_range), "colour_map": FALSE_COLOUR_MAP}
    else:
        colours = _skin_colours(textures)
        source = {"skin_albedo": "SkinAppearance().albedo of each step, as rendered, sRGB"}
    return Looks([StepLook(c, f) for c, f in zip(colours, fields)], source)


def _skin_colours(textures: list[dict]) -> list:
    """Per step the PNG of :func:`skin_colour`; steps without skin fields get the base skin's
    colour (the renderer's albedo of no fields), all None when no step has any."""
    from decaysim.optics.appearance.skin import SkinAppearance

    appearance = SkinAppearance()
    colours = [skin_colour(t, appearance) for t in textures]
    shapes = {c.shape for c in colours if c is not None}
    if not shapes:
        return [None] * len(textures)
    base = srgb_encode(np.clip(appearance.albedo({}), 0.0, 1.0))
    shape = next(iter(shapes))
    return [png_bytes(np.broadcast_to(base, shape) if c is None else c) for c in colours]


def subsurface_radius_m(stage: Stage, appearance) -> np.ndarray:
    """Subsurface radius [m] per linear-sRGB channel, shape (3,), of a step's skin for DCC
    materials (UsdPreviewSurface's ``subsurface_*`` inputs, Blender's Principled BSDF).

    Renderers with a Christensen-Burley profile (Cycles, MaterialX ``standard_surface``
    conventions) take a mean-free-path "radius" ``r`` and set the profile width ``d = r /
    (1.85 - A + 7 |A - 0.8|^3)`` (Christensen & Burley 2015, eq. 5) from the colour ``A``; the
    radius here is the one that gives the Burley width fitted to the skin model's dermis
    (:func:`decaysim.optics.appearance.medium.subsurface_radius`; the film render itself uses
    the tabulated Monte Carlo profile, which Burley's shape approximates) at the
    step's albedo ``A`` (``appearance``: a :class:`~decaysim.optics.appearance.skin.
    SkinAppearance`), averaged over the texture (the base skin without textures).
    """
    from decaysim.optics.appearance.medium import subsurface_radius

    textures = stage.textures()
    d = np.asarray(subsurface_radius(appearance, textures), float).reshape(-1, 3)  # [mm]
    albedo = np.clip(np.asarray(appearance.albedo(textures), float), 0.0, 1.0).reshape(-1, 3)
    scaling = 1.85 - albedo + 7.0 * np.abs(albedo - 0.8) ** 3
    return (d * scaling).mean(axis=0) * 1e-3
