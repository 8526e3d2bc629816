"""Rendering of weathered surfaces from a material atlas (F17 4.4) and the ``weathered`` BSDF.

:func:`weathering_maps` turns atlas channels into render textures: the weathered colour by
normalised blending (eqs. 4.14-4.15), the deposit coverage ``1 - w_base``, a wetness map and a
tangent-space normal map from a material height field. Erratum: eq. 4.14 sums ``w_i c_i`` over
the deposit channels without dividing by their total weight, which darkens 4.15 twice (by
``w_i`` and by ``1 - w_j``); here ``c_deposit = sum_i w_i c_i / sum_i w_i``.

The BSDF (registered as ``weathered`` on import, after ``mi.set_variant``) is a stochastic mix of
three lobes weighted per shading point by the textures: the base material (rough metal, or a
rough dielectric coat over a diffuse base colour) with weight ``(1 - coverage)(1 - wet)``, the dry
deposits (rust, moss, dirt: diffuse) with ``coverage (1 - wet)``, and a wet film (smooth water
coat, n = 1.33, over the darkened weathered colour) with ``wet``. It only reads textures.
"""

from __future__ import annotations

import numpy as np

from decaysim.core.atlas import MaterialAtlas

# linear sRGB reflectances of deposits (rust: Fe2O3 brown; moss: dark green; dirt: soil brown)
DEFAULT_COLOURS = {"rust": (0.30, 0.09, 0.03), "moss": (0.07, 0.16, 0.03), "dirt": (0.20, 0.15, 0.10),
                   "mud": (0.16, 0.12, 0.08), "soot": (0.03, 0.03, 0.03)}
WET_DARKENING = 0.55
"""Albedo factor of a fully wet diffuse surface (wet soil/rust darken to ~0.4-0.6, Lekner & Dorf 1988)."""
BASE_TYPES = ("metal", "dielectric")
# complex index of refraction of iron at the linear sRGB primaries (~610, 550, 465 nm; Johnson &
# Christy 1974), for RGB variants (spectral IOR files are not shipped with the pip wheels)
IRON_ETA = [2.90, 2.92, 2.65]
IRON_K = [3.13, 2.95, 2.81]


def weathering_maps(atlas: MaterialAtlas, render: dict | None = None,
                    base_colour: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Render textures of an atlas (all (R, R[, 3]) float arrays, row 0 at the top of the texture).

    ``render`` keys (all optional): ``base_channel`` (the original material, e.g. "metal"; default
    none, then ``base_amount`` [kg/m^2] of the original material is assumed everywhere, default
    1), ``colours`` {channel: [r, g, b]} (deposit colours, defaults for rust/moss/dirt),
    ``wet_channel`` (default "water" if present), ``wet_density`` (density of full wetness
    [kg/m^2], default 0.05), ``height`` {channel: relief per density [m per kg/m^2]}.
    ``base_colour`` is an (R, R, 3) original colour map or an (3,) colour (default grey 0.5).

    Returns ``albedo`` (weathered colour, eq. 4.15), ``deposit`` (deposit colour, eq. 4.14),
    ``coverage`` (1 - w_base), ``wetness`` in [0, 1] and ``normal`` (tangent-space unit normals).
    """
    render = dict(render or {})
    R = atlas.resolution
    m = np.maximum(atlas.data, 0.0)
    base_channel = render.get("base_channel")
    wet_channel = render.get("wet_channel", "water" if "water" in atlas.channels else None)
    colours = {**DEFAULT_COLOURS, **render.get("colours", {})}
    deposit_channels = [i for i, c in enumerate(atlas.channels)
                        if c != base_channel and c != wet_channel and c in colours]
    base = m[atlas.index(base_channel)] if base_channel else np.full((R, R), float(render.get("base_amount", 1.0)))
    amount = m[deposit_channels].sum(0) if deposit_channels else np.zeros((R, R))
    total = base + amount
    w_base = np.where(total > 0, base / np.where(total > 0, total, 1.0), 1.0)
    deposit = np.zeros((R, R, 3))
    for i in deposit_channels:
        deposit += m[i][..., None] * np.asarray(colours[atlas.channels[i]], float)
    deposit /= np.where(amount > 0, amount, 1.0)[..., None]                      # eq. 4.14 (normalised)
    original = np.broadcast_to(np.asarray(0.5 if base_colour is None else base_colour, float), (R, R, 3))
    albedo = np.maximum(w_base[..., None] * original + (1 - w_base[..., None]) * deposit, 0.0)  # 4.15
    wet = np.zeros((R, R))
    if wet_channel:
        wet = np.clip(m[atlas.index(wet_channel)] / float(render.get("wet_density", 0.05)), 0.0, 1.0)
    height = np.zeros((R, R))
    for name, scale in render.get("height", {}).items():
        height += float(scale) * m[atlas.index(name)]
    return {"albedo": atlas.padded(albedo), "deposit": atlas.padded(deposit),
            "coverage": atlas.padded(1.0 - w_base), "wetness": atlas.padded(wet),
            "normal": atlas.padded(_normal_map(atlas, height))}


def _normal_map(atlas: MaterialAtlas, height: np.ndarray) -> np.ndarray:
    """Tangent-space normals (x along +u, y along -v i.e. down the rows, z out) of a height field [m]."""
    R = atlas.resolution
    inside = atlas.texel_face >= 0
    texel_size = np.sqrt(np.where(inside, atlas.texel_area, np.inf))   # world size of a texel [m]
    h = atlas.padded(height, padding=2)
    gx = np.gradient(h, axis=1) / texel_size
    gy = np.gradient(h, axis=0) / texel_size
    n = np.stack([-np.where(inside, gx, 0.0), -np.where(inside, gy, 0.0), np.ones((R, R))], axis=2)
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def _texture(mi, image: np.ndarray) -> dict:
    image = np.ascontiguousarray(np.atleast_3d(image), dtype=np.float32)
    return {"type": "bitmap", "bitmap": mi.Bitmap(image), "raw": True, "filter_type": "bilinear"}


def weathered_bsdf(maps: dict[str, np.ndarray], base: str = "metal", base_colour=None,
                   roughness: float = 0.3) -> dict:
    """A Mitsuba dict for the ``weathered`` BSDF over :func:`weathering_maps` output.

    ``base`` is "metal" (rough iron conductor) or "dielectric" (rough coat over ``base_colour``:
    an (R, R, 3) map or an RGB triple, default the weathered albedo where nothing deposited).
    The deposits' relief (F17 4.15, the ``normal`` map) perturbs the shading normal through
    Mitsuba's ``normalmap`` BSDF (tangent frame: +u and down the rows, which is Mitsuba's
    +v for our (u, 1 - v) texture coordinates).
    """
    from decaysim.render.backend import mitsuba

    mi = mitsuba()
    if base not in BASE_TYPES:
        raise ValueError(f"base = {base!r}; allowed: {', '.join(BASE_TYPES)}")
    if base_colour is None:
        base_colour = maps["albedo"]
    colour = (_texture(mi, base_colour) if np.ndim(base_colour) == 3
              else {"type": "rgb", "value": [float(c) for c in base_colour]})
    wet_colour = maps["albedo"] * (1.0 - (1.0 - WET_DARKENING) * maps["wetness"][..., None])
    surface = {"type": "weathered", "base": base, "alpha": float(roughness),
               "base_colour": colour, "deposit": _texture(mi, maps["deposit"]),
               "wet_colour": _texture(mi, wet_colour), "coverage": _texture(mi, maps["coverage"]),
               "wetness": _texture(mi, maps["wetness"])}
    return {"type": "normalmap", "normalmap": _texture(mi, 0.5 * maps["normal"] + 0.5), "bsdf": surface}


def _register():
    """Define and register the plugin class for the active variant (import after
    ``decaysim.backend.mitsuba`` has set it; the backend reloads this module per variant)."""
    import drjit as dr
    import mitsuba as mi

    class WeatheredBSDF(mi.BSDF):
        """Base / dry deposit / wet film mixture driven by atlas textures (see module docstring)."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            alpha = props.get("alpha", 0.3)
            colour = props["base_colour"]
            if props.get("base", "metal") == "metal":
                self.base = mi.load_dict({"type": "roughconductor", "alpha": alpha,
                                          "eta": {"type": "rgb", "value": IRON_ETA},
                                          "k": {"type": "rgb", "value": IRON_K}})
            else:
                self.base = mi.load_dict({"type": "roughplastic", "alpha": alpha, "int_ior": 1.5,
                                          "diffuse_reflectance": colour})
            self.dry = mi.load_dict({"type": "diffuse", "reflectance": props["deposit"]})
            self.wet = mi.load_dict({"type": "roughplastic", "alpha": 0.05, "int_ior": 1.33,
                                     "diffuse_reflectance": props["wet_colour"]})
            self.coverage = props["coverage"]
            self.wetness = props["wetness"]
            self.lobes = (self.base, self.dry, self.wet)
            flags = self.base.flags() | self.dry.flags() | self.wet.flags()
            self.m_flags = flags
            self.m_components = [flags]

        def _weights(self, si, active):
            cov = dr.clip(self.coverage.eval_1(si, active), 0.0, 1.0)
            wet = dr.clip(self.wetness.eval_1(si, active), 0.0, 1.0)
            return ((1.0 - cov) * (1.0 - wet), cov * (1.0 - wet), wet)

        def _mix(self, ctx, si, wo, active, weights):
            value, pdf = dr.zeros(mi.Spectrum), mi.Float(0.0)
            for w, lobe in zip(weights, self.lobes):
                v, p = lobe.eval_pdf(ctx, si, wo, active)
                value += w * v
                pdf += w * p
            return value, pdf

        def sample(self, ctx, si, sample1, sample2, active):
            weights = self._weights(si, active)
            c1 = weights[0]
            c2 = c1 + weights[1]
            choice = dr.select(sample1 < c1, 0, dr.select(sample1 < c2, 1, 2))
            lo = dr.select(choice == 0, 0.0, dr.select(choice == 1, c1, c2))
            width = dr.select(choice == 0, weights[0], dr.select(choice == 1, weights[1], weights[2]))
            s1 = dr.clip((sample1 - lo) / dr.maximum(width, 1e-8), 0.0, 0.99999994)
            bs = None
            for k, lobe in enumerate(self.lobes):
                bs_k, _ = lobe.sample(ctx, si, s1, sample2, active & (choice == k))
                bs = bs_k if bs is None else dr.select(choice == k, bs_k, bs)
            value, pdf = self._mix(ctx, si, bs.wo, active, weights)
            bs.pdf = pdf
            ok = active & (pdf > 0) & (mi.Frame3f.cos_theta(bs.wo) > 0)
            return bs, dr.select(ok, value / dr.maximum(pdf, 1e-12), 0.0)

        def eval(self, ctx, si, wo, active):
            return self._mix(ctx, si, wo, active, self._weights(si, active))[0]

        def pdf(self, ctx, si, wo, active):
            return self._mix(ctx, si, wo, active, self._weights(si, active))[1]

        def eval_pdf(self, ctx, si, wo, active):
            return self._mix(ctx, si, wo, active, self._weights(si, active))

        def traverse(self, callback):
            callback.put("coverage", self.coverage, mi.ParamFlags.Differentiable)
            callback.put("wetness", self.wetness, mi.ParamFlags.Differentiable)

        def to_string(self):
            return "WeatheredBSDF[]"

    mi.register_bsdf("weathered", lambda props: WeatheredBSDF(props))
    return WeatheredBSDF


WeatheredBSDF = _register()
