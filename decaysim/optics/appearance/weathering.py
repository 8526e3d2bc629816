"""Weathering appearance: material atlas channels -> colour, coverage, wetness and relief maps.

:func:`weathering_maps` turns atlas channels into render textures (F17 4.4): the weathered
colour by normalised blending (eqs. 4.14-4.15), the deposit coverage ``1 - w_base``, a wetness
map and a tangent-space normal map from a material height field. Erratum: eq. 4.14 sums
``w_i c_i`` over the deposit channels without dividing by their total weight, which darkens
4.15 twice (by ``w_i`` and by ``1 - w_j``); here ``c_deposit = sum_i w_i c_i / sum_i w_i``.
The ``weathered`` BSDF (:mod:`decaysim.mitsuba_plugins.weathered_bsdf`) renders these maps.
"""

from __future__ import annotations

import numpy as np

from decaysim.core.atlas import MaterialAtlas

# linear sRGB reflectances of deposits (rust: Fe2O3 brown; moss: dark green; dirt: soil brown)
DEFAULT_COLOURS = {
    "rust": (0.30, 0.09, 0.03),
    "moss": (0.07, 0.16, 0.03),
    "dirt": (0.20, 0.15, 0.10),
    "mud": (0.16, 0.12, 0.08),
    "soot": (0.03, 0.03, 0.03),
}
WET_DARKENING = 0.55
"""Albedo factor [1] of a fully wet diffuse surface (wet soil/rust darken to ~0.4-0.6, Lekner &
Dorf 1988)."""


def weathering_maps(
    atlas: MaterialAtlas, render: dict | None = None, base_colour: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Render textures of an atlas ([1], shape (R, R) or (R, R, 3); row 0 at the top).

    ``render`` keys (all optional): ``base_channel`` (the original material, e.g. "metal"; default
    none, then ``base_amount`` [kg/m^2] of the original material is assumed everywhere, default
    1), ``colours`` {channel: [r, g, b]} (deposit colours, defaults for rust/moss/dirt),
    ``wet_channel`` (default "water" if present), ``wet_density`` (density of full wetness
    [kg/m^2], default 0.05), ``height`` {channel: relief per density [m per kg/m^2]}.
    ``base_colour`` is an (R, R, 3) original colour map or an (3,) colour (default grey 0.5).

    Returns ``albedo`` (weathered colour, eq. 4.15), ``deposit`` (deposit colour, eq. 4.14),
    ``coverage`` (1 - w_base), ``wetness`` in [0, 1] and ``normal`` (tangent-space unit normals
    in the renderer's frame, see :func:`_normal_map`; files take :func:`normal_map_data`).
    """
    render = dict(render or {})
    R = atlas.resolution
    albedo, deposit, w_base, wet = _blend(atlas.data, atlas.channels, render, base_colour)
    m = np.maximum(atlas.data, 0.0)
    height = np.zeros((R, R))
    for name, scale in render.get("height", {}).items():
        height += float(scale) * m[atlas.index(name)]
    return {
        "albedo": atlas.padded(albedo),
        "deposit": atlas.padded(deposit),
        "coverage": atlas.padded(1.0 - w_base),
        "wetness": atlas.padded(wet),
        "normal": atlas.padded(_normal_map(atlas, height)),
    }


def _blend(data, channels, render: dict, base_colour):
    """Eqs. 4.14-4.15 on (C, R, R) densities [kg/m^2] of ``channels``: (albedo (R, R, 3),
    deposit colour (R, R, 3), base weight (R, R), wetness (R, R)), unpadded (see
    :func:`weathering_maps` for the ``render`` keys)."""
    channels = list(channels)
    R = data.shape[-1]
    m = np.maximum(np.asarray(data, float), 0.0)
    base_channel = render.get("base_channel")
    wet_channel = render.get("wet_channel", "water" if "water" in channels else None)
    colours = {**DEFAULT_COLOURS, **render.get("colours", {})}
    deposit_channels = [
        i for i, c in enumerate(channels) if c != base_channel and c != wet_channel and c in colours
    ]
    base = (
        m[channels.index(base_channel)]
        if base_channel
        else np.full((R, R), float(render.get("base_amount", 1.0)))
    )
    amount = m[deposit_channels].sum(0) if deposit_channels else np.zeros((R, R))
    total = base + amount
    w_base = np.where(total > 0, base / np.where(total > 0, total, 1.0), 1.0)
    deposit = np.zeros((R, R, 3))
    for i in deposit_channels:
        deposit += m[i][..., None] * np.asarray(colours[channels[i]], float)
    deposit /= np.where(amount > 0, amount, 1.0)[..., None]  # eq. 4.14 (normalised)
    original = np.broadcast_to(
        np.asarray(0.5 if base_colour is None else base_colour, float), (R, R, 3)
    )
    albedo = np.maximum(
        w_base[..., None] * original + (1 - w_base[..., None]) * deposit, 0.0
    )  # eq. 4.15
    wet = np.zeros((R, R))
    if wet_channel:
        wet = np.clip(m[channels.index(wet_channel)] / float(render.get("wet_density", 0.05)), 0, 1)
    return albedo, deposit, w_base, wet


def wet_albedo(albedo: np.ndarray, wetness: np.ndarray) -> np.ndarray:
    """Albedo [1], (R, R, 3), darkened by wetness [1], (R, R): ``a (1 - (1 - WET_DARKENING) w)``."""
    return albedo * (1.0 - (1.0 - WET_DARKENING) * np.asarray(wetness)[..., None])


SKIN_COVER_DENSITY = 0.01
"""Areal density [kg/m^2] of a deposit that covers half of the skin (the ``base_amount`` of
:func:`skin_weathering`): a film about 10 um thick at about 1000 kg/m^3, several scattering
lengths of soil or moss, so that it hides what is below (Lekner & Dorf 1988 treat wet soils as
optically thick at such depths)."""

WET_ROUGHNESS = 0.08
"""GGX roughness [1] of skin under a water film (a water surface is nearly smooth, alpha about
0.02-0.1; the dry sebum coat has 0.2-0.5)."""


def skin_weathering(
    channels: dict[str, np.ndarray],
    albedo: np.ndarray,
    roughness: float,
    render: dict | None = None,
) -> dict[str, np.ndarray]:
    """The weathering of a body's atlas on the skin's material (issue 13, texture inputs).

    ``channels``: atlas channel -> (R, R) density [kg/m^2] (``water`` wets, deposit channels
    with a colour in :data:`DEFAULT_COLOURS` or ``render["colours"]`` cover); ``albedo``: the
    skin's base albedo, (R, R, 3) linear sRGB [1]; ``roughness``: the dry coat's GGX alpha [1].
    ``render`` as in :func:`weathering_maps` (default ``base_amount`` :data:`SKIN_COVER_DENSITY`).
    Returns ``albedo`` (eq. 4.15 over the skin, then darkened where wet, :func:`wet_albedo`),
    ``roughness`` (R, R) (from the dry alpha to :data:`WET_ROUGHNESS` with the wetness),
    ``coverage`` and ``wetness`` (R, R) [1].
    """
    render = {"base_amount": SKIN_COVER_DENSITY, **(render or {})}
    names = list(channels)
    albedo = np.asarray(albedo, float)
    R = albedo.shape[0]
    if names:
        data = np.stack([np.asarray(channels[c], float) for c in names])
        if data.shape[1:] != albedo.shape[:2]:
            raise ValueError(
                f"skin_weathering: atlas channels of shape {data.shape[1:]} and an albedo of "
                f"{albedo.shape[:2]} texels; resample them to one resolution"
            )
    else:
        data = np.zeros((0, R, R))
    mixed, _, w_base, wet = _blend(data, names, render, albedo)
    return {
        "albedo": wet_albedo(mixed, wet),
        "roughness": roughness + (WET_ROUGHNESS - roughness) * wet,
        "coverage": 1.0 - w_base,
        "wetness": wet,
    }


def normal_map_data(normal: np.ndarray) -> np.ndarray:
    """The data values [1] in [0, 1], shape (R, R, 3), of a normal map file in the OpenGL
    convention (glTF 2.0 spec 3.9.3, Blender, USD): ``0.5 n + 0.5`` with x along +u and y along
    +v, i.e. towards the top of the image (green up), z out.

    ``normal``: :func:`weathering_maps`' ``normal`` (unit normals [1], shape (R, R, 3), y down
    the rows as Mitsuba's ``normalmap`` reads it); the y component flips. The values are data,
    not colours: they are written without the sRGB transfer function.
    """
    normal = np.asarray(normal, dtype=np.float64)
    return 0.5 * normal * np.array([1.0, -1.0, 1.0]) + 0.5


def _normal_map(atlas: MaterialAtlas, height: np.ndarray) -> np.ndarray:
    """Tangent-space unit normals [1], shape (R, R, 3) (x along +u, y along -v i.e. down the
    rows, z out: the tangent frame of Mitsuba's ``normalmap`` on our (u, 1 - v) texture
    coordinates), of a height field [m], shape (R, R)."""
    R = atlas.resolution
    inside = atlas.texel_face >= 0
    texel_size = np.sqrt(np.where(inside, atlas.texel_area, np.inf))  # world size of a texel [m]
    h = atlas.padded(height, padding=2)
    gx = np.gradient(h, axis=1) / texel_size
    gy = np.gradient(h, axis=0) / texel_size
    n = np.stack([-np.where(inside, gx, 0.0), -np.where(inside, gy, 0.0), np.ones((R, R))], axis=2)
    return n / np.linalg.norm(n, axis=2, keepdims=True)
