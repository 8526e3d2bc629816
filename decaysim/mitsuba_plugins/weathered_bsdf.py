"""Mitsuba BSDF ``weathered``: base material, dry deposits and a wet film mixed by textures.

Registered on import, after ``mi.set_variant`` (``decaysim.core.backend.mitsuba`` reloads this
module per variant). A stochastic mix of three lobes weighted per shading point by the
textures (F17 4.4): the base material (rough metal, or a rough dielectric coat over a diffuse
base colour) with weight ``(1 - coverage)(1 - wet)``, the dry deposits (rust, moss, dirt:
diffuse) with ``coverage (1 - wet)``, and a wet film (smooth water coat, n = 1.33, over the
darkened weathered colour) with ``wet``. It only reads textures: the maps come from
:func:`decaysim.optics.appearance.weathering.weathering_maps`, the dict (wrapped in a
``normalmap`` for the deposits' relief) from :func:`decaysim.render.scene.weathered_bsdf`.

============  ========  ==================================================================
Parameter     Type      Description
============  ========  ==================================================================
base          string    ``metal`` (rough iron conductor; default) or anything else for a
                        rough dielectric coat (``int_ior`` 1.5) over ``base_colour``
alpha         float     GGX roughness of the base lobe [1] (default 0.3)
base_colour   texture   diffuse colour under the dielectric coat [1], linear RGB (required;
                        unused by ``metal``)
deposit       texture   colour of the dry deposits [1], linear RGB (eq. 4.14)
wet_colour    texture   diffuse colour under the wet film [1], linear RGB
coverage      texture   deposit coverage ``1 - w_base`` [1] in [0, 1] (exposed by ``traverse``)
wetness       texture   wetness [1] in [0, 1] (exposed by ``traverse``)
============  ========  ==================================================================
"""

from __future__ import annotations

# complex index of refraction of iron at the linear sRGB primaries (~610, 550, 465 nm; Johnson &
# Christy 1974), for RGB variants (spectral IOR files are not shipped with the pip wheels)
IRON_ETA = [2.90, 2.92, 2.65]
IRON_K = [3.13, 2.95, 2.81]


def _register():
    """Define and register the plugin class for the active variant (import after
    ``decaysim.core.backend.mitsuba`` has set it; the backend reloads this module per variant)."""
    import drjit as dr
    import mitsuba as mi

    class WeatheredBSDF(mi.BSDF):
        """Base / dry deposit / wet film mixture driven by atlas textures (see module docstring)."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            alpha = props.get("alpha", 0.3)
            colour = props["base_colour"]
            if props.get("base", "metal") == "metal":
                self.base = mi.load_dict(
                    {
                        "type": "roughconductor",
                        "alpha": alpha,
                        "eta": {"type": "rgb", "value": IRON_ETA},
                        "k": {"type": "rgb", "value": IRON_K},
                    }
                )
            else:
                self.base = mi.load_dict(
                    {
                        "type": "roughplastic",
                        "alpha": alpha,
                        "int_ior": 1.5,
                        "diffuse_reflectance": colour,
                    }
                )
            self.dry = mi.load_dict({"type": "diffuse", "reflectance": props["deposit"]})
            self.wet = mi.load_dict(
                {
                    "type": "roughplastic",
                    "alpha": 0.05,
                    "int_ior": 1.33,
                    "diffuse_reflectance": props["wet_colour"],
                }
            )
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
            width = dr.select(
                choice == 0, weights[0], dr.select(choice == 1, weights[1], weights[2])
            )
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
