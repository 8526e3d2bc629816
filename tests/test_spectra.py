"""Chromophore spectra: package tables against known spectral features and analytic models."""

import numpy as np
import pytest

from decaysim.optics import spectra

WL = np.arange(380.0, 781.0, 1.0)


def sign_changes(values, wl):
    """Wavelengths [nm] where ``values`` changes sign."""
    idx = np.flatnonzero(np.diff(np.sign(values)) != 0)
    return wl[idx]


def test_haemoglobin_isosbestic_points():
    # Known HbO2/Hb isosbestic points in the visible (Prahl; Zijlstra 2000): ~500, 529, 545, 570,
    # 584 nm (plus the Soret-side crossing near 422 nm).
    diff = spectra.oxyhaemoglobin_blood(WL) - spectra.deoxyhaemoglobin_blood(WL)
    found = sign_changes(diff, WL)
    for expected in (422, 500, 529, 545, 570, 584):
        assert np.min(np.abs(found - expected)) <= 4, (expected, found)


def test_haemoglobin_soret_and_q_bands():
    assert 410 <= WL[np.argmax(spectra.oxyhaemoglobin_blood(WL))] <= 418
    assert 428 <= WL[np.argmax(spectra.deoxyhaemoglobin_blood(WL))] <= 434
    q = (WL >= 560) & (WL <= 600)
    assert 574 <= WL[q][np.argmax(spectra.oxyhaemoglobin_blood(WL)[q])] <= 580


def test_met_and_sulfhaemoglobin_red_bands():
    red = (WL >= 600) & (WL <= 700)
    assert 625 <= WL[red][np.argmax(spectra.methaemoglobin_blood(WL)[red])] <= 640
    assert 612 <= WL[red][np.argmax(spectra.sulfhaemoglobin_blood(WL)[red])] <= 625


def test_zijlstra_extension_is_continuous():
    below, at = spectra.methaemoglobin_blood(np.array([450.0 - 1e-6, 450.0]))
    assert below == pytest.approx(at, rel=1e-6)


def test_bilirubin_and_carotene_scaling():
    # PhotochemCAD spectra are scaled to 55,000 (450.8 nm) and 139,500 (451 nm) cm^-1/M.
    bil = spectra.bilirubin(450.8, 1e6) / np.log(10)
    car = spectra.beta_carotene(451.0, 1e6) / np.log(10)
    assert bil == pytest.approx(55000, rel=0.02)
    assert car == pytest.approx(139500, rel=0.02)
    assert spectra.bilirubin(750.0, 100.0) == 0.0


def test_water_absorption_rises_into_the_red():
    mu = spectra.water(np.array([550.0, 650.0, 750.0]))
    assert np.all(np.diff(mu) > 0)
    assert 0.015 < mu[-1] < 0.04  # ~0.026 /cm at 750 nm (Hale & Querry 1973)


def test_analytic_spectra_follow_their_power_laws():
    wl = np.array([450.0, 650.0])

    def slope(f):
        return np.log(f(wl)[1] / f(wl)[0]) / np.log(wl[1] / wl[0])

    assert slope(spectra.eumelanin) == pytest.approx(-3.33)
    assert slope(spectra.pheomelanin) == pytest.approx(-4.75)
    assert spectra.reduced_scattering(500.0, *spectra.DERMIS_SCATTERING) == pytest.approx(43.6)
    assert spectra.skin_baseline(1e4) == pytest.approx(0.244)


def test_tables_reject_wavelengths_outside_their_range():
    with pytest.raises(ValueError, match="nm"):
        spectra.water(np.array([300.0, 500.0]))
    with pytest.raises(ValueError, match="nm"):
        spectra.oxyhaemoglobin_blood(800.0)
