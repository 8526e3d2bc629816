"""Mitsuba BSDF ``skin``: rough dielectric (sebum) coat over the two-layer spectral skin base.

Import after the variant is set (``decaysim.core.backend.mitsuba``); importing registers the plugin.

Model: specular lobe = GGX microfacet reflection (Walter et al. 2007, visible-normal sampling) with
dielectric Fresnel of index ``eta``; base lobe ``f_d = a (1 - F(mu_i)) (1 - F(mu_o)) / (pi (1 -
F_avg))`` with ``F_avg`` the cosine-weighted hemispherical Fresnel average (reciprocal; its
directional albedo is ``a (1 - F(mu_i))``). ``a`` [-] in [0, 1] is the base albedo below the coat:
:func:`~decaysim.optics.appearance.skin.base_albedo` sets it to the adding-doubling model's
subsurface reflectance ``A`` (:func:`decaysim.optics.skin_optics.skin_rt`, total minus the Fresnel
specular part, normal incidence) divided by ``1 - F(1)`` at the tissue index, so that with
``eta`` = 1.4 the BSDF's diffuse albedo at normal incidence is exactly ``A``. Energy: the GGX
lobe reflects at most ``F(mu_i)`` (Smith shadowing only removes energy), so the directional
albedo is ``<= 1`` for every ``a <= 1`` (white-furnace test). The coat's roughness does not
redistribute the base (as Mitsuba's ``roughplastic`` without tables). ``albedo`` is any Mitsuba
texture: :func:`decaysim.render.scene.albedo_texture` builds it from a
:class:`~decaysim.optics.skin_optics.SkinState` — a regular spectrum in spectral variants
(evaluated at ``si.wavelengths``), linear sRGB in RGB variants (the same spectrum integrated
against colour-science's CIE 1931 CMFs under D65).

=============  ===========  ========================================================
Parameter      Unit         Meaning (all exposed by ``traverse``)
=============  ===========  ========================================================
albedo         [-], [0, 1]  base albedo texture ``a`` (spectral or RGB), differentiable
alpha          [-]          GGX roughness of the sebum coat (about 0.2-0.5 for skin)
eta            [-]          refractive index of the coat (sebum/oil 1.4-1.55)
basis_count    [-]          optional number K of basis spectra (default 0)
basis_k        [-]          spectrum k < K (non-negative, as Mitsuba spectra must be); the
                            albedo becomes ``clip(albedo + sum_k coefficient_k (basis_k -
                            basis_shift_k), 0, 1)``
                            (:func:`~decaysim.render.scene.basis_albedo`)
basis_shift_k  [-]          scalar offset of ``basis_k`` (default 0)
coefficient_k  [-]          1-channel texture weighting ``basis_k``
diffuse        bool         include the base lobe (default true); false leaves only the coat,
                            for the film integrator (:mod:`~decaysim.mitsuba_plugins.subsurface`),
                            which renders the light below the coat by subsurface transport
=============  ===========  ========================================================

The scalars are kept opaque so that changing them does not recompile kernels (DESIGN 6).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from decaysim.optics.skin_optics import TISSUE_INDEX, fresnel_average


class SkinBSDF(mi.BSDF):
    """Rough dielectric coat over a diffusing two-layer skin base (see module docstring)."""

    def __init__(self, props):
        super().__init__(props)
        self.albedo = props.get_texture("albedo", 0.5)
        count = props.get("basis_count", 0)
        self.basis = [props.get_texture(f"basis_{k}") for k in range(count)]
        self.coefficients = [props.get_texture(f"coefficient_{k}") for k in range(count)]
        self.basis_shift = [mi.Float(props.get(f"basis_shift_{k}", 0.0)) for k in range(count)]
        self.alpha = mi.Float(props.get("alpha", 0.3))
        self.eta = mi.Float(props.get("eta", TISSUE_INDEX))
        self.diffuse = bool(props.get("diffuse", True))
        self.parameters_changed()
        glossy = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
        diffuse = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
        self.m_components = [glossy, diffuse] if self.diffuse else [glossy]
        self.m_flags = glossy | diffuse if self.diffuse else glossy

    def parameters_changed(self, keys=None):
        eta = float(dr.slice(self.eta))
        self.f_avg = mi.Float(fresnel_average(eta))
        dr.make_opaque(self.alpha, self.eta, self.f_avg, *self.basis_shift)

    def traverse(self, callback):
        callback.put("albedo", self.albedo, mi.ParamFlags.Differentiable)
        for k, (basis, coefficient) in enumerate(zip(self.basis, self.coefficients)):
            callback.put(f"basis_{k}", basis, mi.ParamFlags.Differentiable)
            callback.put(f"coefficient_{k}", coefficient, mi.ParamFlags.Differentiable)
            callback.put(f"basis_shift_{k}", self.basis_shift[k], mi.ParamFlags.NonDifferentiable)
        callback.put("alpha", self.alpha, mi.ParamFlags.NonDifferentiable)
        callback.put("eta", self.eta, mi.ParamFlags.NonDifferentiable)

    def _albedo(self, si, active):
        """Base albedo ``a`` [-] at ``si`` (``albedo`` plus the optional basis expansion)."""
        if not self.basis:
            return self.albedo.eval(si, active)
        value = self.albedo.eval(si, active)
        for basis, shift, coefficient in zip(self.basis, self.basis_shift, self.coefficients):
            value += coefficient.eval_1(si, active) * (basis.eval(si, active) - shift)
        return dr.clip(value, 0.0, 1.0)

    def _spec_probability(self, cos_i):
        if not self.diffuse:
            return mi.Float(1.0)
        return dr.clip(mi.fresnel(cos_i, self.eta)[0], 0.2, 0.9)

    def eval_pdf(self, ctx, si, wo, active=True):
        cos_i = mi.Frame3f.cos_theta(si.wi)
        cos_o = mi.Frame3f.cos_theta(wo)
        active = active & (cos_i > 0) & (cos_o > 0)
        distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, self.alpha, True)
        m = dr.normalize(si.wi + wo)
        spec = (
            mi.fresnel(dr.dot(si.wi, m), self.eta)[0]
            * distr.eval(m)
            * distr.G(si.wi, wo, m)
            / (4.0 * cos_i)
        )
        weight = (
            (1.0 - mi.fresnel(cos_i, self.eta)[0])
            * (1.0 - mi.fresnel(cos_o, self.eta)[0])
            / (dr.pi * (1.0 - self.f_avg))
        )
        value = mi.Spectrum(spec)
        if self.diffuse:
            value += self._albedo(si, active) * weight * cos_o
        p = self._spec_probability(cos_i)
        pdf = (
            p * distr.pdf(si.wi, m) / (4.0 * dr.abs(dr.dot(wo, m))) + (1.0 - p) * cos_o * dr.inv_pi
        )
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
        wo = dr.select(
            pick_spec, mi.reflect(si.wi, m), mi.warp.square_to_cosine_hemisphere(sample2)
        )
        bs = mi.BSDFSample3f()
        bs.wo = wo
        bs.eta = 1.0
        bs.sampled_component = dr.select(pick_spec, mi.UInt32(0), mi.UInt32(1))
        bs.sampled_type = dr.select(
            pick_spec,
            mi.UInt32(+mi.BSDFFlags.GlossyReflection),
            mi.UInt32(+mi.BSDFFlags.DiffuseReflection),
        )
        value, pdf = self.eval_pdf(ctx, si, wo, active)
        bs.pdf = pdf
        active = active & (pdf > 0)
        return bs, dr.select(active, value / pdf, 0.0)

    def to_string(self):
        return f"SkinBSDF[alpha={self.alpha}, eta={self.eta}, albedo={self.albedo}]"


mi.register_bsdf("skin", lambda props: SkinBSDF(props))
