"""Procedural micro-normal of the skin: fine lines and pores as a shading-normal perturbation.

Skin is not optically flat below a pixel: the furrows of the skin's microrelief (a net of fine
lines about 0.1-0.5 mm apart on the forearm and the back of the hand) and the pores between them
tilt the surface by some 0.1-0.2 rad (arithmetic roughness Ra about 10-30 um over furrow spacings
of a few hundred um, a mean slope of order ``4 Ra / spacing``; Lagarde, Rouvrais, Black,
Diridollou, Gall 2001, Skin Res. Technol. 7:112-121; Zahouani, Vargiolu, Humbert 2001, in
Bioengineering of the Skin: Skin Surface Imaging and Analysis). A geometrically flat part (the
demo arm's wrist) otherwise mirrors a rectangular key light in the coat as a rectangle.

The relief is a height field ``h`` over the texture plane in mm, a sum of random-phase cosines
in two bands: ``LINE_TERMS`` "lines" at the wavelength ``scale`` [mm] (directions at equal angles
over 180 deg, a rhomboid net) and ``PORE_TERMS`` "pores" at ``scale * PORE_RATIO``; each term's
wavenumber is jittered by a fixed factor so that the pattern does not repeat. Its gradient
``g = grad h`` [1] (analytic) tilts the shading normal, ``n' = normalize(n - g_u s - g_v t)`` with
``s, t`` the unit tangents along the texture's u and v axes. With equal-angle directions in each
band ``g`` is isotropic (both components of variance ``sigma^2``) and close to Gaussian, so the
tilt ``atan |g|`` follows ``|g| ~ Rayleigh(sigma)``; ``sigma`` is set so that the mean tilt is
``strength`` [rad] (:func:`mean_tilt`). The height of a point is tied to its texture coordinate:
the pattern moves with the skin as it deforms. ``uv_scale`` [UV units per metre of the rest
skin] is the atlas' texel density over the resolution (one density for every chart,
:func:`decaysim.geometry.uv_atlas.build_atlas`).

Filtering by the pixel footprint (issue 13: at the demo's 0.9 mm per pixel the 0.2-0.4 mm
relief aliased into a regular crosshatch on the forearm, which the denoiser kept since the
normal AOV carried it too): with a ``footprint`` [mm], the width of a pixel on the skin, each
term's amplitude is multiplied by ``exp(-(k footprint / 2)^2 / 2)``, a Gaussian pixel filter
of deviation ``footprint / 2`` (a term at the Nyquist wavelength ``2 footprint`` keeps 29 %,
one at the footprint 0.7 %; terms below 1e-3 are dropped), and the slope variance so removed
goes into the coat's roughness, ``alpha'^2 = alpha^2 + 2 sigma_removed^2`` (the per-component
slope variance of a Beckmann lobe of roughness alpha is alpha^2 / 2; the roughness-from-normal-
variance rule of Toksvig 2005 and LEAN mapping, Olano & Baker 2010): a relief below the pixel
widens the highlight as it would on average instead of drawing a pattern (:meth:`coat_alpha`).

:func:`slopes` evaluates ``g`` for numpy arrays and for Dr.Jit arrays alike (the preview BSDF
:mod:`~decaysim.mitsuba_plugins.skin_bsdf` and the film integrator
:mod:`~decaysim.mitsuba_plugins.subsurface` call it per shading point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LINE_TERMS = 3  # directions of the fine lines (60 deg apart: a rhomboid net) [1]
PORE_TERMS = 12  # directions of the pore band [1]
PORE_RATIO = 0.5  # pore wavelength over the line spacing [1]
LINE_SHARE = 0.4  # share of the slope variance in the lines [1]
SCALE_RANGE = (0.05, 5.0)  # [mm]
STRENGTH_RANGE = (0.0, 0.6)  # [rad]


def mean_tilt(sigma: float) -> float:
    """Mean tilt ``E[atan R]`` [rad] of a slope ``R ~ Rayleigh(sigma)`` (quadrature)."""
    if sigma <= 0:
        return 0.0
    r = np.linspace(0.0, 12.0 * sigma, 4001)
    density = r / sigma**2 * np.exp(-0.5 * (r / sigma) ** 2)
    return float(np.trapezoid(np.arctan(r) * density, r))


def slope_sigma(strength: float) -> float:
    """The per-component slope deviation ``sigma`` [1] whose mean tilt is ``strength`` [rad]
    (bisection on :func:`mean_tilt`, which increases with ``sigma``)."""
    if strength <= 0:
        return 0.0
    lo, hi = 0.0, 10.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mean_tilt(mid) < strength else (lo, mid)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class MicroNormal:
    """Settings of the procedural micro-normal (module docstring).

    ``scale``: spacing of the fine lines [mm], in [0.05, 5] (pores at half of it);
    ``strength``: mean tilt of the shading normal [rad], in [0, 0.6] (0: off);
    ``seed``: the pattern's directions, phases and jitter;
    ``footprint``: width of a pixel on the skin [mm], >= 0 (0: unfiltered; module docstring).
    """

    scale: float = 0.4
    strength: float = 0.15
    seed: int = 0
    footprint: float = 0.0

    def __post_init__(self):
        from decaysim.core.config import check_range

        check_range("micro_normal scale", self.scale, *SCALE_RANGE, "mm")
        check_range("micro_normal strength", self.strength, *STRENGTH_RANGE, "rad")
        check_range("micro_normal footprint", self.footprint, 0.0, 1e6, "mm")

    @property
    def enabled(self) -> bool:
        return self.strength > 0

    @property
    def visible(self) -> bool:
        """Whether any term survives the footprint filter (else the normal stays smooth and
        the relief is all in :meth:`coat_alpha`)."""
        return self.enabled and len(self.terms()[0]) > 0

    def removed_variance(self) -> float:
        """Per-component slope variance [1] that the footprint filter removes (0 unfiltered)."""
        if not self.enabled:
            return 0.0
        kept = self.terms(keep_all=True)[3]
        return max(float(slope_sigma(self.strength) ** 2 - np.sum(kept**2) / 4.0), 0.0)

    def coat_alpha(self, alpha: float) -> float:
        """GGX roughness [1] of a coat of roughness ``alpha`` with the filtered-out relief:
        ``sqrt(alpha^2 + 2 sigma_removed^2)``."""
        return float(np.sqrt(alpha**2 + 2.0 * self.removed_variance()))

    def terms(self, keep_all: bool = False):
        """(kx, ky, phase, amplitude): per term the wavevector [rad/mm], the phase [rad] and the
        slope amplitude [1], so that ``g = -sum amplitude k/|k| sin(k . x + phase)``; the
        amplitudes filtered by the footprint, terms under 1e-3 of their own left out (unless
        ``keep_all``)."""
        rng = np.random.default_rng(self.seed)
        sigma = slope_sigma(self.strength)
        out = []
        for count, wavelength, share in (
            (LINE_TERMS, self.scale, LINE_SHARE),
            (PORE_TERMS, self.scale * PORE_RATIO, 1.0 - LINE_SHARE),
        ):
            angle = rng.uniform(0, np.pi) + np.pi * np.arange(count) / count
            k = 2 * np.pi / wavelength * rng.uniform(0.85, 1.2, count)
            phase = rng.uniform(0, 2 * np.pi, count)
            # per component variance: sum_k c^2 cos^2 / 2 = c^2 count / 4 = share sigma^2
            amplitude = np.full(count, sigma * math.sqrt(4.0 * share / count))
            kept = np.exp(-0.5 * (0.5 * k * self.footprint) ** 2)
            out.append((k * np.cos(angle), k * np.sin(angle), phase, amplitude * kept, kept))
        kx, ky, phase, amplitude, kept = (np.concatenate(parts) for parts in zip(*out))
        if not keep_all:
            keep = kept > 1e-3
            kx, ky, phase, amplitude = kx[keep], ky[keep], phase[keep], amplitude[keep]
        return kx, ky, phase, amplitude

    def plugin_args(self, uv_scale: float) -> dict:
        """Arguments of the ``skin`` BSDF / ``skin_subsurface`` integrator; ``uv_scale`` [UV units
        per scene unit]."""
        return {
            "micro_scale": float(self.scale),
            "micro_strength": float(self.strength),
            "micro_seed": int(self.seed),
            "micro_footprint": float(self.footprint),
            "uv_scale": float(uv_scale),
        }


def slopes(micro: MicroNormal, u_mm, v_mm, xp=np):
    """Gradient ``(g_u, g_v)`` [1] of the relief at texture position ``(u_mm, v_mm)`` [mm].

    ``xp``: the array module (``numpy`` or ``drjit``), arrays of any shape."""
    g_u, g_v = 0.0 * u_mm, 0.0 * u_mm
    for kx, ky, phase, amplitude in zip(*micro.terms()):
        k = math.hypot(kx, ky)
        s = xp.sin(float(kx) * u_mm + float(ky) * v_mm + float(phase)) * float(-amplitude / k)
        g_u, g_v = g_u + float(kx) * s, g_v + float(ky) * s
    return g_u, g_v


def perturb(normal, tangent_u, tangent_v, g_u, g_v):
    """Unit normals ``normalize(n - g_u s - g_v t)`` (numpy, (..., 3) frames, (...) slopes)."""
    n = normal - g_u[..., None] * tangent_u - g_v[..., None] * tangent_v
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def uv_scale(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> float:
    """UV units per unit length [1/m] of a mesh: sqrt(UV area / surface area) (rest mesh,
    (n, 3) vertices, (m, 3) faces into the (n, 2) ``uv``)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    ua, ub, uc = (uv[faces[:, i]] for i in range(3))
    e1, e2 = ub - ua, uc - ua
    uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    if not area > 0 or not uv_area > 0:
        raise ValueError("uv_scale: the mesh or its UV layout has no area")
    return float(np.sqrt(uv_area / area))
