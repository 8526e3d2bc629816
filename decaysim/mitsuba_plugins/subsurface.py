"""Mitsuba integrator ``skin_subsurface``: path tracing with subsurface light transport in the skin.

Import after the variant is set (``decaysim.core.backend.mitsuba``); importing registers the plugin.
The film path of the skin (DESIGN 4; :class:`decaysim.render.scene.FrameRenderer`, ``quality``
``film``): a unidirectional path tracer (next-event estimation with multiple importance sampling,
as Mitsuba's ``path``) in which light that crosses the coat of the skin shape travels sideways
below it before it leaves. The skin shape's BSDF is the ``skin`` coat without its base lobe
(``diffuse`` false); the base is replaced by a separable BSSRDF

    S(p_o, w_o; p_i, w_i) = a(p_i) (1 - F(mu_o)) P(|p_o - p_i|) (1 - F(mu_i)) / (pi (1 - F_avg)),

the preview BSDF's base lobe (:mod:`~decaysim.mitsuba_plugins.skin_bsdf`) spread over the surface
by a normalised radial profile ``P`` (integral over the plane = 1), so that on a flat,
homogeneous skin the film path reflects exactly the preview's, i.e. the adding-doubling model's,
diffuse albedo ``A`` (:func:`decaysim.optics.skin_optics.skin_rt`) and only moves it sideways.
``P`` is the radial profile of a pencil beam on the dermis per colour channel, tabulated
(:func:`decaysim.optics.appearance.medium.profile_table`, derived by
``scripts/subsurface_profile_table.py`` from a white photon Monte Carlo of a half space, n = 1.4,
HG g = 0.85) in the reduced albedo ``a'`` and the radius in diffusion lengths ``r / l``, with
``l = 1/sqrt(3 mu_a (mu_a + mu_s'))`` and ``a'`` per texel from the chromophores
(:func:`decaysim.optics.appearance.medium.subsurface_profile`). Against the tests' independent
photon Monte Carlo of a thick dermis (tests/mc_slab.py) its ``A P(r)`` is 0.98-1.05 of the
radial reflectance at 0.5-4 mm for the pale dermis at 650 nm (Christensen and Burley's 2015
profile: 0.78-1.10), 0.97-1.09 for pooled and dried dermis at 650 nm; beyond about 5 diffusion
lengths the table's tail is an extrapolation (pale, 550 nm, 4 mm = 10 l: 1.35, where ``R`` is
1e-5 of its value at 0.5 mm). ``a`` is the base albedo at the entry point ``p_i``: the colour is
spread by the profile over the entry points, so a step in the chromophores (a livor edge) is blurred
by the transport on both sides (a colour taken at the exit point, alone or in a geometric mean with
the entry's, keeps a texel-sharp step there; the price is reciprocity, as in Cycles' and Arnold's
BSSRDFs).

Thin parts (issue 13, translucency): below the dermis lies the flesh
(:class:`decaysim.optics.appearance.medium.Flesh`, weakly absorbing subcutis). A probe hit on
the far side of a part (its normal facing away from ``n_o`` and below the tangent plane of
``p_o`` by a depth ``h``) adds the light that crossed it,

    S_T = t(p_o) t(p_i) G(rho; h - 2 t_s) M (1 - F(mu_o)) (1 - F(mu_i)) / (pi n^2 (1 - F_avg)^2),

``t`` the diffuse transmittance of epidermis and dermis into the flesh (adding-doubling,
:meth:`~decaysim.optics.appearance.skin.SkinAppearance.transmittance`; ``1/n^2`` its reverse
direction by reciprocity), ``t_s`` the depth of the two skin layers, ``G`` the diffusion
pencil-beam transmittance of a flesh slab of that thickness at the lateral offset ``rho``
(:func:`_slab_transmittance`), ``M`` the interreflection between the flesh and the two skins
(:func:`adding_factor`: ``r`` the skin's diffuse reflectance seen from the flesh, adding-doubling,
:meth:`~decaysim.optics.appearance.skin.SkinAppearance.underside_reflectance`, at both points;
the flesh's 1-D diffusion ``R`` and ``T``, :func:`_slab_rt`). Without ``M`` a skin | flesh |
skin slab transmitted 0.3-0.5 of adding-doubling of the five layers in red. A flat or thick
surface has no such hits within the probe reach
(``max_thickness``), so its reflectance is unchanged.

Sampling (King, Kulla, Conty, Fajardo 2013, as in Cycles' and pbrt-v3's disk BSSRDFs): a colour
channel (uniform), a projection axis (the shading normal with probability 7/8, each tangent
1/16; King et al. use 1/2 and 1/4, which on the demo arm gave 1.8x the relMSE at 16 spp: most
tangent probes miss a gently curved skin) and a radius from Burley's profile ``(exp(-r/d) +
exp(-r/(3 d))) / (8 pi d r)`` with that channel's ``d = l <x>/2.5`` (the table's mean radius
``<x>`` in ``l``; a mixture of two exponentials, sampled exactly; the estimate divides the
tabulated ``P`` by this density) give a point on a disk around ``p_o``; a probe ray
along the axis, a chord of the sphere of radius ``R = 24 max_c d_c`` (the profile's mass
beyond is below 3e-4), collects up to :data:`MAX_PROBE_HITS` skin hits and keeps one at random
(weight: the number found). The entry point's density sums over the three axes and channels
(one-sample MIS); with transmission on, a share :data:`DEEP_PROBABILITY` of the radii comes
from a fourth profile at the flesh's diffusion length ``1/mu_eff`` (red), which reaches the far
side of thin parts with a useful spread. At the entry point the path makes a next-event
estimate with the entry lobe
``(1 - F(mu_i)) / (pi (1 - F_avg))`` and continues, with probability ``1 - p_spec``, by cosine
sampling from there; with ``p_spec = clip(F(mu_o), 0.2, 0.9)`` it continues from ``p_o`` by the
coat instead. RGB variants only (``radius`` per linear-sRGB channel).

==============  =========  ================================================================
Parameter       Unit       Meaning
==============  =========  ================================================================
albedo          [1]        texture of the base albedo ``a`` (RGB; the preview BSDF's)
diffusion_len.  [mm]       ``diffusion_length``: texture of the dermis' ``l`` (RGB), default 1
reduced_albedo  [1]        texture of the dermis' ``a'`` (RGB), default 0.99
transmittance   [1]        texture of ``t``, epidermis+dermis into the flesh (RGB), default 0
underside_ref.  [1]        ``underside_reflectance``: texture of ``r``, the skin seen from
                           the flesh (RGB), default 0
translucent     -          gather light through thin parts (default false)
flesh_absorp.   [1/cm]     ``flesh_absorption``: the flesh's mu_a per channel (RGB)
flesh_scatt.    [1/cm]     ``flesh_scattering``: the flesh's mu_s' per channel (RGB)
skin_depth      [mm]       epidermis + dermis thickness ``t_s`` (default 1.6)
max_thickness   [mm]       thickest part light is gathered through (probe reach, default 30)
unit_mm         [mm]       length of one scene unit (1000 for scenes in metres)
micro_scale     [mm]       line spacing of the procedural micro-normal (default 0.4)
micro_strength  [rad]      its mean tilt (default 0: off)
micro_seed      [1]        its pattern
uv_scale        [1/unit]   UV units per scene unit of the rest skin (default 1)
skin            -          id of the skin shape (default ``skin``)
max_depth       [1]        longest path (surface and subsurface events), default 8
rr_depth        [1]        depth at which Russian roulette starts, default 5
==============  =========  ================================================================

Micro-normal (:mod:`decaysim.optics.appearance.micro_normal`): with ``micro_strength`` > 0 the
shading frame of every camera-side skin hit is tilted by the relief
(:func:`~decaysim.mitsuba_plugins.skin_bsdf.micro_frame`) before the coat, the exit Fresnel and
the choice of the next direction see it (the skin's BSDF then has its own micro-normal off);
light and directions below the geometric surface are cut, as Mitsuba's ``normalmap`` does. The
entry points keep the smooth normal (their light is spread by the profile).

AOVs: ``albedo`` (the base albedo on the skin, the BSDF's diffuse reflectance elsewhere), the
shading ``normal`` and the ``depth`` (distance along the camera ray), as
:data:`decaysim.render.scene.AOV_CHANNELS`.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from decaysim.mitsuba_plugins.skin_bsdf import micro_frame, micro_from_props
from decaysim.optics.skin_optics import TISSUE_INDEX, fresnel_average

MAX_PROBE_HITS = 4  # skin surfaces a probe chord may cross (thin parts: front and back) [1]
PROBE_RADIUS = 24.0  # probe sphere radius over the largest d [1]
AXIS_PROBABILITY = (0.875, 0.0625, 0.0625)  # normal, tangent, bitangent (module docstring)
DEEP_PROBABILITY = 0.0625  # probes drawn at the flesh's scale when transmission is on [1]
IMAGE_PAIRS = 2  # dipole image pairs on each side in the slab transmittance [1]
MIN_FLESH_MM = 1.0  # least flesh thickness of the kernel: thinner parts (webs) as 1 mm [mm]


def _mis(a, b):
    """Power heuristic weight of the strategy with density ``a`` against ``b``."""
    a2 = dr.square(a)
    return dr.detach(dr.select(a > 0, a2 / (a2 + dr.square(b)), 0.0))


def _radial_pdf(r, d):
    """Density [1/length] of the radius of Burley's profile, ``2 pi r P(r)``."""
    return (dr.exp(-r / d) + dr.exp(-r / (3.0 * d))) / (4.0 * d)


def _slab_transmittance(rho, thickness, mu_a, mu_sr):
    """Diffusion pencil-beam transmittance [1/area] of a slab at lateral offset ``rho``.

    ``thickness`` and ``rho`` [length], ``mu_a``, ``mu_sr`` (absorption, reduced scattering)
    [1/length] as :class:`mi.Color3f`; the isotropic source sits ``min(1/mu_s', L/2)`` below the
    entry side, zero fluence on extrapolated boundaries ``2 D`` outside both sides, dipole images
    ``m = -IMAGE_PAIRS .. IMAGE_PAIRS`` (Contini, Martelli, Zaccanti 1997, Appl. Opt. 36:4587,
    eq. 36, steady state); the flux through the far side (Fick's law). Integrates over the plane
    to the 1-D diffusion slab transmittance.
    """
    D = 1.0 / (3.0 * (mu_a + mu_sr))
    mu_eff = dr.sqrt(mu_a / D)
    z0 = dr.minimum(1.0 / mu_sr, 0.5 * thickness)
    ze = 2.0 * D
    out = mi.Color3f(0.0)
    for m in range(-IMAGE_PAIRS, IMAGE_PAIRS + 1):
        for z, sign in (
            ((1 - 2 * m) * thickness - 4 * m * ze - z0, 1.0),
            ((1 - 2 * m) * thickness - (4 * m - 2) * ze + z0, -1.0),
        ):
            r = dr.sqrt(dr.square(rho) + dr.square(z))
            out += sign * z * dr.exp(-mu_eff * r) * (mu_eff + dr.rcp(r)) / dr.square(r)
    return dr.maximum(out / (4.0 * dr.pi), 0.0)


def _slab_rt(thickness, mu_a, mu_sr):
    """1-D diffusion reflectance and transmittance [1] of the slab of :func:`_slab_transmittance`.

    The same source depth ``z0`` and extrapolated boundaries ``z_e = 2 D``: with
    ``mu = sqrt(mu_a / D)``, ``Lambda = L + 2 z_e`` and ``u0 = z0 + z_e`` the flux of a unit
    plane source through the near and the far side is ``R = cosh(mu z_e) sinh(mu (Lambda - u0))
    / sinh(mu Lambda)`` and ``T = cosh(mu z_e) sinh(mu u0) / sinh(mu Lambda)`` (``T`` is the plane
    integral of :func:`_slab_transmittance`). Arguments as there; returns two
    :class:`mi.Color3f`.
    """
    D = 1.0 / (3.0 * (mu_a + mu_sr))
    mu = dr.maximum(dr.sqrt(mu_a / D), 1e-6 / thickness)
    z0 = dr.minimum(1.0 / mu_sr, 0.5 * thickness)
    ze = 2.0 * D
    span = thickness + 2.0 * ze
    denominator = 1.0 - dr.exp(-2.0 * mu * span)

    def ratio(x):  # sinh(mu x) / sinh(mu span), by decaying exponentials (no overflow)
        return (dr.exp(mu * (x - span)) - dr.exp(-mu * (x + span))) / denominator

    cosh_e = 0.5 * (dr.exp(mu * ze) + dr.exp(-mu * ze))
    return cosh_e * ratio(span - z0 - ze), cosh_e * ratio(z0 + ze)


def adding_factor(r_o, r_i, reflectance, transmittance):
    """Interreflection factor [1] of light crossing skin | flesh | skin (van de Hulst's adding).

    ``r_o``, ``r_i``: diffuse reflectance of the two skins seen from the flesh (adding-doubling,
    :meth:`~decaysim.optics.appearance.skin.SkinAppearance.underside_reflectance`);
    ``reflectance``, ``transmittance``: the flesh slab's (:func:`_slab_rt`). The flux crossing
    the three layers is ``t_i T t_o M`` with ``M = 1 / ((1 - r_i R)(1 - r_o R) - r_i r_o T^2)``
    (the geometric series of the light bouncing between the skins and the flesh; scalar
    diffuse fluxes).
    """
    return dr.rcp(
        dr.maximum(
            (1.0 - r_i * reflectance) * (1.0 - r_o * reflectance)
            - r_i * r_o * dr.square(transmittance),
            1e-3,
        )
    )


class SubsurfaceIntegrator(mi.SamplingIntegrator):
    """Path tracer with a Christensen-Burley BSSRDF on the skin shape (module docstring)."""

    def __init__(self, props):
        super().__init__(props)
        self.albedo = props.get_texture("albedo", 0.5)
        self.length = props.get_texture("diffusion_length", 1.0)
        self.reduced = props.get_texture("reduced_albedo", 0.99)
        self._load_profile()
        self.transmittance = props.get_texture("transmittance", 0.0)
        self.underside = props.get_texture("underside_reflectance", 0.0)
        self.unit_mm = float(props.get("unit_mm", 1000.0))
        to_scene = self.unit_mm / 10.0  # [1/cm] -> [1/scene unit]: x scene unit [cm]
        self.flesh_mu_a = (
            mi.Color3f(props.get("flesh_absorption", mi.ScalarColor3f(1.0))) * to_scene
        )
        self.flesh_mu_sr = (
            mi.Color3f(props.get("flesh_scattering", mi.ScalarColor3f(15.0))) * to_scene
        )
        self.skin_depth = float(props.get("skin_depth", 1.6)) / self.unit_mm
        self.max_thickness = float(props.get("max_thickness", 30.0)) / self.unit_mm
        self.translucent = bool(props.get("translucent", False))
        self.p_deep = DEEP_PROBABILITY if self.translucent else 0.0
        mu_eff = dr.sqrt(3.0 * self.flesh_mu_a * (self.flesh_mu_a + self.flesh_mu_sr))
        self.deep_d = float(1.0 / dr.min(mu_eff)[0]) if self.translucent else 0.0
        self.skin_id = props.get("skin", "skin")
        self.max_depth = int(props.get("max_depth", 8))
        self.rr_depth = int(props.get("rr_depth", 5))
        self.micro, self.uv_scale = micro_from_props(props)
        self.f_avg = fresnel_average(TISSUE_INDEX)
        # flux from the flesh out through the skin: reciprocity, T_out = T_in / n^2
        self.exit_scale = 1.0 / (TISSUE_INDEX**2 * (1.0 - self.f_avg))

    def traverse(self, callback):
        callback.put("albedo", self.albedo, mi.ParamFlags.NonDifferentiable)
        callback.put("diffusion_length", self.length, mi.ParamFlags.NonDifferentiable)
        callback.put("reduced_albedo", self.reduced, mi.ParamFlags.NonDifferentiable)
        callback.put("transmittance", self.transmittance, mi.ParamFlags.NonDifferentiable)
        callback.put("underside_reflectance", self.underside, mi.ParamFlags.NonDifferentiable)

    def aov_names(self):
        return ["albedo.R", "albedo.G", "albedo.B", "normal.X", "normal.Y", "normal.Z", "depth.Z"]

    def _skin_shape(self, scene):
        shapes = [s for s in scene.shapes() if s.id() == self.skin_id]
        if len(shapes) != 1:
            raise ValueError(
                f"skin_subsurface: the scene needs one shape with id {self.skin_id!r}, "
                f"found {len(shapes)}"
            )
        return mi.ShapePtr(shapes[0])

    def _load_profile(self):
        """The tabulated profile (:func:`decaysim.optics.appearance.medium.profile_table`) as
        Dr.Jit arrays: log density (flat, U x X), mean radius per ``u`` node."""
        from decaysim.optics.appearance.medium import profile_table

        table = profile_table()
        self.n_u, self.n_x = table["log_w"].shape
        self.u0 = float(table["u"][0])
        self.du = float(table["u"][1] - table["u"][0])
        self.x_max = float(table["x"][-1])
        self.log_w = mi.Float(table["log_w"].ravel())
        self.mean_x = mi.Float(table["mean_x"])

    def _u_index(self, reduced):
        """Fractional node index of ``u = sqrt(1 - a')`` in the table (clamped)."""
        u = dr.sqrt(dr.clip(1.0 - reduced, 0.0, 1.0))
        fu = dr.clip((u - self.u0) / self.du, 0.0, self.n_u - 1.0)
        return dr.select(dr.isfinite(fu), fu, 0.0)

    def _profile_params(self, si, active):
        """(diffusion length ``l`` [scene units], fractional ``u`` index, Burley ``d`` of the
        sampling [scene units]) per channel at ``si``; ``d = l <x>(u) / 2.5`` gives Burley's
        mixture the tabulated profile's mean radius."""
        length = dr.maximum(self.length.eval(si, active), 1e-4) / self.unit_mm
        fu = self._u_index(self.reduced.eval(si, active))
        d = []
        for c in range(3):
            iu = mi.UInt32(dr.minimum(dr.floor(fu[c]), self.n_u - 2))
            t = fu[c] - mi.Float(iu)
            m0 = dr.gather(mi.Float, self.mean_x, iu, active)
            m1 = dr.gather(mi.Float, self.mean_x, iu + 1, active)
            d.append(length[c] * ((1.0 - t) * m0 + t * m1) / 2.5)
        return length, fu, mi.Color3f(d[0], d[1], d[2])

    def _profile(self, r, length, fu):
        """Tabulated profile ``P(r)`` [1/area] (integral over the plane = 1) of one channel:
        :func:`decaysim.optics.appearance.medium.profile_density` in Dr.Jit."""
        x = r / length
        iu = mi.UInt32(dr.minimum(dr.floor(fu), self.n_u - 2))
        tu = fu - mi.Float(iu)
        fx = (self.n_x - 1) * dr.sqrt(dr.clip(x / self.x_max, 0.0, 1.0))
        fx = dr.select(dr.isfinite(fx), fx, 0.0)
        ix = mi.UInt32(dr.minimum(dr.floor(fx), self.n_x - 2))
        tx = fx - mi.Float(ix)
        base = iu * self.n_x + ix
        w00 = dr.gather(mi.Float, self.log_w, base)
        w01 = dr.gather(mi.Float, self.log_w, base + 1)
        w10 = dr.gather(mi.Float, self.log_w, base + self.n_x)
        w11 = dr.gather(mi.Float, self.log_w, base + self.n_x + 1)
        lw = (1.0 - tu) * ((1.0 - tx) * w00 + tx * w01) + tu * ((1.0 - tx) * w10 + tx * w11)
        w = dr.select(x < self.x_max, dr.exp(lw), 0.0)
        return w / (dr.two_pi * dr.maximum(x, 1e-9) * dr.square(length))

    def _far(self, d):
        """Probe sphere radius [scene units]: the profile's reach, or the thickest part light
        crosses (``max_thickness``) when transmission is on."""
        far = PROBE_RADIUS * dr.max(d)
        return dr.maximum(far, self.max_thickness) if self.translucent else far

    def _entry_pdf(self, d, frame, p_o, si_i):
        """Area density of the entry point ``si_i`` summed over axes and channels."""
        delta = si_i.p - p_o
        n_i = si_i.sh_frame.n
        far = self._far(d)
        pdf = mi.Float(0.0)
        for axis, prob in zip((frame.n, frame.s, frame.t), AXIS_PROBABILITY):
            along = dr.dot(delta, axis)
            r = dr.sqrt(dr.maximum(dr.squared_norm(delta) - dr.square(along), 0.0))
            r = dr.maximum(r, 1e-6 * far)
            radial = mi.Float(0.0)
            for c in range(3):
                radial += (1.0 - self.p_deep) / 3.0 * _radial_pdf(r, d[c])
            if self.translucent:
                radial += self.p_deep * _radial_pdf(r, self.deep_d)
            cos = dr.abs(dr.dot(n_i, axis))
            pdf += dr.select(r < far, prob * radial / (dr.two_pi * r) * cos, 0.0)
        return pdf

    def _through(self, si, si_i, active=True):
        """Light crossing the flesh from ``si_i`` to ``si`` [1/area]: the slab transmittance of
        :func:`_slab_transmittance` over the depth of ``si_i`` below ``si``'s tangent plane,
        less the two skins (``skin_depth``), times the interreflection between the flesh and
        the two skins (:func:`adding_factor`, the skins' ``underside_reflectance`` at both
        points); 0 unless the two normals face apart."""
        delta = si_i.p - si.p
        n_o = si.sh_frame.n
        depth = -dr.dot(delta, n_o)
        rho = dr.sqrt(dr.maximum(dr.squared_norm(delta) - dr.square(depth), 0.0))
        flesh = dr.maximum(depth - 2.0 * self.skin_depth, MIN_FLESH_MM / self.unit_mm)
        apart = (dr.dot(si_i.sh_frame.n, n_o) < 0.0) & (depth > 0.0)
        g = _slab_transmittance(rho, flesh, self.flesh_mu_a, self.flesh_mu_sr)
        slab_r, slab_t = _slab_rt(flesh, self.flesh_mu_a, self.flesh_mu_sr)
        active = active & apart
        r_o = dr.clip(self.underside.eval(si, active), 0.0, 1.0)
        r_i = dr.clip(self.underside.eval(si_i, active), 0.0, 1.0)
        return dr.select(active, g * adding_factor(r_o, r_i, slab_r, slab_t), 0.0)

    @dr.syntax
    def _probe(self, scene, sampler, skin, si, params, active):
        """Sample an entry point around ``si``: (entry interaction, reflection weight ``P /
        pdf`` and transmission weight ``G / pdf`` (spectra) times the hit count, found)."""
        length, fu, d = params
        frame = si.sh_frame
        far = self._far(d)
        u_axis, u_channel = sampler.next_1d(active), sampler.next_1d(active)
        u_radius, u_phi = sampler.next_1d(active), sampler.next_1d(active)
        normal = u_axis < AXIS_PROBABILITY[0]
        tangent = ~normal & (u_axis < AXIS_PROBABILITY[0] + AXIS_PROBABILITY[1])
        axis = dr.select(normal, frame.n, dr.select(tangent, frame.s, frame.t))
        side = dr.select(normal, frame.s, frame.n)
        other = dr.select(tangent | normal, frame.t, frame.s)
        deep = u_channel < self.p_deep
        u_c = (u_channel - self.p_deep) / (1.0 - self.p_deep)
        d_c = dr.select(u_c < 1 / 3, d[0], dr.select(u_c < 2 / 3, d[1], d[2]))
        d_c = dr.select(deep, self.deep_d, d_c)
        slow = u_radius >= 0.25  # the exp(-r/(3d)) term carries 3/4 of the mass
        u = dr.select(slow, (u_radius - 0.25) / 0.75, u_radius / 0.25)
        r = -dr.select(slow, 3.0 * d_c, d_c) * dr.log(dr.maximum(1.0 - u, 1e-12))
        active = mi.Bool(active & (r < far))
        half = dr.sqrt(dr.maximum(dr.square(far) - dr.square(r), 0.0))
        sin_phi, cos_phi = dr.sincos(dr.two_pi * u_phi)
        origin = si.p + r * (cos_phi * side + sin_phi * other) + half * axis
        probe = mi.Ray3f(origin, -axis)
        probe.maxt = 2.0 * half
        chosen = dr.zeros(mi.SurfaceInteraction3f)
        count = mi.UInt32(0)
        k = mi.UInt32(0)
        while active & (k < MAX_PROBE_HITS):
            hit = scene.ray_intersect(probe, active)
            on_skin = active & hit.is_valid() & (hit.shape == skin)
            count[on_skin] += 1
            take = on_skin & (sampler.next_1d(active) * mi.Float(count) < 1.0)
            chosen = dr.select(take, hit, chosen)
            active &= hit.is_valid()
            left = probe.maxt - hit.t
            probe = hit.spawn_ray(probe.d)
            probe.maxt = left
            k += 1
        found = count > 0
        pdf = self._entry_pdf(d, frame, si.p, chosen)
        dist = dr.maximum(dr.norm(chosen.p - si.p), 1e-6 * far)
        profile = mi.Spectrum(*(self._profile(dist, length[c], fu[c]) for c in range(3)))
        scale = dr.select(found & (pdf > 0), mi.Float(count) / pdf, 0.0)
        through = mi.Spectrum(0.0)
        if self.translucent:
            through = self._through(si, chosen, found) * scale
        return chosen, profile * scale, through, found

    def _fresnel_in(self, cos):
        """``1 - F(cos)`` [1] of the coat seen from outside."""
        return 1.0 - mi.fresnel(dr.maximum(cos, 1e-6), TISSUE_INDEX)[0]

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        skin = self._skin_shape(scene)
        ctx = mi.BSDFContext()
        ray = mi.Ray3f(ray)
        L = mi.Spectrum(0.0)
        beta = mi.Spectrum(1.0)
        depth = mi.UInt32(0)
        active = mi.Bool(active)
        prev_si = dr.zeros(mi.SurfaceInteraction3f)
        prev_pdf = mi.Float(1.0)
        prev_delta = mi.Bool(True)
        aov_albedo = mi.Spectrum(0.0)
        aov_normal = mi.Vector3f(0.0)
        aov_depth = mi.Float(0.0)
        valid = mi.Bool(False)

        while active:
            si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=depth == 0)

            # Emission found by the previous sampled direction (MIS against light sampling).
            ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
            em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_delta)
            L += beta * _mis(prev_pdf, em_pdf) * ds.emitter.eval(si)

            active_next = (depth + 1 < self.max_depth) & si.is_valid()
            bsdf = si.bsdf(ray)
            n_smooth = mi.Vector3f(si.sh_frame.n)
            if self.micro is not None:
                tilt = si.is_valid() & (si.shape == skin) & (mi.Frame3f.cos_theta(si.wi) > 0)
                frame = micro_frame(si, self.micro, self.uv_scale, self.unit_mm)
                wi_world = si.to_world(si.wi)
                si.sh_frame = mi.Frame3f(
                    dr.select(tilt, frame.s, si.sh_frame.s),
                    dr.select(tilt, frame.t, si.sh_frame.t),
                    dr.select(tilt, frame.n, si.sh_frame.n),
                )
                si.wi = si.to_local(wi_world)
            cos_o = mi.Frame3f.cos_theta(si.wi)
            on_skin = active_next & (si.shape == skin) & (cos_o > 0)
            p_spec = dr.select(on_skin, dr.clip(mi.fresnel(cos_o, TISSUE_INDEX)[0], 0.2, 0.9), 1.0)
            a_o = self.albedo.eval(si, on_skin)
            if depth == 0:
                valid = si.is_valid()
                aov_albedo = dr.select(on_skin, a_o, bsdf.eval_diffuse_reflectance(si))
                aov_normal = n_smooth
                aov_depth = dr.select(valid, si.t, 0.0)

            # Light sampling through the surface BSDF (the coat on the skin).
            active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            em_ds, em_weight = scene.sample_emitter_direction(
                si, sampler.next_2d(), True, active_em
            )
            active_em &= em_ds.pdf != 0.0
            if self.micro is not None:  # light below the smooth surface: cut
                active_em &= dr.dot(em_ds.d, n_smooth) > 0
            value, pdf = bsdf.eval_pdf(ctx, si, si.to_local(em_ds.d), active_em)
            mis = dr.select(em_ds.delta, 1.0, _mis(em_ds.pdf, p_spec * pdf))
            L += dr.select(active_em, beta * mis * value * em_weight, 0.0)

            # Subsurface: an entry point, light sampling there.
            params = self._profile_params(si, on_skin)
            si_i, weight, through, found = self._probe(scene, sampler, skin, si, params, on_skin)
            sss = on_skin & found
            a_i = self.albedo.eval(si_i, sss)
            spread = dr.maximum(a_i, 0.0) * weight
            if self.translucent:
                t_oi = self.transmittance.eval(si, sss) * self.transmittance.eval(si_i, sss)
                spread += t_oi * through * self.exit_scale
            beta_i = beta * spread * self._fresnel_in(cos_o)
            n_i = si_i.sh_frame.n
            sss_ds, sss_weight = scene.sample_emitter_direction(si_i, sampler.next_2d(), True, sss)
            cos_l = dr.dot(n_i, sss_ds.d)
            sss_em = sss & (sss_ds.pdf != 0.0) & (cos_l > 0)
            lobe = self._fresnel_in(cos_l) / (dr.pi * (1.0 - self.f_avg))
            mis_i = dr.select(
                sss_ds.delta, 1.0, _mis(sss_ds.pdf, (1.0 - p_spec) * cos_l * dr.inv_pi)
            )
            L += dr.select(sss_em, beta_i * mis_i * lobe * cos_l * sss_weight, 0.0)

            # Continue: by the surface BSDF with probability p_spec, else from the entry point.
            u_branch = sampler.next_1d()
            bs, bs_weight = bsdf.sample(ctx, si, sampler.next_1d(), sampler.next_2d(), active_next)
            wo_i = mi.warp.square_to_cosine_hemisphere(sampler.next_2d())
            cos_i = mi.Frame3f.cos_theta(wo_i)
            from_entry = on_skin & (u_branch >= p_spec)
            beta = dr.select(
                from_entry,
                beta_i * self._fresnel_in(cos_i) / ((1.0 - self.f_avg) * (1.0 - p_spec)),
                beta * bs_weight / p_spec,
            )
            active_next &= ~from_entry | found
            if self.micro is not None:  # a coat direction below the surface: cut
                wo_world = si.to_world(bs.wo)
                above = dr.dot(wo_world, n_smooth) > 0
                active_next &= from_entry | above
            ray = dr.select(
                from_entry,
                si_i.spawn_ray(si_i.sh_frame.to_world(wo_i)),
                si.spawn_ray(si.to_world(bs.wo)),
            )
            prev_si = dr.detach(dr.select(from_entry, si_i, si), True)
            prev_pdf = dr.select(from_entry, (1.0 - p_spec) * cos_i * dr.inv_pi, p_spec * bs.pdf)
            prev_delta = ~from_entry & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)

            # Russian roulette.
            beta_max = dr.max(beta)
            active_next &= beta_max != 0
            survive = dr.minimum(beta_max, 0.95)
            roulette = depth >= self.rr_depth
            beta[roulette] *= dr.rcp(survive)
            active_next &= ~roulette | (sampler.next_1d() < survive)
            depth[si.is_valid()] += 1
            active = active_next

        aovs = [aov_albedo[0], aov_albedo[1], aov_albedo[2]]
        aovs += [aov_normal.x, aov_normal.y, aov_normal.z, aov_depth]
        return L, valid, aovs

    def to_string(self):
        return f"SubsurfaceIntegrator[max_depth={self.max_depth}, skin={self.skin_id!r}]"


mi.register_integrator("skin_subsurface", lambda props: SubsurfaceIntegrator(props))
