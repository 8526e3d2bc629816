"""Derive the film path's radial diffusion profile table (decaysim/data/subsurface_profile.npz).

A "white" (absorption-free) photon Monte Carlo of a half space of index ``n`` = 1.4 under air
with Henyey-Greenstein scattering of anisotropy ``g`` = 0.85 (the dermis of
:func:`decaysim.optics.skin_optics.skin_layers`), a pencil beam at normal incidence. Every
photon is followed without absorption; each exit through the surface is recorded with its
radius ``r`` (in mean free paths ``1/mu_t``) and its number of scattering events ``k``. A medium
of single-scattering albedo ``a`` then reflects ``R(r) = sum over exits a^k`` (absorption
scales every path by ``a^k``; Graaff et al. 1993, Appl. Opt. 32:426, "condensed Monte Carlo";
Kienle & Patterson 1996, "white Monte Carlo"), so one run gives the profile at every albedo.
Fresnel reflection at the surface is sampled (the photon is reflected with probability ``F``),
not carried as a weight. This is a different method and code from the tests' reference
(tests/mc_slab.py: implicit capture at one albedo, Fresnel weights, roulette), which stays the
independent check of the table.

The table is stored in reduced, dimensionless form: ``u = sqrt(1 - a')`` (``a'`` = reduced
albedo ``mu_s' / (mu_a + mu_s')``) on :data:`U_NODES`, ``x = r sigma_tr`` with
``sigma_tr = sqrt(3 mu_a (mu_a + mu_s'))`` on a quadratic grid of :data:`X_NODES` points up to
:data:`X_MAX`; ``w(x)`` = the normalised radial density of exits in ``x`` (integral over x = 1),
from bins of equal weight (:data:`BINS` up to the :data:`TAIL` quantile of the exits),
interpolated linearly in ``sqrt(x)``; beyond the last bin the log density is continued linearly
(a least-squares fit over the last :data:`FIT` bins). Also stored: the total diffuse
reflectance per node of the light that entered (``total``; times ``1 - F(1)`` for a beam from
air) for checks.

Run: ``.venv/bin/python scripts/subsurface_profile_table.py [photons]`` (about 5 min on one
core for the default 600 000 photons).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

INDEX = 1.4
G = 0.85
SEED = 11
U_NODES = np.linspace(0.1, 0.86, 39)  # sqrt(1 - reduced albedo) [1]
X_NODES = 192
X_MAX = 16.0  # [diffusion lengths]
MAX_EVENTS = 12_000  # scattering events followed (a^k below e^-18 at the lowest u) [1]
MAX_DEPTH = 600.0  # [mean free paths]
BINS = 120  # bins of equal weight of the density estimate [1]
TAIL = 0.998  # weight quantile up to which the bins reach; beyond, an exponential fit [1]
FIT = 16  # last bins of the exponential fit of the tail [1]


def _fresnel(cos_i):
    """Unpolarised Fresnel reflectance [1] leaving the medium (index INDEX) into air."""
    sin_t = INDEX * np.sqrt(np.maximum(1.0 - cos_i**2, 0.0))
    cos_t = np.sqrt(np.maximum(1.0 - sin_t**2, 0.0))
    rs = ((INDEX * cos_i - cos_t) / (INDEX * cos_i + cos_t)) ** 2
    rp = ((INDEX * cos_t - cos_i) / (INDEX * cos_t + cos_i)) ** 2
    return np.where(sin_t >= 1.0, 1.0, 0.5 * (rs + rp))


def _hg(d, rng):
    """Directions (m, 3) after HG scattering (anisotropy G) of unit directions ``d``."""
    m = len(d)
    s = (1 - G * G) / (1 - G + 2 * G * rng.random(m))
    cos = np.clip((1 + G * G - s * s) / (2 * G), -1.0, 1.0)
    sin = np.sqrt(1 - cos * cos)
    phi = 2 * np.pi * rng.random(m)
    # a unit vector orthogonal to d, then rotate
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    return cos[:, None] * d + (sin * np.cos(phi))[:, None] * e1 + (sin * np.sin(phi))[:, None] * e2


def white_mc(photons, seed=11, chunk=100_000):
    """Exits of an absorption-free half space: (r [mean free paths], events k) arrays."""
    rng = np.random.default_rng(seed)
    radii, events = [], []
    for start in range(0, photons, chunk):
        m = min(chunk, photons - start)
        pos = np.zeros((m, 3))
        d = np.tile([0.0, 0.0, 1.0], (m, 1))
        k = np.zeros(m, np.int64)
        while len(k):
            pos = pos + d * (-np.log(rng.random(len(k))))[:, None]
            up = pos[:, 2] < 0.0
            if up.any():
                i = np.flatnonzero(up)
                pos[i] -= d[i] * (pos[i, 2] / d[i, 2])[:, None]
                out = rng.random(len(i)) >= _fresnel(-d[i, 2])
                radii.append(np.hypot(pos[i[out], 0], pos[i[out], 1]))
                events.append(k[i[out]])
                d[i[~out], 2] *= -1.0
                gone = np.zeros(len(k), bool)
                gone[i[out]] = True
            else:
                gone = np.zeros(len(k), bool)
            inside = ~up
            d[inside] = _hg(d[inside], rng)
            k[inside] += 1
            keep = ~gone & (k < MAX_EVENTS) & (pos[:, 2] < MAX_DEPTH)
            pos, d, k = pos[keep], d[keep], k[keep]
        print(f"{start + m} photons", flush=True)
    return np.concatenate(radii), np.concatenate(events), photons


def table(radii, events, photons):
    """(x grid, w (U, X), total (U,)) of the exits (module docstring)."""
    x = X_MAX * (np.arange(X_NODES) / (X_NODES - 1)) ** 2
    out, totals = np.empty((len(U_NODES), X_NODES)), np.empty(len(U_NODES))
    order = np.argsort(radii)
    radii, events = radii[order], events[order]
    for j, u in enumerate(U_NODES):
        reduced = 1.0 - u * u
        albedo = reduced / (1.0 - G + G * reduced)  # a' = a (1-g) / (1 - a g)
        mu_a, mu_sr = 1.0 - albedo, albedo * (1.0 - G)  # per mu_t = 1
        sigma_tr = np.sqrt(3.0 * mu_a * (mu_a + mu_sr))
        weight = np.exp(events * np.log(albedo))
        totals[j] = weight.sum() / photons
        xs = radii * sigma_tr  # ascending
        cumulative = np.cumsum(weight) / weight.sum()
        # bins of equal weight (BINS of them up to the TAIL quantile): density per bin centre
        edges = np.interp(np.linspace(0.0, TAIL, BINS + 1), cumulative, xs)
        edges[0] = 0.0
        centre = np.sqrt(0.5 * (edges[1:] ** 2 + edges[:-1] ** 2))
        log_density = np.log(TAIL / BINS / np.diff(edges))
        slope, icpt = np.polyfit(centre[-FIT:], log_density[-FIT:], 1)
        log_w = np.interp(np.sqrt(x), np.sqrt(centre), log_density)
        beyond = x > centre[-1]
        log_w[beyond] = icpt + slope * x[beyond]
        out[j] = np.exp(log_w)
        out[j] /= np.trapezoid(out[j], x)
    return x, out, totals


def main(photons=240_000):
    key = f"{photons}-{SEED}-{MAX_EVENTS}-{MAX_DEPTH:g}-{G}-{INDEX}"
    cache = Path(tempfile.gettempdir()) / f"white_mc_events-{key}.npz"  # the photons' exits
    if cache.exists():
        data = np.load(cache)
        radii, events, photons = data["radii"], data["events"], int(data["photons"])
    else:
        radii, events, photons = white_mc(photons, seed=SEED)
        np.savez(cache, radii=radii, events=events, photons=photons)
    x, w, totals = table(radii, events, photons)
    target = Path(__file__).resolve().parents[1] / "decaysim" / "data" / "subsurface_profile.npz"
    np.savez_compressed(
        target,
        u=U_NODES,
        x=x,
        w=w.astype(np.float32),
        total=totals,
        index=INDEX,
        g=G,
        photons=photons,
    )
    print(f"wrote {target}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 240_000)
