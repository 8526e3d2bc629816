"""Chromophores of photographed skin: region estimates with uncertainty, and per-pixel maps.

The photograph is read and ColorChecker-corrected as in ``decaysim compare``
(:func:`~decaysim.analysis.compare.correct_photograph`), so that its linear sRGB is a reflectance
factor under D65. Two estimates go back through the skin model from there:

* per region (:func:`estimate_regions`): the region's mean colour is fitted through the exact
  adding-doubling model (:func:`decaysim.optics.skin_fit.fit_colour`), which gives the
  reflectance spectrum the model can produce for that colour and the per-chromophore
  uncertainty from the fit Jacobian and the measurement uncertainty
  (:func:`measurement_sigma`: the chart's held-out residual and the pixels' standard error);
* per pixel (:func:`chromophore_maps`): every pixel is fitted through the differentiable Dr.Jit
  model (:class:`decaysim.optics.skin_ad.SkinColourModel`, AD Jacobians), with the priors of
  :data:`~decaysim.optics.skin_fit.CHROMOPHORES` keeping the chromophores in physiological
  ranges; written as EXR layers and a picture.

Assumption of both: the region is lit like the chart (same irradiance and direction) and seen
without strong highlights; shading or a glossy highlight is read as a change of colour. Three
colour channels determine at most three chromophores: with all five free, the uncertainty of
methaemoglobin, bilirubin and oxygen saturation stays near their prior widths, and the reports
say so through ``sd``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from decaysim.analysis.compare import correct_photograph, read_linear_rgb
from decaysim.analysis.photo.regions import read_regions
from decaysim.optics.colour import delta_e00, linear_srgb_to_lab, srgb_encode
from decaysim.optics.skin_fit import (
    CHROMOPHORES,
    COLOUR_FREE,
    CONVERGED_DE00,
    RELATIVE_NOISE_FLOOR,
    SMOOTH_SPECULAR,
    fit_colour,
)

UNITS = {
    "melanosome_fraction": "1",
    "blood_fraction": "1",
    "oxygen_saturation": "1",
    "methaemoglobin_fraction": "1",
    "bilirubin": "umol/L",
}


def measurement_sigma(pixels: np.ndarray, checker: dict | None) -> np.ndarray:
    """Standard uncertainty (3,) [linear sRGB] of the mean of (N, 3) corrected pixels.

    The correction's held-out relative RMS error per channel (``checker["methods"][method]
    ["held_out_relative_rms_rgb"]``, or :data:`~decaysim.optics.skin_fit.RELATIVE_NOISE_FLOOR`
    without a chart) times the mean, added in quadrature to the standard error of the mean.
    """
    mean = pixels.mean(axis=0)
    relative = (
        np.full(3, RELATIVE_NOISE_FLOOR)
        if checker is None
        else np.array(checker["methods"][checker["method"]]["held_out_relative_rms_rgb"])
    )
    standard_error = pixels.std(axis=0) / np.sqrt(len(pixels))
    return np.sqrt((np.maximum(relative, RELATIVE_NOISE_FLOOR) * mean) ** 2 + standard_error**2)


def read_corrected(photo_path, regions_path, colorchecker: str, correction: str):
    """The ColorChecker-corrected photograph (H, W, 3) [linear sRGB], its (H, W) region labels
    (all 1 without ``regions_path``), the chart report (or ``None``) and the notes."""
    photo = read_linear_rgb(photo_path)
    labels = (
        np.ones(photo.shape[:2], np.int64)
        if regions_path is None
        else read_regions(regions_path, photo.shape[:2])
    )
    photo, checker, _, notes = correct_photograph(
        photo, photo_path, colorchecker=colorchecker, correction=correction
    )
    if colorchecker == "off":
        notes.append("no colour correction: the photograph is taken as a D65 reflectance factor")
    return photo, labels, checker, notes


def _report_head(photo_path, regions_path, notes, checker, free) -> dict:
    """The report keys shared by :func:`estimate_regions` and :func:`chromophore_maps`."""
    return {
        "photo": os.fspath(photo_path),
        "regions_file": None if regions_path is None else os.fspath(regions_path),
        "notes": notes,
        "colorchecker": checker,
        "free": list(free),
    }


def estimate_regions(
    photo_path,
    regions_path=None,
    *,
    colorchecker: str = "require",
    correction: str = "Finlayson 2015",
    free=COLOUR_FREE,
    specular: float = SMOOTH_SPECULAR,
    out_dir="estimate",
) -> dict:
    """Chromophore state and reflectance spectrum of each region of a photograph.

    ``regions_path``: region file (:func:`~decaysim.analysis.photo.regions.read_regions`; none:
    the whole image). ``colorchecker``: ``"require"`` (default: the estimate needs reflectance
    units), ``"auto"`` or ``"off"``. ``free``: chromophores fitted (the others keep the
    :class:`~decaysim.optics.skin_optics.SkinState` defaults). ``specular`` [1]: see
    :func:`~decaysim.optics.skin_fit.observed_reflectance`.

    Writes ``report.json`` (the returned dict) and ``estimate.png`` (fitted spectra with their
    1-sd band, measured vs model colour) to ``out_dir``. Report keys: ``photo``, ``regions_file``,
    ``notes``, ``colorchecker``, ``free``, ``units``, ``regions`` (label -> ``n_pixels``,
    ``measured_rgb``, ``sigma_rgb`` and :func:`~decaysim.optics.skin_fit.fit_colour`'s keys;
    a fit that does not converge has ``estimate``, ``sd`` and ``interval_95`` ``None`` and says
    why in ``message``), ``files``.
    """
    photo, labels, checker, notes = read_corrected(
        photo_path, regions_path, colorchecker, correction
    )
    regions = {}
    for label in np.unique(labels[labels > 0]):
        pixels = photo[labels == label]
        rgb = pixels.mean(axis=0)
        sigma = measurement_sigma(pixels, checker)
        entry = {"n_pixels": len(pixels), "measured_rgb": rgb.tolist(), "sigma_rgb": sigma.tolist()}
        if np.any(rgb <= 0):
            entry.update(converged=False, message="the region's mean colour is not positive")
            entry.update(estimate=None, sd=None, interval_95=None)
        else:
            entry.update(fit_colour(rgb, sigma_rgb=sigma, free=tuple(free), specular=specular))
            if not entry["converged"]:
                entry.update(estimate=None, sd=None, interval_95=None)
        regions[str(int(label))] = entry
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {name: str(out / name) for name in ("report.json", "estimate.png")}
    _plot_regions(files["estimate.png"], regions)
    report = {
        **_report_head(photo_path, regions_path, notes, checker, free),
        "units": {name: UNITS[name] for name in free},
        "regions": regions,
        "files": files,
    }
    Path(files["report.json"]).write_text(json.dumps(report, indent=2))
    return report


def _plot_regions(path, regions: dict) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for label, region in regions.items():
        if "reflectance" not in region:
            continue
        wl, r = np.array(region["wavelengths_nm"]), np.array(region["reflectance"])
        sd = np.array(region["reflectance_sd"])
        (line,) = ax.plot(wl, r, label=f"region {label}" + ("" if region["converged"] else " (!)"))
        ax.fill_between(wl, r - sd, r + sd, color=line.get_color(), alpha=0.25, lw=0)
        swatch = srgb_encode(np.array([region["measured_rgb"], region["model_rgb"]]))
        ax.scatter([wl[-1] + 15, wl[-1] + 30], [r[-1]] * 2, c=swatch, s=120, marker="s")
    ax.set(xlabel="wavelength [nm]", ylabel="reflectance factor [1]")
    ax.set_title("skin-model spectra matching the regions (band: 1 sd); squares: measured, model")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=120)


def chromophore_maps(
    photo_path,
    regions_path=None,
    *,
    colorchecker: str = "require",
    correction: str = "Finlayson 2015",
    free=tuple(CHROMOPHORES),
    specular: float = SMOOTH_SPECULAR,
    binning: int = 1,
    out_dir="chromophore_maps",
) -> dict:
    """Per-pixel chromophore maps of the selected pixels of a photograph.

    The corrected photograph is averaged over ``binning`` x ``binning`` blocks (a pixel of the
    maps is selected when any of its block is); every selected pixel is fitted by
    :func:`decaysim.optics.skin_ad.fit_colours` with the measurement uncertainty of the chart
    (:func:`measurement_sigma` of the single pixel). Other arguments as :func:`estimate_regions`.

    Writes to ``out_dir``: ``chromophores.exr`` (one channel per chromophore of
    :data:`~decaysim.optics.skin_fit.CHROMOPHORES` in its unit, ``<name>.sd`` its standard
    uncertainty, ``dE00`` the model-to-measurement CIEDE2000 and ``converged`` 1/0; NaN outside
    the selection and, for the chromophores, where the fit did not converge), ``chromophores.png``
    and ``report.json`` (the returned dict: ``photo``, ``regions_file``, ``notes``,
    ``colorchecker``, ``free``, ``size`` of the maps, ``n_pixels``, ``converged_fraction``,
    ``summary`` (name -> median and 5/95th percentiles over the converged pixels, ``None`` when
    none converged), ``files``).
    """
    from decaysim.io.files import write_exr
    from decaysim.optics.skin_ad import SkinColourModel, fit_colours

    if not (isinstance(binning, int) and binning >= 1):
        raise ValueError(f"binning must be an integer >= 1, got {binning!r}")
    photo, labels, checker, notes = read_corrected(
        photo_path, regions_path, colorchecker, correction
    )
    h, w = (np.array(photo.shape[:2]) // binning) * binning
    if h == 0 or w == 0:
        raise ValueError(
            f"binning {binning} exceeds the photograph's size {photo.shape[1]}x{photo.shape[0]}"
        )
    blocks = photo[:h, :w].reshape(h // binning, binning, w // binning, binning, 3).mean((1, 3))
    inside = (labels[:h, :w] > 0).reshape(h // binning, binning, w // binning, binning).any((1, 3))
    pixels = blocks[inside]
    if not inside.any():
        raise ValueError(f"{regions_path}: no pixel selected after binning {binning}")
    relative = measurement_sigma(np.ones((1, 3)), checker)  # the chart's relative uncertainty
    positive = np.all(pixels > 0, axis=1)
    fit = fit_colours(
        SkinColourModel(specular=specular),
        np.where(positive[:, None], pixels, 1.0),
        relative * np.abs(pixels) + 1e-6,
        free=tuple(free),
    )
    de = delta_e00(linear_srgb_to_lab(fit["model_rgb"]), linear_srgb_to_lab(pixels))
    converged = positive & (de <= CONVERGED_DE00)
    layers = {}
    for k, name in enumerate(CHROMOPHORES):
        for key, values in ((name, fit["estimate"][:, k]), (f"{name}.sd", fit["sd"][:, k])):
            layer = np.full(inside.shape, np.nan)
            layer[inside] = np.where(converged, values, np.nan)
            layers[key] = layer
    for key, values in (("dE00", de), ("converged", converged.astype(float))):
        layers[key] = np.full(inside.shape, np.nan)
        layers[key][inside] = values
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {n: str(out / n) for n in ("report.json", "chromophores.exr", "chromophores.png")}
    write_exr(files["chromophores.exr"], layers)
    _plot_maps(files["chromophores.png"], blocks, layers)
    summary = {
        name: None
        if not converged.any()
        else dict(
            zip(
                ("p5", "median", "p95"),
                np.percentile(layers[name][inside][converged], [5, 50, 95]).tolist(),
            )
        )
        for name in CHROMOPHORES
    }
    if not converged.all():
        notes.append(
            f"{int((~converged).sum())} of {converged.size} pixels did not converge "
            f"(model-to-measurement dE00 > {CONVERGED_DE00}): NaN in the maps"
        )
    report = {
        **_report_head(photo_path, regions_path, notes, checker, free),
        "size": list(inside.shape),
        "n_pixels": int(inside.sum()),
        "converged_fraction": float(converged.mean()),
        "summary": summary,
        "files": files,
    }
    Path(files["report.json"]).write_text(json.dumps(report, indent=2))
    return report


def _plot_maps(path, photo: np.ndarray, layers: dict) -> None:
    """The corrected photograph and one map per chromophore, cropped to the selected pixels."""
    from matplotlib.figure import Figure

    rows, cols = np.nonzero(np.isfinite(layers["dE00"]))
    crop = np.s_[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    h, w = photo[crop].shape[:2]
    fig = Figure(figsize=(3.0 * 6, 3.0 * h / w + 1.0), layout="constrained")
    ax = fig.add_subplot(1, 6, 1)
    ax.imshow(srgb_encode(photo[crop]))
    ax.set_title("photo (corrected)", fontsize=9)
    ax.set_axis_off()
    for k, name in enumerate(CHROMOPHORES):
        ax = fig.add_subplot(1, 6, k + 2)
        _, _, low, high = CHROMOPHORES[name]
        values = layers[name][crop]
        finite = values[np.isfinite(values)]
        top = float(np.percentile(finite, 99)) if finite.size else high
        image = ax.imshow(values, cmap="viridis", vmin=low, vmax=max(top, low + 1e-6))
        fig.colorbar(image, ax=ax, location="bottom", shrink=0.9, label=f"[{UNITS[name]}]")
        ax.set_title(name.replace("_", " "), fontsize=9)
        ax.set_axis_off()
    fig.savefig(path, dpi=110)
