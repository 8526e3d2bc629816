"""Mitsuba BSDF ``epidermis``: a thin absorbing epidermis film on a dielectric skin surface.

Import after the variant is set (``decaysim.core.backend.mitsuba``); importing registers the plugin.
The interface of the volumetric skin (:mod:`decaysim.optics.appearance.medium`: the dermis as a
``skin_medium`` inside the skin mesh): the nested BSDF (a ``roughdielectric`` with the tissue
index) refracts, and light crossing the surface passes the epidermis once, with Beer-Lambert
transmittance ``exp(-tau(lambda) / |cos theta_t|)`` along the refracted direction inside
(``tau = mu_a,epi d_epi``, the optical depth at normal incidence; the epidermis of
:func:`decaysim.optics.skin_optics.skin_layers`). Reflected light is not attenuated (the
sebum/stratum corneum surface reflects). The film's scattering (reduced optical depth ~0.05 at
0.08 mm) is left to the dermis below. Spectral variants evaluate ``tau`` at the path's wavelengths
(clamped to the tables' 380-780 nm); RGB variants get an RGB ``tau``.

==============  ======  ===================================================================
Parameter       Unit    Meaning
==============  ======  ===================================================================
bsdf            -       nested dielectric BSDF (``roughdielectric``, ``dielectric``)
optical_depth   [-]     spectrum ``tau(lambda)`` of the film at normal incidence
==============  ======  ===================================================================
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from decaysim.optics.spectra import TABLE_RANGE_NM

# Shallowest refracted ray the film is crossed along [1]: bounds 1/|cos| at grazing angles.
MIN_COSINE = 0.05


class EpidermisBSDF(mi.BSDF):
    """Nested dielectric whose transmitted light is attenuated by the epidermis film."""

    def __init__(self, props):
        super().__init__(props)
        self.nested = props.get("bsdf")
        self.optical_depth = props.get_texture("optical_depth")
        self.m_components = [self.nested.flags(k) for k in range(self.nested.component_count())]
        self.m_flags = self.nested.flags()

    def _transmittance(self, si, wo, active):
        """Film transmittance [-] for the pair (si.wi, wo); 1 for reflection."""
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        transmitted = cos_i * cos_o < 0
        inside = dr.maximum(
            -dr.minimum(cos_i, cos_o), MIN_COSINE
        )  # the direction below the surface
        it = dr.zeros(mi.SurfaceInteraction3f)
        if mi.is_spectral:
            it.wavelengths = dr.clip(si.wavelengths, TABLE_RANGE_NM[0], TABLE_RANGE_NM[1])
        tau = self.optical_depth.eval(it, active & transmitted)
        return dr.select(transmitted, dr.exp(-tau / inside), 1.0)

    def sample(self, ctx, si, sample1, sample2, active=True):
        bs, weight = self.nested.sample(ctx, si, sample1, sample2, active)
        return bs, weight * self._transmittance(si, bs.wo, active)

    def eval(self, ctx, si, wo, active=True):
        return self.nested.eval(ctx, si, wo, active) * self._transmittance(si, wo, active)

    def pdf(self, ctx, si, wo, active=True):
        return self.nested.pdf(ctx, si, wo, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        value, pdf = self.nested.eval_pdf(ctx, si, wo, active)
        return value * self._transmittance(si, wo, active), pdf

    def traverse(self, callback):
        callback.put("bsdf", self.nested, mi.ParamFlags.Differentiable)
        callback.put("optical_depth", self.optical_depth, mi.ParamFlags.Differentiable)

    def to_string(self):
        return f"EpidermisBSDF[bsdf={self.nested}]"


mi.register_bsdf("epidermis", lambda props: EpidermisBSDF(props))
