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

from decaysim.optics.skin_optics import SKIN_PARAMETERS, SkinState, skin_rt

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


# Chromophores estimated from a photographed colour: (prior mean, prior sd, lower, upper), in the
# units of SkinState. The bounds are the physiological and post-mortem ranges; the priors are
# broad Gaussians that only matter where three colour channels cannot tell the chromophores
# apart. Melanosome fraction 1.3-43 % from light to dark skin (Jacques 2013, Phys. Med. Biol.
# 58:R37); dermal blood 0.2-7 % living (Jacques 2013), several times that in livor patches;
# methaemoglobin < 2 % of haemoglobin living, rising after death (F17 6.6); serum bilirubin
# < 20 umol/L normal, up to several hundred in jaundice.
CHROMOPHORES = {
    "melanosome_fraction": (0.05, 0.15, 0.0, 0.5),
    "blood_fraction": (0.03, 0.10, 0.0, 0.5),
    "oxygen_saturation": (0.6, 0.4, 0.0, 1.0),
    "methaemoglobin_fraction": (0.0, 0.1, 0.0, 1.0),
    "bilirubin": (10.0, 30.0, 0.0, 1000.0),
}
COLOUR_FREE = ("melanosome_fraction", "blood_fraction", "oxygen_saturation")
"""Chromophores a region fit frees by default: three colour channels determine three."""
SMOOTH_SPECULAR = 0.0278  # Fresnel F(1) of skin (n = 1.4) at normal incidence [1]
COLOUR_NM = (380.0, 780.0, 5.0)  # spectral grid of the colour fit [nm]
CONVERGED_DE00 = 0.5  # model-to-measurement CIEDE2000 up to which a fit counts as converged
RELATIVE_NOISE_FLOOR = 0.002  # relative [linear sRGB] uncertainty when none is given [1]


def colour_grid() -> np.ndarray:
    """Wavelengths [nm] of the colour fit (:data:`COLOUR_NM`)."""
    return np.arange(COLOUR_NM[0], COLOUR_NM[1] + 1e-9, COLOUR_NM[2])


def observed_reflectance(state: SkinState, wl, *, specular: float = SMOOTH_SPECULAR):
    """Reflectance factor [1] a chart-corrected camera sees, shape ``state.shape + wl.shape``:
    the subsurface reflectance (total normal-incidence reflectance minus the Fresnel part,
    :func:`~decaysim.optics.skin_optics.skin_rt`) plus a neutral ``specular`` part [1]
    (default: a smooth surface's F(1), so the total; 0 for cross-polarised photographs)."""
    return skin_rt(state, wl).r_collimated - SMOOTH_SPECULAR + specular


def _colour_residuals(x, free, base, wl, rgb, sigma, specular):
    from decaysim.optics.appearance.skin import spectrum_to_rgb

    fields = {n: getattr(base, n) for n in SKIN_PARAMETERS}
    fields.update({name: x[..., k] for k, name in enumerate(free)})
    spectrum = observed_reflectance(SkinState(**fields), wl, specular=specular)
    prior = np.array([CHROMOPHORES[n][:2] for n in free])
    data = (spectrum_to_rgb(spectrum, wl) - rgb) / sigma
    return np.concatenate([data, (x - prior[:, 0]) / prior[:, 1]], axis=-1), spectrum


def fit_colour(
    rgb,
    *,
    sigma_rgb=None,
    free=COLOUR_FREE,
    base: SkinState | None = None,
    specular: float = SMOOTH_SPECULAR,
) -> dict:
    """Chromophore state whose modelled colour matches a measured [linear sRGB] colour.

    The measurement ``rgb`` (3,) is the chart-corrected mean of a photographed skin region; the
    model is :func:`observed_reflectance` of ``base`` (default :class:`SkinState`) with the
    chromophores ``free`` (keys of :data:`CHROMOPHORES`) replaced, integrated to linear sRGB
    under D65 on :func:`colour_grid`. Maximum a posteriori by bounded least squares (scipy
    ``least_squares``, trust-region reflective) of the whitened colour residual, ``(model -
    rgb)/sigma_rgb``, and the Gaussian priors of :data:`CHROMOPHORES`. ``sigma_rgb`` (3,) [linear
    sRGB] is the measurement's standard uncertainty (e.g. chart residual and pixel noise, see
    :func:`decaysim.analysis.photo.estimate.measurement_sigma`); default
    :data:`RELATIVE_NOISE_FLOOR` of ``rgb``.

    Returns ``converged`` (model colour within :data:`CONVERGED_DE00` of the measurement and
    the optimiser's success), ``message``, ``estimate`` (name -> value), ``sd`` (name ->
    standard uncertainty from the Laplace approximation ``(J^T J)^-1`` of the whitened
    residuals at the optimum: the fit Jacobian and the measurement uncertainty), ``interval_95``
    (name -> [low, high], +-1.96 sd clipped to the bounds), ``correlation`` (matrix over
    ``free``), ``model_rgb``, ``dE00`` (model vs measurement), ``wavelengths_nm``,
    ``reflectance`` and ``reflectance_sd`` [1] (the fitted spectrum and its propagated
    uncertainty).
    """
    from decaysim.optics.appearance.skin import spectrum_to_rgb
    from decaysim.optics.colour import delta_e00, linear_srgb_to_lab

    rgb = np.asarray(rgb, float)
    unknown = [n for n in free if n not in CHROMOPHORES]
    if unknown or not free:
        raise ValueError(
            f"free chromophores {unknown or list(free)} not among {list(CHROMOPHORES)}"
        )
    if rgb.shape != (3,) or not np.all(np.isfinite(rgb)) or np.any(rgb <= 0):
        raise ValueError(f"rgb must be 3 finite positive linear-sRGB values, got {rgb.tolist()}")
    sigma = RELATIVE_NOISE_FLOOR * rgb if sigma_rgb is None else np.asarray(sigma_rgb, float)
    base = SkinState() if base is None else base
    wl = colour_grid()
    start, _, lower, upper = (np.array(v, float) for v in zip(*(CHROMOPHORES[n] for n in free)))
    steps = 1e-5 * (upper - lower)
    args = (free, base, wl, rgb, sigma, specular)

    def jac(x):
        probe = x + np.diag(np.where(x + steps <= upper, steps, -steps))
        values = _colour_residuals(np.vstack([x, probe]), *args)[0]
        return ((values[1:] - values[0]) / np.diag(probe - x)[:, None]).T

    result = least_squares(
        lambda x: _colour_residuals(x, *args)[0],
        np.clip(start, lower, upper),
        jac=jac,
        bounds=(lower, upper),
        x_scale=upper - lower,
        xtol=1e-10,
        ftol=1e-12,
    )
    x = result.x
    spectrum = _colour_residuals(x, *args)[1]
    model_rgb = spectrum_to_rgb(spectrum, wl)
    de = float(delta_e00(linear_srgb_to_lab(model_rgb), linear_srgb_to_lab(rgb)))
    cov = np.linalg.pinv(result.jac.T @ result.jac)
    sd = np.sqrt(np.diag(cov))
    # spectrum Jacobian by the same finite differences, for the propagated spectral band
    probe = x + np.diag(np.where(x + steps <= upper, steps, -steps))
    probed = _colour_residuals(probe, *args)[1]
    d_spectrum = (probed - spectrum) / np.diag(probe - x)[:, None]  # (k, W)
    converged = bool(result.success) and de <= CONVERGED_DE00
    return {
        "converged": converged,
        "message": result.message
        if converged
        else f"no skin state reproduces the colour: model-to-measurement dE00 {de:.2f} > "
        f"{CONVERGED_DE00} ({result.message})",
        "estimate": dict(zip(free, map(float, x))),
        "sd": dict(zip(free, map(float, sd))),
        "interval_95": {
            n: [float(max(lo, v - 1.96 * s)), float(min(hi, v + 1.96 * s))]
            for n, v, s, lo, hi in zip(free, x, sd, lower, upper)
        },
        "correlation": (cov / np.outer(sd, sd)).tolist(),
        "model_rgb": model_rgb.tolist(),
        "dE00": de,
        "wavelengths_nm": wl.tolist(),
        "reflectance": spectrum.tolist(),
        "reflectance_sd": np.sqrt(np.einsum("kw,kl,lw->w", d_spectrum, cov, d_spectrum)).tolist(),
    }
