"""Slab physics of the film path's references: adding-doubling (``skin_optics``) and the tests'
own photon Monte Carlo (tests/mc_slab.py) against the standard slab, and against each other on
the dermis the film path's profile widths come from."""

import numpy as np
from mc_slab import slab_mc

from decaysim.optics.skin_optics import TISSUE_INDEX, Layer, SkinState, layered_rt, skin_layers

# van de Hulst (1980) / MCML (Wang, Jacques, Zheng 1995) standard slab: n = 1, mu_a = 10 /cm,
# mu_s = 90 /cm, g = 0.75, 0.2 mm: total diffuse reflectance and total transmittance.
STANDARD = {"R": 0.09739, "T": 0.66096}


def test_standard_slab_by_adding_doubling_and_monte_carlo():
    """Adding-doubling and the Monte Carlo both reproduce the standard slab within 0.003."""
    slab = Layer(np.array(10.0), np.array(90.0), np.array(0.75), np.array(0.2))
    rt = layered_rt([slab], n_tissue=1.0, n_above=1.0, n_below=1.0)
    assert abs(rt.r_collimated - STANDARD["R"]) <= 0.003, rt
    assert abs(rt.t_collimated - STANDARD["T"]) <= 0.003, rt
    r, t, _ = slab_mc(10.0, 90.0, 0.75, 0.2, n=1.0, photons=200_000)
    assert abs(r - STANDARD["R"]) <= 0.003, r
    assert abs(t - STANDARD["T"]) <= 0.003, t


def test_monte_carlo_dermis_matches_adding_doubling():
    """A thick pale dermis (n = 1.4, its 550 nm coefficients, HG g = 0.85) reflects in the Monte
    Carlo what adding-doubling gives (diffuse part, specular subtracted) within 0.01: the Monte
    Carlo is a sound independent reference for the profile's lateral transport."""
    dermis = skin_layers(SkinState(), np.array([550.0]))[1]
    mu_a, mu_s = float(dermis.mu_a[0]), float(dermis.mu_s[0])
    g = float(np.ravel(dermis.g)[0])
    thick = Layer(np.array(mu_a), np.array(mu_s), np.array(g), np.array(20.0))
    rt = layered_rt([thick], n_tissue=TISSUE_INDEX)
    specular = ((TISSUE_INDEX - 1) / (TISSUE_INDEX + 1)) ** 2
    r, _, _ = slab_mc(mu_a, mu_s, g, np.inf, n=TISSUE_INDEX, photons=40_000)
    assert abs(r - (rt.r_collimated - specular)) <= 0.01, (r, rt.r_collimated - specular)
