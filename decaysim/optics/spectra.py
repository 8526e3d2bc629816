"""Chromophore absorption and tissue scattering spectra of skin (DESIGN section 4).

Every function takes wavelengths ``wl`` [nm] (any shape, vectorised) and returns a coefficient of
the same shape in [1/cm]. Tabulated spectra come from the package's derived tables
(``decaysim/data/*.csv``, written by ``scripts/derive_spectra.py``, sources cited in each table's
header and in the docstrings below); analytic spectra cite their model. Tabulated spectra are
defined on 380-780 nm: wavelengths outside raise ``ValueError``.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

import numpy as np

LN10 = np.log(10.0)
TABLE_RANGE_NM = (380.0, 780.0)
HAEMOGLOBIN_G_PER_L = 150.0  # whole-blood haemoglobin concentration [g/L]
HAEMOGLOBIN_G_PER_MOL = 64500.0  # haemoglobin tetramer molar mass [g/mol]


@cache
def _table(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(wavelength [nm], columns (k, n)) of ``decaysim/data/<name>``; ``#`` lines are comments."""
    with resources.files("decaysim").joinpath("data", name).open("r") as fh:
        rows = [line for line in fh if line.strip() and not line.startswith("#")]
    data = np.loadtxt(rows[1:], delimiter=",", ndmin=2)
    return data[:, 0], data[:, 1:].T


def _lookup(name: str, column: int, wl, fill_right: float | None = None) -> np.ndarray:
    """Linear interpolation of table ``name`` column ``column`` at ``wl`` [nm].

    Wavelengths outside 380-780 nm raise ``ValueError``. Inside that range but beyond the table's
    own end, ``fill_right`` is returned when given, else ``ValueError``.
    """
    wl = np.asarray(wl, dtype=float)
    grid, cols = _table(name)
    lo, hi = TABLE_RANGE_NM
    if fill_right is None:
        lo, hi = max(lo, grid[0]), min(hi, grid[-1])
    if wl.size and (wl.min() < lo or wl.max() > hi):
        raise ValueError(
            f"wavelengths must lie in [{lo:g}, {hi:g}] nm for {name}; got "
            f"[{wl.min():g}, {wl.max():g}] nm"
        )
    return np.interp(wl, grid, cols[column], right=fill_right)


def _whole_blood(epsilon_per_molar: np.ndarray) -> np.ndarray:
    """mu_a [1/cm] of whole blood (150 g/L haemoglobin) from a decadic epsilon [cm^-1/M]."""
    return LN10 * epsilon_per_molar * HAEMOGLOBIN_G_PER_L / HAEMOGLOBIN_G_PER_MOL


def oxyhaemoglobin_blood(wl) -> np.ndarray:
    """Absorption coefficient [1/cm] of fully oxygenated whole blood (150 g/L) at ``wl`` [nm].

    ``mu_a = ln(10) eps_HbO2(lambda) 150 g/L / 64500 g/mol``; eps from S. Prahl's (OMLC)
    compilation of Gratzer and Kollias data.
    """
    return _whole_blood(_lookup("haemoglobin_prahl.csv", 0, wl))


def deoxyhaemoglobin_blood(wl) -> np.ndarray:
    """Absorption coefficient [1/cm] of fully deoxygenated whole blood (150 g/L) at ``wl`` [nm].

    Prahl (OMLC) compilation of Gratzer and Kollias data, as :func:`oxyhaemoglobin_blood`.
    """
    return _whole_blood(_lookup("haemoglobin_prahl.csv", 1, wl))


def _zijlstra_blood(name: str, wl) -> np.ndarray:
    """Whole-blood mu_a [1/cm] from a Zijlstra table, extended below its 450 nm start.

    Zijlstra et al. (1991, 2000) tabulate 450-800 nm only. Below 450 nm the Prahl
    deoxyhaemoglobin spectrum, scaled to continuity at the table start, stands in (an
    approximation: it places the Soret band at 430 nm; methaemoglobin's lies near 405 nm).
    """
    wl = np.asarray(wl, dtype=float)
    grid, cols = _table(name)
    start = grid[0]
    scale = cols[0][0] / _lookup("haemoglobin_prahl.csv", 1, start)
    below = wl < start
    eps = np.where(
        below,
        scale * _lookup("haemoglobin_prahl.csv", 1, np.where(below, wl, start)),
        _lookup(name, 0, np.where(below, start, wl)),
    )
    return _whole_blood(eps)


def methaemoglobin_blood(wl) -> np.ndarray:
    """Absorption coefficient [1/cm] of whole blood (150 g/L) as methaemoglobin (Hi), ``wl`` [nm].

    Zijlstra, Buursma & Meeuwsen-van der Roest, Clin. Chem. 37 (1991) / Zijlstra et al. (2000),
    per-tetramer absorptivity; below 450 nm see :func:`_zijlstra_blood`.
    """
    return _zijlstra_blood("methaemoglobin_zijlstra.csv", wl)


def sulfhaemoglobin_blood(wl) -> np.ndarray:
    """Absorption coefficient [1/cm] of whole blood (150 g/L) as sulfhaemoglobin, ``wl`` [nm].

    Zijlstra et al., Clin. Chem. 37 (1991) / (2000), per-tetramer absorptivity; below 450 nm see
    :func:`_zijlstra_blood`.
    """
    return _zijlstra_blood("sulfhaemoglobin_zijlstra.csv", wl)


def water(wl) -> np.ndarray:
    """Absorption coefficient [1/cm] of pure water at ``wl`` [nm] (Segelstein 1981, M.S. thesis)."""
    return _lookup("water_segelstein.csv", 0, wl)


def bilirubin(wl, concentration_umol_per_l) -> np.ndarray:
    """Absorption coefficient [1/cm] of bilirubin at ``concentration_umol_per_l`` [umol/L].

    PhotochemCAD 2.1a (Du et al. 1998) spectrum in chloroform scaled to 55,000 cm^-1/M at
    450.8 nm; zero beyond the table's 700 nm end (bilirubin does not absorb there).
    """
    eps = _lookup("bilirubin_photochemcad.csv", 0, wl, fill_right=0.0)
    return LN10 * eps * np.asarray(concentration_umol_per_l, dtype=float) * 1e-6


def beta_carotene(wl, concentration_umol_per_l) -> np.ndarray:
    """Absorption coefficient [1/cm] of beta-carotene at ``concentration_umol_per_l`` [umol/L].

    PhotochemCAD 2.1a (Du et al. 1998) spectrum in hexane scaled to 139,500 cm^-1/M at 451 nm;
    zero beyond the table's 700 nm end.
    """
    eps = _lookup("beta_carotene_photochemcad.csv", 0, wl, fill_right=0.0)
    return LN10 * eps * np.asarray(concentration_umol_per_l, dtype=float) * 1e-6


def eumelanin(wl) -> np.ndarray:
    """Absorption coefficient [1/cm] inside a eumelanin-filled melanosome: 6.6e11 lambda^-3.33.

    Donner & Jensen, 'A spectral BSSRDF for shading human skin', EGSR 2006 (``wl`` [nm]).
    """
    return 6.6e11 * np.asarray(wl, dtype=float) ** -3.33


def pheomelanin(wl) -> np.ndarray:
    """Absorption coefficient [1/cm] inside a pheomelanin-filled melanosome: 2.9e15 lambda^-4.75.

    Donner & Jensen (2006) (``wl`` [nm]).
    """
    return 2.9e15 * np.asarray(wl, dtype=float) ** -4.75


def skin_baseline(wl) -> np.ndarray:
    """Baseline absorption [1/cm] of bloodless skin: 0.244 + 85.3 exp(-(lambda - 154)/66.2).

    Donner & Jensen (2006) after Jacques; ``wl`` [nm].
    """
    return 0.244 + 85.3 * np.exp(-(np.asarray(wl, dtype=float) - 154.0) / 66.2)


def reduced_scattering(wl, a_per_cm: float, f_rayleigh: float, b_mie: float) -> np.ndarray:
    """Reduced scattering coefficient mu_s' [1/cm] at ``wl`` [nm] (Jacques 2013).

    ``mu_s' = a (f_Ray (lambda/500)^-4 + (1 - f_Ray) (lambda/500)^-b_Mie)`` with ``a`` [1/cm] the
    value at 500 nm. S. L. Jacques, 'Optical properties of biological tissues: a review',
    Phys. Med. Biol. 58:R37 (2013).
    """
    x = np.asarray(wl, dtype=float) / 500.0
    return a_per_cm * (f_rayleigh * x**-4.0 + (1.0 - f_rayleigh) * x**-b_mie)


# Jacques (2013) table 2 fits: (a [1/cm], f_Ray [1], b_Mie [1]).
EPIDERMIS_SCATTERING = (66.7, 0.29, 0.689)
DERMIS_SCATTERING = (43.6, 0.41, 0.562)
