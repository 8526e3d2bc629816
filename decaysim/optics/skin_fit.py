"""Fit the two-layer skin model to measured reflectance spectra (NIST forearm data, DESIGN 4).

Data: Cooksey, Allen, Tsai, 'Reference data set of human skin reflectance', J. Res. NIST 122:26
(2017), doi:10.18434/M38597: CSV with ``#`` comment lines, a header ``wavelength_nm,<subject>...``
and one reflectance-factor column [1] per subject. Each subject is fitted independently by bounded
least squares (scipy ``least_squares``, trust-region reflective) on 400-700 nm; the Jacobian is
one batched forward evaluation of all parameter perturbations
(:func:`~decaysim.optics.skin_optics.skin_rt`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from decaysim.optics.skin_optics import SkinState, skin_rt

# The measured data stay outside the package: they are reference material, not ours to
# redistribute. ``validate skin-spectra`` reads them from $DECAYSIM_SHARED_DATA (the folder
# ``shared/data`` of the reference material) or from a CSV named on the command line.
NIST_RELATIVE = Path("skin_reflectance") / "nist_cooksey2017_forearm_odd_subjects.csv"


def nist_default() -> Path:
    """The NIST forearm CSV under $DECAYSIM_SHARED_DATA; ValueError when the variable is unset."""
    root = os.environ.get("DECAYSIM_SHARED_DATA")
    if not root:
        raise ValueError(
            "no reflectance CSV given and $DECAYSIM_SHARED_DATA is not set: pass "
            "the CSV path or point DECAYSIM_SHARED_DATA at the shared/data folder"
        )
    return Path(root) / NIST_RELATIVE


FIT_RANGE_NM = (400.0, 700.0)
# Free parameters with (start, lower, upper); the rest keep SkinState defaults.
FREE = {
    "melanosome_fraction": (0.03, 0.0, 0.5),
    "pheomelanin_fraction": (0.3, 0.0, 1.0),
    "blood_fraction": (0.02, 0.0, 0.2),
    "oxygen_saturation": (0.7, 0.0, 1.0),
    "vessel_radius": (0.01, 0.0, 0.2),
    "carotene": (1.0, 0.0, 100.0),
    "scattering_scale": (1.0, 0.2, 5.0),
    "dermis_thickness": (1.5, 0.1, 5.0),
}
FIT_QUAD_POINTS = 8  # angular points for the fit's forward model [1]


def load_spectra(path) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(wavelengths [nm] (W,), subject names, reflectance [1] (S, W)) from a NIST-layout CSV."""
    text = Path(path).read_text().splitlines()
    lines = [ln for ln in text if ln.strip() and not ln.startswith("#")]
    names = lines[0].split(",")[1:]
    data = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    if data.shape[1] != len(names) + 1:
        raise ValueError(f"{path}: {data.shape[1] - 1} data columns for {len(names)} names")
    return data[:, 0], names, data[:, 1:].T


def model(params: np.ndarray, wl: np.ndarray) -> np.ndarray:
    """Model reflectance [1] (..., W) for free-parameter vectors ``params`` (..., len(FREE)).

    Total (specular-included) reflectance for normal collimated incidence.
    """
    fields = {name: params[..., k] for k, name in enumerate(FREE)}
    return skin_rt(SkinState(**fields), wl, n_points=FIT_QUAD_POINTS).r_collimated


def fit_subject(wl: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best free-parameter vector and model spectrum [1] for one measured spectrum [1]."""
    start, lower, upper = (np.array(v, float) for v in zip(*FREE.values()))
    steps = 1e-4 * (upper - lower)

    def jac(x):
        probe = x + np.diag(np.where(x + steps <= upper, steps, -steps))
        values = model(np.vstack([x, probe]), wl)
        return ((values[1:] - values[0]) / np.diag(probe - x)[:, None]).T

    result = least_squares(
        lambda x: model(x, wl) - measured,
        start,
        jac=jac,
        bounds=(lower, upper),
        x_scale=upper - lower,
        xtol=1e-8,
        ftol=1e-10,
    )
    return result.x, model(result.x, wl)


def fit_file(path, plot_path=None) -> dict:
    """Fit every subject of a NIST-layout CSV; return fit statistics and per-subject results.

    Returns ``subjects`` (name -> dict of fitted parameters and ``rms`` [1]), ``rms_median``,
    ``rms_p90``, ``rms_max`` (RMS reflectance error [1] over 400-700 nm), ``wavelengths`` [nm],
    ``measured`` and ``fitted`` [1] (S, W). Writes a PNG of all fits when ``plot_path`` is given.
    """
    wl, names, refl = load_spectra(path)
    keep = (wl >= FIT_RANGE_NM[0]) & (wl <= FIT_RANGE_NM[1])
    wl, refl = wl[keep], refl[:, keep]
    subjects, fitted = {}, np.empty_like(refl)
    for i, name in enumerate(names):
        x, fitted[i] = fit_subject(wl, refl[i])
        rms = float(np.sqrt(np.mean((fitted[i] - refl[i]) ** 2)))
        subjects[name] = {**dict(zip(FREE, map(float, x))), "rms": rms}
    rms_all = np.array([s["rms"] for s in subjects.values()])
    result = {
        "subjects": subjects,
        "rms_median": float(np.median(rms_all)),
        "rms_p90": float(np.percentile(rms_all, 90)),
        "rms_max": float(rms_all.max()),
        "wavelengths": wl,
        "measured": refl,
        "fitted": fitted,
    }
    if plot_path is not None:
        plot_fits(result, plot_path)
    return result


def plot_fits(result: dict, path) -> None:
    """Write a PNG grid of measured (dots) and fitted (lines) spectra [1] vs wavelength [nm]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["subjects"])
    cols = 10
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(2.2 * cols, 1.8 * rows), sharex=True, sharey=True, squeeze=False
    )
    for ax, name, meas, fit in zip(axes.flat, names, result["measured"], result["fitted"]):
        ax.plot(result["wavelengths"], meas, ".", ms=2, color="0.4")
        ax.plot(result["wavelengths"], fit, "-", lw=1, color="C3")
        ax.set_title(f"{name} {100 * result['subjects'][name]['rms']:.2f}%", fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in axes.flat[len(names) :]:
        ax.axis("off")
    fig.suptitle(
        f"two-layer adding-doubling fit: RMS median {100 * result['rms_median']:.2f}%, "
        f"p90 {100 * result['rms_p90']:.2f}%, max {100 * result['rms_max']:.2f}%"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
