"""Time since death (and run parameters) from photographed region colours: a derivative-free
grid search over a precomputed family of runs, with credible intervals.

The family holds, for K runs that differ in their parameters (e.g. livor transport or oxygen
rates, or drying time), the mean [CIE Lab D65] colour of one body region at T output times.
For each run and each observation the colour is interpolated linearly in time on a fine grid of
:data:`TIME_POINTS` times and compared with the observation by CIEDE2000; the likelihood is
Gaussian in that distance, ``exp(-dE00^2 / (2 sigma^2))``, with ``sigma`` [dE00] the
observation's uncertainty (chart residual, region spread and the model's own error, in
quadrature). Priors: uniform over the runs and, per observation, uniform in time over the
family's time span (or a known time). The observations share the run parameters and have their
own times, so the posterior of run k is the product over the observations of each one's
likelihood integrated over its time, and the posterior of an observation's time is the mixture
over the runs. Every (run, time) pair is evaluated: the search is exhaustive on the grid, needs
no gradients, and cannot end in a local optimum. Intervals are 95 % highest-density credible
intervals of the time posteriors (the hull of the most probable grid times that hold 95 % of
the probability: it always holds the posterior mode, also where the posterior piles up at an
end of the span, which an equal-tailed interval cuts off); an interval that reaches both ends
of the family's span says that the colour does not tell the time.

:func:`family_from_runs` builds the family from run folders and a region (in UV space, or a
named body region): the region's mean colour as a chart-corrected photograph of the skin
shows it, at every output.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from decaysim.optics.colour import delta_e00
from decaysim.optics.skin_fit import SMOOTH_SPECULAR

TIME_POINTS = 2001  # grid of the time posteriors [1]
CREDIBLE = 0.95  # probability of the reported intervals [1]


def _interpolate(times_h: np.ndarray, lab: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(K, T, 3) colours at ``times_h`` -> (K, G, 3) on ``grid`` (linear in time)."""
    return np.stack(
        [np.stack([np.interp(grid, times_h, run[:, c]) for c in range(3)], axis=-1) for run in lab]
    )


def _highest_density(grid: np.ndarray, density: np.ndarray, mass: float) -> list[float]:
    """[low, high]: the hull of the grid points of highest density that together hold ``mass``
    of the (unnormalised) ``density`` on ``grid``."""
    order = np.argsort(density)[::-1]
    cumulative = np.cumsum(density[order]) / density.sum()
    kept = order[: int(np.searchsorted(cumulative, mass)) + 1]
    return [float(grid[kept].min()), float(grid[kept].max())]


def _quantile(grid: np.ndarray, density: np.ndarray, quantile: float) -> float:
    """Quantile of a density on ``grid`` (linear interpolation of its cumulative sum)."""
    cdf = np.cumsum(density)
    return float(np.interp(quantile, cdf / cdf[-1], grid))


def estimate_times(
    observations: list[dict], *, times_h, lab, parameters: list[dict] | None = None
) -> dict:
    """Posterior times of observed region colours and posterior of the family's runs.

    Args:
        observations: one dict per photograph: ``lab`` (3,) [CIE Lab D65] region mean,
            ``sigma_dE00`` [dE00] its uncertainty (> 0), optional ``time_h`` [h] when the time
            is known.
        times_h: (T,) increasing output times of the family [h].
        lab: (K, T, 3) region mean colours [CIE Lab D65] of the K runs at those times.
        parameters: K dicts describing each run (reported with the run posterior).

    Returns ``runs`` (K dicts: ``parameters``, ``posterior``), ``best_run``, and
    ``observations``: per observation ``time_h_map`` [h] (posterior mode), ``time_h_median``,
    ``interval_95_h`` [low, high], ``interval_width_h``, ``informative`` (the interval does not
    reach both ends of the span) and ``best_dE00`` (closest family colour); an observation
    with a known time has ``time_h`` instead of the estimates.
    """
    times_h = np.asarray(times_h, float)
    lab = np.asarray(lab, float)
    if lab.ndim != 3 or lab.shape[1:] != (times_h.size, 3):
        raise ValueError(f"lab must have shape (runs, {times_h.size}, 3), got {lab.shape}")
    if times_h.size < 2 or np.any(np.diff(times_h) <= 0):
        raise ValueError("times_h must hold at least two increasing times")
    if not observations:
        raise ValueError("no observations")
    parameters = parameters or [{"run": k} for k in range(len(lab))]
    grid = np.linspace(times_h[0], times_h[-1], TIME_POINTS)
    family = _interpolate(times_h, lab, grid)  # (K, G, 3)
    log_evidence = np.zeros(len(lab))
    per_observation = []
    for obs in observations:
        sigma = float(obs["sigma_dE00"])
        if not sigma > 0:
            raise ValueError(f"sigma_dE00 must be > 0, got {obs['sigma_dE00']!r}")
        if "time_h" in obs and not times_h[0] <= obs["time_h"] <= times_h[-1]:
            raise ValueError(
                f"time_h={obs['time_h']!r} outside the family's span "
                f"[{times_h[0]}, {times_h[-1]}] h"
            )
        de = delta_e00(family, np.asarray(obs["lab"], float))  # (K, G)
        log_like = -0.5 * (de / sigma) ** 2
        if "time_h" in obs:
            at = np.argmin(np.abs(grid - obs["time_h"]))
            log_like = np.where(np.arange(grid.size) == at, log_like, -np.inf)
        peak = log_like.max()
        like = np.exp(log_like - peak)
        log_evidence += peak + np.log(like.mean(axis=1) + 1e-300)
        per_observation.append((obs, like, float(de.min())))
    posterior = np.exp(log_evidence - log_evidence.max())
    posterior /= posterior.sum()
    results = []
    for obs, like, best in per_observation:
        if "time_h" in obs:
            results.append({"time_h": float(obs["time_h"]), "best_dE00": best})
            continue
        density = posterior @ (like / like.sum(axis=1, keepdims=True).clip(1e-300))
        interval = _highest_density(grid, density, CREDIBLE)
        step = grid[1] - grid[0]
        results.append(
            {
                "time_h_map": float(grid[np.argmax(density)]),
                "time_h_median": _quantile(grid, density, 0.5),
                "interval_95_h": interval,
                "interval_width_h": interval[1] - interval[0],
                "informative": not (
                    interval[0] <= grid[0] + step and interval[1] >= grid[-1] - step
                ),
                "best_dE00": best,
            }
        )
    return {
        "runs": [{"parameters": p, "posterior": float(w)} for p, w in zip(parameters, posterior)],
        "best_run": int(np.argmax(posterior)),
        "observations": results,
    }


def family_from_runs(
    run_dirs,
    *,
    uv_region: np.ndarray | None = None,
    body_region: str | None = None,
    parameters: list[dict] | None = None,
    specular: float = SMOOTH_SPECULAR,
):
    """The region colour of each run at each output step, as the family of
    :func:`estimate_times`.

    The region is ``uv_region`` (R, R) bool in the runs' texture space, or the named
    ``body_region`` (e.g. "dependent forearm", :func:`~decaysim.analysis.photo.regions.
    run_face_region` of the first run, rasterised by :func:`~decaysim.render.labels.uv_region`).
    Each output's field textures go through :class:`~decaysim.optics.appearance.skin.
    SkinAppearance` (the renderer's base albedo ``a``, :meth:`~decaysim.optics.appearance.skin.
    SkinAppearance.spectra`); the region's texels are averaged as the reflectance a
    chart-corrected photograph sees, ``a (1 - F(1)) + specular`` (the subsurface part plus a
    neutral ``specular`` [1], as :func:`~decaysim.optics.skin_fit.observed_reflectance`; default
    a smooth surface's F(1); 0 for cross-polarised photographs), integrated to [linear sRGB]
    under D65 and converted to [CIE Lab D65]. All runs must have the same output times.
    Returns ``times_h`` (T,), ``lab`` (K, T, 3), ``parameters`` (K dicts; default the run
    folder names) and ``uv_region``.
    """
    from decaysim.io.run_folder import RunFolder
    from decaysim.optics.appearance.skin import SkinAppearance, spectrum_to_rgb
    from decaysim.optics.colour import linear_srgb_to_lab

    if (uv_region is None) == (body_region is None):
        raise ValueError("give the family's region as a UV region or a body region (one)")
    appearance = None  # built at the first step that passes the checks (a table, seconds)
    times, colours = None, []
    for path in run_dirs:
        run = RunFolder.open(path)
        outputs = run.outputs
        if uv_region is None:
            from decaysim.analysis.photo.regions import run_face_region
            from decaysim.render.labels import uv_region as rasterise

            faces = run_face_region(run, body_region)
            uv_region = rasterise(run.body, faces, run.texture_size(outputs[0]))
        uv_region = np.asarray(uv_region, bool)
        if not uv_region.any():
            raise ValueError("the UV region selects no texel")
        run_times = np.array([o["time_s"] for o in outputs]) / 3600.0
        if times is not None and not np.allclose(run_times, times):
            raise ValueError(f"{path}: output times differ from those of {run_dirs[0]}")
        times = run_times
        rgb = []
        for output in outputs:
            textures = run.textures(output)
            shape = next(iter(textures.values())).shape if textures else None
            if shape != uv_region.shape:
                raise ValueError(
                    f"{path}: step {output['step']} textures {shape} do not match the UV region "
                    f"{uv_region.shape}"
                )
            appearance = appearance or SkinAppearance()
            albedo = appearance.spectra(textures)[uv_region].mean(axis=0)
            observed = albedo * (1.0 - SMOOTH_SPECULAR) + specular
            rgb.append(spectrum_to_rgb(observed, appearance.wavelengths))
        colours.append(linear_srgb_to_lab(np.array(rgb)))
    names = parameters or [{"run": str(path)} for path in run_dirs]
    return {"times_h": times, "lab": np.stack(colours), "parameters": names, "uv_region": uv_region}


def render_family(
    run_dirs,
    *,
    body_region: str,
    camera=None,
    resolution=(120, 90),
    spp: int = 16,
    parameters: list[dict] | None = None,
) -> dict:
    """The region colour of each run at each output step from renders, as the family of
    :func:`estimate_times`: what :func:`family_from_runs` gives, with the light that crosses
    between neighbouring skin (the film path's subsurface profile) and the texture filtering
    of a render, which blur a patchy livor field (1-2 dE00 between the livid dependent forearm's
    texel mean and its render on the test arm at 3-8 h).

    Every output of each run is rendered (:func:`~decaysim.pipeline.pictures.render_run`, film
    quality, ``resolution`` (width, height) [pixels], ``spp``) from ``camera`` (a
    :class:`~decaysim.render.camera.Camera`, a view name, or None: the run's) under a uniform
    white environment (light like a chart's: the linear render is what a chart-corrected
    photograph shows); the named ``body_region`` is found on each frame by the label pass
    (:func:`~decaysim.analysis.photo.regions.body_region_labels`) and its pixels' mean [linear
    sRGB] converted to [CIE Lab D65]. Returns ``times_h`` (T,), ``lab`` (K, T, 3) and
    ``parameters``.
    """
    import hashlib
    import tempfile

    from decaysim.analysis.compare import read_linear_rgb
    from decaysim.analysis.photo.regions import body_region_labels
    from decaysim.core.backend import mitsuba
    from decaysim.io.run_folder import RunFolder
    from decaysim.optics.colour import linear_srgb_to_lab
    from decaysim.pipeline.pictures import render_run, run_camera

    times, colours = None, []
    with tempfile.TemporaryDirectory(prefix="decaysim-family-") as folder:
        white = Path(folder) / "white.exr"
        mitsuba().Bitmap(np.ones((8, 16, 3), np.float32)).write(str(white))
        for k, path in enumerate(run_dirs):
            run = RunFolder.open(path)
            view = run_camera(run, {"view": camera}) if isinstance(camera, str) else camera
            view = view if view is not None else run_camera(run)
            run_times = np.array([o["time_s"] for o in run.outputs]) / 3600.0
            if times is not None and not np.allclose(run_times, times):
                raise ValueError(f"{path}: output times differ from those of {run_dirs[0]}")
            times = run_times
            out = Path(folder) / f"run_{k}"
            render_run(
                run.path,
                spp=spp,
                resolution=resolution,
                camera=view,
                envmap=white,
                out=out,
                progress=False,
            )
            rgb, masks = [], {}  # one label pass per skin shape (livor never moves the skin)
            for output in run.outputs:
                image = read_linear_rgb(out / f"step_{output['step']:06d}.exr")
                positions = run.frame_inputs(output).skin_positions
                key = None if positions is None else hashlib.sha1(positions.tobytes()).digest()
                if key not in masks:
                    masks[key] = body_region_labels(
                        run.path,
                        [body_region],
                        shape=image.shape[:2],
                        step=output["step"],
                        camera=view,
                    )
                rgb.append(image[masks[key] == 1].mean(axis=0))
            colours.append(linear_srgb_to_lab(np.array(rgb)))
    names = parameters or [{"run": str(path)} for path in run_dirs]
    return {"times_h": times, "lab": np.stack(colours), "parameters": names}


def estimate_time_from_photo(
    photo_path,
    regions_path=None,
    *,
    runs=None,
    family=None,
    uv_region_path=None,
    body_region: str | None = None,
    colorchecker: str = "require",
    correction: str = "Finlayson 2015",
    sigma_dE00: float | None = None,
    specular: float = SMOOTH_SPECULAR,
    out_dir="estimate_time",
) -> dict:
    """Time since death of a photographed region against a family of runs.

    The photograph is corrected as in :func:`~decaysim.analysis.photo.estimate.
    estimate_regions`; the pixels of all labels > 0 of ``regions_path`` (default all) form one
    observation, the [CIE Lab D65] of their mean [linear sRGB]. ``runs``: run folders of the
    family, or ``family`` a precomputed one (``times_h``, ``lab``, ``parameters``, e.g.
    :func:`~decaysim.analysis.photo.drying.scenario_drying_family`, or a function that returns
    it, called once the photograph has passed its checks); ``uv_region_path``: a
    label image at the runs' texture size whose labels > 0 are the same body region in UV
    space, or ``body_region`` its name (:func:`family_from_runs`, with ``specular``).
    ``sigma_dE00`` [dE00]: the observation's uncertainty; default the chart's held-out
    CIEDE2000 mean (required without a
    chart). Writes ``report.json`` (``photo``, ``notes``, ``colorchecker``, ``lab``,
    ``sigma_dE00``, ``times_h``, :func:`estimate_times`' keys, ``files``) and ``time.png`` (the
    runs' L*, a*, b* against time with the observation) to ``out_dir``.
    """
    from decaysim.analysis.compare import read_label_mask
    from decaysim.analysis.photo.estimate import read_corrected
    from decaysim.optics.colour import linear_srgb_to_lab

    photo, labels, checker, notes = read_corrected(
        photo_path, regions_path, colorchecker, correction
    )
    if sigma_dE00 is None:
        if checker is None:
            raise ValueError(f"{photo_path}: without a ColorChecker, give the colour uncertainty")
        sigma_dE00 = checker["methods"][correction]["held_out_dE00_mean"]
    lab = linear_srgb_to_lab(photo[labels > 0].mean(axis=0))
    if callable(family):  # built only now that the photograph and its uncertainty passed
        family = family()
    if family is None:
        if (uv_region_path is None) == (body_region is None):
            raise ValueError("the runs' region: give a UV region file or a body region (one)")
        uv_region = None if uv_region_path is None else read_label_mask(uv_region_path) > 0
        family = family_from_runs(
            list(runs), uv_region=uv_region, body_region=body_region, specular=specular
        )
    result = estimate_times(
        [{"lab": lab, "sigma_dE00": sigma_dE00}],
        times_h=family["times_h"],
        lab=family["lab"],
        parameters=family["parameters"],
    )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {name: str(out / name) for name in ("report.json", "time.png")}
    _plot_family(files["time.png"], family, lab, result["observations"][0])
    report = {
        "photo": os.fspath(photo_path),
        "notes": notes,
        "colorchecker": checker,
        "lab": lab.tolist(),
        "sigma_dE00": float(sigma_dE00),
        "times_h": np.asarray(family["times_h"]).tolist(),
        **result,
        "files": files,
    }
    Path(files["report.json"]).write_text(json.dumps(report, indent=2))
    return report


def _plot_family(path, family: dict, lab: np.ndarray, estimate: dict) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 3.8), layout="constrained")
    for c, name in enumerate(("L*", "a*", "b*")):
        ax = fig.add_subplot(1, 3, c + 1)
        for run, parameters in zip(family["lab"], family["parameters"]):
            ax.plot(family["times_h"], run[:, c], label=", ".join(map(str, parameters.values())))
        ax.axhline(lab[c], color="black", lw=1, ls="--", label="photo")
        ax.axvspan(*estimate["interval_95_h"], color="0.5", alpha=0.25, label="95 % interval")
        ax.set(xlabel="time since death [h]", ylabel=name, title=f"region {name} of the runs")
        ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
