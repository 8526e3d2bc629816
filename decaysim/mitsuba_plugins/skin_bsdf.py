"""Mitsuba BSDF ``skin``: rough dielectric (sebum) coat over the two-layer spectral skin base.

Import after the variant is set (``decaysim.backend.mitsuba``); importing registers the plugin.

Model: specular lobe = GGX microfacet reflection (Walter et al. 2007, visible-normal sampling) with
dielectric Fresnel of index ``eta``; base = the subsurface reflectance ``A`` of the adding-doubling
skin model (:func:`decaysim.skin_optics.skin_rt`, total minus the Fresnel specular part, normal
incidence), redistributed as ``f_d = A (1 - F(mu_i)) (1 - F(mu_o)) / (pi (1 - F(1)) (1 - F_avg))``
(reciprocal; its directional albedo is ``A (1 - F(mu_i)) / (1 - F(1))``), ``F_avg`` the
cosine-weighted hemispherical Fresnel average. The coat's roughness does not redistribute the base
(as Mitsuba's ``roughplastic`` without tables). ``albedo`` is any Mitsuba texture: use
:func:`albedo_texture` to build it from a :class:`~decaysim.skin_optics.SkinState` — a regular
spectrum in spectral variants (evaluated at ``si.wavelengths``), linear sRGB in RGB variants
(the same spectrum integrated against colour-science's CIE 1931 CMFs under D65).
Parameters (traverse): ``albedo.*``, ``alpha`` [-] (GGX roughness), ``eta`` [-]; the scalars are
kept opaque so that changing them does not recompile kernels (DESIGN 6).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from decaysim.skin_optics import TISSUE_INDEX, SkinState, fresnel, reflectance_to_xyz, skin_rt

SPECTRUM_NM = (380.0, 780.0, 5.0)  # grid of the tabulated albedo spectrum [nm]


def subsurface_albedo(state: SkinState, wl) -> np.ndarray:
    """Diffusely re-emitted reflectance [-] (total minus Fresnel specular), normal incidence."""
    return skin_rt(state, wl).r_collimated - fresnel(1.0, 1.0, TISSUE_INDEX)


def spectrum_to_rgb(reflectance, wl) -> np.ndarray:
    """Linear sRGB [-] of reflectance spectra [-] (..., len(wl)) under D65, ``wl`` [nm].

    CIE 1931 2-degree CMFs and D65 from colour-science (:func:`reflectance_to_xyz`).
    """
    import colour

    white = colour.XYZ_to_xy(reflectance_to_xyz(np.ones(np.shape(wl)), wl))
    return colour.XYZ_to_RGB(reflectance_to_xyz(reflectance, wl), "sRGB", illuminant=white,
                             chromatic_adaptation_transform=None, apply_cctf_encoding=False)


def albedo_rgb(state: SkinState) -> np.ndarray:
    """Linear sRGB [-] of :func:`subsurface_albedo` (shape ``state.shape + (3,)``)."""
    wl = np.arange(SPECTRUM_NM[0], SPECTRUM_NM[1] + 1e-9, SPECTRUM_NM[2])
    return spectrum_to_rgb(subsurface_albedo(state, wl), wl)


def albedo_texture(state: SkinState) -> dict:
    """Mitsuba texture dict of a single state's base albedo for the active variant."""
    if mi.is_spectral:
        wl = np.arange(SPECTRUM_NM[0], SPECTRUM_NM[1] + 1e-9, SPECTRUM_NM[2])
        values = subsurface_albedo(state, wl)
        return {"type": "regular", "wavelength_min": SPECTRUM_NM[0],
                "wavelength_max": SPECTRUM_NM[1], "values": ", ".join(f"{v:.6f}" for v in values)}
    return {"type": "rgb", "value": [float(v) for v in np.clip(albedo_rgb(state), 0.0, 1.0)]}


def fresnel_average(eta: float) -> float:
    """Cosine-weighted hemispherical mean [-] of the external Fresnel reflectance, index ``eta``."""
    mu = (np.arange(4096) + 0.5) / 4096
    return float(np.sum(2.0 * mu * fresnel(mu, 1.0, eta)) / 4096)


class SkinBSDF(mi.BSDF):
    """Rough dielectric coat over a diffusing two-layer skin base (see module docstring)."""

    def __init__(self, props):
        super().__init__(props)
        self.albedo = props.get_texture("albedo", 0.5)
        self.alpha = mi.Float(props.get("alpha", 0.3))
        self.eta = mi.Float(props.get("eta", TISSUE_INDEX))
        self.parameters_changed()
        glossy = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
        diffuse = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
        self.m_components = [glossy, diffuse]
        self.m_flags = glossy | diffuse

    def parameters_changed(self, keys=None):
        eta = float(dr.slice(self.eta))
        self.f_avg = mi.Float(fresnel_average(eta))
        self.f_normal = mi.Float(((eta - 1.0) / (eta + 1.0)) ** 2)
        dr.make_opaque(self.alpha, self.eta, self.f_avg, self.f_normal)

    def traverse(self, callback):
        callback.put("albedo", self.albedo, mi.ParamFlags.Differentiable)
        callback.put("alpha", self.alpha, mi.ParamFlags.NonDifferentiable)
        callback.put("eta", self.eta, mi.ParamFlags.NonDifferentiable)

    def _spec_probability(self, cos_i):
        return dr.clip(mi.fresnel(cos_i, self.eta)[0], 0.2, 0.9)

    def eval_pdf(self, ctx, si, wo, active=True):
        cos_i = mi.Frame3f.cos_theta(si.wi)
        cos_o = mi.Frame3f.cos_theta(wo)
        active = active & (cos_i > 0) & (cos_o > 0)
        distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, self.alpha, True)
        m = dr.normalize(si.wi + wo)
        spec = (mi.fresnel(dr.dot(si.wi, m), self.eta)[0] * distr.eval(m)
                * distr.G(si.wi, wo, m) / (4.0 * cos_i))
        weight = ((1.0 - mi.fresnel(cos_i, self.eta)[0]) * (1.0 - mi.fresnel(cos_o, self.eta)[0])
                  / (dr.pi * (1.0 - self.f_normal) * (1.0 - self.f_avg)))
        value = mi.Spectrum(spec) + self.albedo.eval(si, active) * weight * cos_o
        p = self._spec_probability(cos_i)
        pdf = (p * distr.pdf(si.wi, m) / (4.0 * dr.abs(dr.dot(wo, m)))
               + (1.0 - p) * cos_o * dr.inv_pi)
        return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return self.eval_pdf(ctx, si, wo, active)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self.eval_pdf(ctx, si, wo, active)[1]

    def sample(self, ctx, si, sample1, sample2, active=True):
        cos_i = mi.Frame3f.cos_theta(si.wi)
        active = active & (cos_i > 0)
        pick_spec = sample1 < self._spec_probability(cos_i)
        distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, self.alpha, True)
        m = distr.sample(si.wi, sample2)[0]
        wo = dr.select(pick_spec, mi.reflect(si.wi, m),
                       mi.warp.square_to_cosine_hemisphere(sample2))
        bs = mi.BSDFSample3f()
        bs.wo = wo
        bs.eta = 1.0
        bs.sampled_component = dr.select(pick_spec, mi.UInt32(0), mi.UInt32(1))
        bs.sampled_type = dr.select(pick_spec, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                    mi.UInt32(+mi.BSDFFlags.DiffuseReflection))
        value, pdf = self.eval_pdf(ctx, si, wo, active)
        bs.pdf = pdf
        active = active & (pdf > 0)
        return bs, dr.select(active, value / pdf, 0.0)

    def to_string(self):
        return f"SkinBSDF[alpha={self.alpha}, eta={self.eta}, albedo={self.albedo}]"


mi.register_bsdf("skin", lambda props: SkinBSDF(props))
