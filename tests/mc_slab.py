"""A small vectorised photon Monte Carlo of a homogeneous slab (the tests' independent reference
for the film path's lateral transport and for adding-doubling).

Pencil beam at normal incidence on a slab (``mu_a``, ``mu_s`` [1/cm], Henyey-Greenstein ``g``,
``thickness`` [mm], ``inf`` for a half space) of index ``n`` between air above and a medium of
index ``n_below`` below; Fresnel reflection at both boundaries (unpolarised), implicit capture
of absorption in the photon weight, Russian roulette below weight 1e-3 (Prahl, Keijzer, Jacques
and Welch 1989, "A Monte Carlo model of light propagation in tissue", SPIE IS 5; the MCML
scheme of Wang, Jacques and Zheng 1995). All photons of a batch advance together (numpy arrays),
no per-photon Python loop.
"""

from __future__ import annotations

import numpy as np


def _fresnel(cos_i, n_from, n_to):
    """Unpolarised Fresnel reflectance [1] for a ray leaving a medium of index ``n_from``."""
    sin_t = n_from / n_to * np.sqrt(np.maximum(1.0 - cos_i**2, 0.0))
    cos_t = np.sqrt(np.maximum(1.0 - sin_t**2, 0.0))
    rs = ((n_from * cos_i - n_to * cos_t) / (n_from * cos_i + n_to * cos_t)) ** 2
    rp = ((n_from * cos_t - n_to * cos_i) / (n_from * cos_t + n_to * cos_i)) ** 2
    return np.where(sin_t >= 1.0, 1.0, 0.5 * (rs + rp))


def _scatter(d, g, rng):
    """New directions (m, 3) after Henyey-Greenstein scattering of unit directions ``d``."""
    u = rng.random(len(d))
    if abs(g) > 1e-9:
        tmp = (1 - g * g) / (1 - g + 2 * g * u)
        cos = np.clip((1 + g * g - tmp * tmp) / (2 * g), -1.0, 1.0)
    else:
        cos = 2 * u - 1
    sin = np.sqrt(1 - cos * cos)
    phi = 2 * np.pi * rng.random(len(d))
    ux, uy, uz = d.T
    den = np.sqrt(np.maximum(1 - uz * uz, 1e-12))
    polar = np.abs(uz) > 0.99999
    c, s = np.cos(phi), np.sin(phi)
    x = np.where(polar, sin * c, sin * (ux * uz * c - uy * s) / den + ux * cos)
    y = np.where(polar, sin * s, sin * (uy * uz * c + ux * s) / den + uy * cos)
    z = np.where(polar, np.sign(uz) * cos, -sin * c * den + uz * cos)
    return np.stack([x, y, z], axis=1)


def slab_mc(
    mu_a,
    mu_s,
    g,
    thickness=np.inf,
    *,
    n=1.4,
    n_below=None,
    photons=100_000,
    edges_mm=None,
    seed=1,
    max_depth_mm=20.0,
    zone_mm=None,
):
    """(R_total, T_total, R(r)) of the slab: diffuse reflectance and total transmittance [1]
    (the specular reflection of the entry excluded, unscattered light included in T) and, with
    ``edges_mm``, the radial reflectance [1/mm^2] in the annuli between those radii [mm].
    Photons of a half space deeper than ``max_depth_mm`` are dropped. With ``zone_mm``, a
    photon that first reaches a distance ``k zone_mm`` from the entry point (k = 1, 2, ...)
    survives a Russian roulette of probability 1/2 with its weight doubled (unbiased; it spends
    fewer steps far from the annuli of a lateral profile)."""
    rng = np.random.default_rng(seed)
    n_below = n if n_below is None else n_below
    mu_t = (mu_a + mu_s) / 10.0  # [1/mm]
    albedo = mu_s / (mu_a + mu_s)
    edges = np.asarray(edges_mm if edges_mm is not None else [0.0, 1.0], float)
    pos = np.zeros((photons, 3))
    d = np.tile([0.0, 0.0, 1.0], (photons, 1))
    w = np.full(photons, 1.0 - _fresnel(np.ones(1), 1.0, n)[0])
    radial = np.zeros(len(edges) - 1)
    zone = np.zeros(photons, int)
    reflected = transmitted = 0.0
    while len(w):
        pos = pos + d * (-np.log(rng.random(len(w))) / mu_t)[:, None]
        top, bottom = pos[:, 2] < 0.0, pos[:, 2] > thickness
        crossed = top | bottom
        if crossed.any():
            i = np.flatnonzero(crossed)
            plane = np.where(top[i], 0.0, thickness)
            back = (pos[i, 2] - plane) / d[i, 2]
            pos[i] -= d[i] * back[:, None]  # to the boundary
            R = _fresnel(np.abs(d[i, 2]), n, np.where(top[i], 1.0, n_below))
            leaving = w[i] * (1.0 - R)
            up = top[i]
            reflected += leaving[up].sum()
            transmitted += leaving[~up].sum()
            r = np.hypot(pos[i[up], 0], pos[i[up], 1])
            radial += np.histogram(r, edges, weights=leaving[up])[0]
            w[i] *= R
            d[i, 2] *= -1.0  # internally reflected share travels on, mirrored
        inside = np.flatnonzero(~crossed)
        w[inside] *= albedo
        d[inside] = _scatter(d[inside], g, rng)
        low = w < 1e-3
        w[low] = np.where(rng.random(low.sum()) < 0.1, 10.0 * w[low], 0.0)
        if zone_mm is not None:
            reached = (np.linalg.norm(pos, axis=1) / zone_mm).astype(int)
            further = reached > zone
            zone[further] = reached[further]
            w[further] = np.where(rng.random(further.sum()) < 0.5, 2.0 * w[further], 0.0)
        alive = (w > 0) & (pos[:, 2] < max_depth_mm)
        pos, d, w, zone = pos[alive], d[alive], w[alive], zone[alive]
    area = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    return reflected / photons, transmitted / photons, radial / area / photons
