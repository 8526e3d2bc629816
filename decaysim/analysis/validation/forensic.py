"""Forensic timing table of the default livor parameters and the livor colour trajectory.

Measured on the :class:`~decaysim.analysis.validation.livor.LivorExperiment` (default
:class:`~decaysim.solvers.livor.LivorParams`, ``test`` arm lying palm down). Colours are the
mean linear-sRGB base albedo of :class:`~decaysim.optics.appearance.skin.SkinAppearance` over a skin
region, converted to CIE Lab (D65) and compared with CIEDE2000 (Sharma et al. 2005).

* Livor visible: the time at which the dependent skin first differs from the upper skin by
  more than 3 dE00 (:data:`~decaysim.analysis.validation.common.VISIBLE_DE00`), linearly
  interpolated between snapshots. Livor is the discolouration of the dependent parts against
  the rest of the body; a change that all the skin shares (deoxygenation) is not livor.
* Fixed against pressure: a fingertip press of
  :data:`~decaysim.analysis.validation.livor.PRESS_DURATION` is applied at each of
  :data:`PRESS_EVERY_H`-spaced times; the time after which every press leaves the pressed skin
  within 1 dE00 (a just noticeable difference) of the unpressed skin.

* Colour: early livor is pink, later purple-red, and cold livor stays pink: the dependent
  skin is compared with copies of the same state whose blood carries the oxygen saturation at
  death or none (:func:`oxygen_contrast`).

Forensic ranges (issue 8): livor visible 20 min to 2 h after death, fixed 8-12 h after death.
Sources: Madea, B. (ed.) (2016), *Estimation of the Time Since Death*, 3rd ed., CRC Press,
chapter on livor mortis (hypostasis); Saukko, P., Knight, B. (2016), *Knight's Forensic
Pathology*, 4th ed., CRC Press, ch. 2; Prahlow, J. A., Byard, R. W. (2012), *Atlas of Forensic
Pathology*, Humana, as quoted by F17 5.2 ("as early as 30 minutes after death"; "After around
eight to twelve hours ... the areas of discolouration are fixed").
"""

from __future__ import annotations

import numpy as np

from decaysim.analysis.validation.common import (
    JND_DE00,
    VISIBLE_DE00,
    claim,
    figure,
    save_figure,
)
from decaysim.core.units import HOUR, MINUTE
from decaysim.optics.colour import delta_e00

VISIBLE_RANGE_S = (20 * MINUTE, 2 * HOUR)
"""Forensic onset of visible livor [s] (Madea 2016; Saukko & Knight 2016)."""

FIXED_RANGE_S = (8 * HOUR, 12 * HOUR)
"""Forensic time after which livor no longer blanches under pressure [s] (same sources)."""

PRESS_EVERY_H = 0.5
"""Spacing of the press probes [h]."""

SOURCES = (
    "Madea 2016 (Estimation of the Time Since Death, 3rd ed.); Saukko & Knight 2016 "
    "(Knight's Forensic Pathology, 4th ed.); Prahlow & Byard 2012 via F17 5.2"
)


def colour_series(exp) -> dict:
    """Lab (k, 3) of the dependent and upper skin at every snapshot, the dependent skin's
    dE00 to the upper skin and to its colour at death, and the times [s]."""
    regions = {"dependent": exp.regions["dependent"], "upper": exp.regions["upper"]}
    lab = exp.region_lab(exp.run().snapshots, regions)
    dep, up = lab["dependent"], lab["upper"]
    return {
        "time_s": exp.times,
        "lab": dep,
        "upper_lab": up,
        "contrast": delta_e00(dep, up),
        "dE00": delta_e00(dep, dep[0]),
    }


def press_series(exp) -> dict:
    """dE00 between pressed and free skin for presses every :data:`PRESS_EVERY_H` hours."""
    hours = np.arange(0.0, exp.duration / HOUR + 1e-9, PRESS_EVERY_H)
    return {"time_s": hours * HOUR, "dE00": np.array([exp.press(h)["dE00"] for h in hours])}


def first_time_above(times, values, limit) -> float:
    """First time [s] with ``values > limit``, linearly interpolated from the sample before;
    NaN if never."""
    values = np.asarray(values)
    above = np.flatnonzero(values > limit)
    if not above.size:
        return float("nan")
    k = above[0]
    if k == 0:
        return float(times[0])
    t0, t1, v0, v1 = times[k - 1], times[k], values[k - 1], values[k]
    return float(t0 + (limit - v0) * (t1 - t0) / (v1 - v0))


def time_from_which_below(times, values, limit) -> float:
    """First time [s] from which every later value is below ``limit``; NaN if the last is not."""
    values = np.asarray(values)
    if not values[-1] < limit:
        return float("nan")
    not_below = np.flatnonzero(values >= limit)
    return float(times[not_below[-1] + 1]) if not_below.size else float(times[0])


def oxygen_contrast(exp, hours: float) -> dict:
    """The dependent skin at ``hours`` [h] against copies of itself oxygenated as at death and
    fully deoxygenated (same blood, same fill): dE00 to each and the ``position`` between them
    (0: as oxygenated as at death, 1: fully deoxygenated, below 0.5: nearer the pink)."""
    from decaysim.analysis.validation.common import skin_lab

    state = exp.at(hours)
    fields = exp.skin_fields([state])
    s0 = exp.solver.params.initial_oxygen_saturation
    variants = {
        "as is": fields["oxygen_saturation"],
        "oxygenated": np.full_like(fields["oxygen_saturation"], s0),
        "deoxygenated": np.zeros_like(fields["oxygen_saturation"]),
    }
    region = {"dependent": exp.regions["dependent"]}
    lab = {
        name: skin_lab({**fields, "oxygen_saturation": o}, region)["dependent"][0]
        for name, o in variants.items()
    }
    to_oxygenated = float(delta_e00(lab["as is"], lab["oxygenated"]))
    to_deoxygenated = float(delta_e00(lab["as is"], lab["deoxygenated"]))
    return {
        "lab": lab["as is"],
        "to_oxygenated": to_oxygenated,
        "to_deoxygenated": to_deoxygenated,
        "position": to_oxygenated / (to_oxygenated + to_deoxygenated),
    }


def _visible(exp) -> float:
    colours = colour_series(exp)
    return first_time_above(colours["time_s"], colours["contrast"], VISIBLE_DE00)


def timing_table(exp, out_dir=None, *, cold=None) -> tuple[list[dict], list[dict]]:
    """(claims, table rows) of the forensic timings and the colour of livor.

    ``cold``: the same experiment at 4 degC ambient (``validation/livor_cold.toml``), for the
    cold-livor claim (skipped without it). Each table row has the quantity, the simulated
    time [h], the forensic range [h], the source and whether the simulation falls inside it.
    """
    colours, presses = colour_series(exp), press_series(exp)
    visible = first_time_above(colours["time_s"], colours["contrast"], VISIBLE_DE00)
    fixed = time_from_which_below(presses["time_s"], presses["dE00"], JND_DE00)
    picture_timing = _plot_timing(colours, presses, visible, fixed, out_dir)
    picture_lab = _plot_lab(colours, out_dir)
    sedimentation, haemolysis = "no sedimentation", "no haemolysis"
    early, late = oxygen_contrast(exp, 0.5), oxygen_contrast(exp, 6.0)
    fast, none = "instant deoxygenation", "no oxygen consumption"
    claims = [
        claim(
            "forensic.livor_visible",
            "livor becomes visible 20 min to 2 h after death (" + SOURCES + "); visible: dE00 "
            "between the dependent and the upper skin > 3",
            visible / MINUTE,
            ("in", tuple(v / MINUTE for v in VISIBLE_RANGE_S)),
            "min",
            picture_timing,
            control=_visible(exp.control(sedimentation, 2.0)) / MINUTE,
            control_run=sedimentation,
        ),
        claim(
            "forensic.livor_fixed",
            "livor is fixed (no longer blanches under pressure) 8-12 h after death ("
            + SOURCES
            + "); fixed: a 1 min finger press changes the skin by < 1 dE00 from then on",
            fixed / HOUR,
            ("in", tuple(v / HOUR for v in FIXED_RANGE_S)),
            "h",
            picture_timing,
            control=time_from_which_below(
                presses["time_s"], press_series(exp.control(haemolysis))["dE00"], JND_DE00
            )
            / HOUR,
            control_run=haemolysis,
        ),
        claim(
            "forensic.early_livor_pink",
            "early livor is pink-red: its blood still carries oxygen (F17 5.5.2 \"turning the "
            "areas a pinkish colour\"; Madea 2016): at 30 min the dependent skin is nearer to "
            "the same skin with the blood oxygenated as at death than with it deoxygenated",
            early["position"],
            ("<", 0.5),
            "1 (dE00 to oxygenated / (to oxygenated + to deoxygenated), 30 min)",
            picture_lab,
            control=oxygen_contrast(exp.control(fast, 0.5), 0.5)["position"],
            control_run=fast,
            to_oxygenated=early["to_oxygenated"],
            to_deoxygenated=early["to_deoxygenated"],
        ),
        claim(
            "forensic.livor_turns_purple",
            "\"the skin colour turns more purple as the blood turns a deeper red ... due to "
            "oxygen dissociation\" (F17 5.5.2, Fig. 27d): at 6 h the dependent skin is nearer "
            "to the same skin with deoxygenated blood than with the oxygenation at death",
            late["position"],
            (">", 0.5),
            "1 (dE00 to oxygenated / (to oxygenated + to deoxygenated), 6 h)",
            picture_lab,
            control=oxygen_contrast(exp.control(none, 6.0), 6.0)["position"],
            control_run=none,
            to_oxygenated=late["to_oxygenated"],
            to_deoxygenated=late["to_deoxygenated"],
        ),
    ]
    if cold is not None:
        reox = "no re-oxygenation"
        claims.append(
            claim(
                "forensic.cold_livor_pink",
                "refrigerated bodies show bright pink-red livores (cold tissue keeps and "
                "regains oxyhaemoglobin; Bohnert et al. 2008, Int J Legal Med 122:91-96): at "
                "12 h the dependent skin at 4 degC differs from that at 20 degC by > 3 dE00",
                _cold_de(cold, exp),
                (">", VISIBLE_DE00),
                "dE00 (12 h, 4 degC vs 20 degC)",
                picture_lab,
                control=_cold_de(cold.control(reox), exp),
                control_run=reox,
                oxygen_cold=float(np.mean(cold.skin_fields([cold.at(12.0)])["oxygen_saturation"])),
                oxygen_warm=float(np.mean(exp.skin_fields([exp.at(12.0)])["oxygen_saturation"])),
            )
        )
    rows = [
        {
            "quantity": "livor visible (dE00 > 3, dependent vs upper skin)",
            "simulated_h": visible / HOUR,
            "range_h": [v / HOUR for v in VISIBLE_RANGE_S],
            "source": SOURCES,
            "inside": bool(VISIBLE_RANGE_S[0] <= visible <= VISIBLE_RANGE_S[1]),
        },
        {
            "quantity": "fixed: finger press no longer blanches (dE00 < 1)",
            "simulated_h": fixed / HOUR,
            "range_h": [v / HOUR for v in FIXED_RANGE_S],
            "source": SOURCES,
            "inside": bool(FIXED_RANGE_S[0] <= fixed <= FIXED_RANGE_S[1]),
        },
    ]
    return claims, rows


def _cold_de(cold, warm) -> float:
    """dE00 between the dependent skin of two experiments at 12 h."""
    a = cold.region_lab([cold.at(12.0)], {"d": cold.regions["dependent"]})["d"][0]
    b = warm.region_lab([warm.at(12.0)], {"d": warm.regions["dependent"]})["d"][0]
    return float(delta_e00(a, b))


def _plot_timing(colours, presses, visible, fixed, out_dir):
    fig, axes = figure(1, 2, size=(4.2, 3.0))
    ax = axes[0, 0]
    ax.plot(colours["time_s"] / HOUR, colours["contrast"], lw=1.2)
    ax.axhline(VISIBLE_DE00, color="k", ls=":", lw=0.8)
    ax.axvspan(
        *(v / HOUR for v in VISIBLE_RANGE_S), color="tab:green", alpha=0.15, label="forensic"
    )
    ax.axvline(visible / HOUR, color="tab:red", lw=0.8, label="simulated")
    ax.set_xlim(0, 4)
    ax.set_xlabel("time after death [h]")
    ax.set_ylabel("dE00 dependent vs upper skin")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    ax.plot(presses["time_s"] / HOUR, presses["dE00"], marker=".", lw=1.2)
    ax.axhline(JND_DE00, color="k", ls=":", lw=0.8)
    ax.axvspan(*(v / HOUR for v in FIXED_RANGE_S), color="tab:green", alpha=0.15, label="forensic")
    if np.isfinite(fixed):
        ax.axvline(fixed / HOUR, color="tab:red", lw=0.8, label="simulated")
    ax.set_xlabel("press time after death [h]")
    ax.set_ylabel("dE00 pressed vs free skin")
    ax.legend(fontsize=8)
    return save_figure(fig, out_dir, "forensic_blanching.png")


def _plot_lab(colours, out_dir):
    lab, hours = colours["lab"], colours["time_s"] / HOUR
    fig, axes = figure(1, 2, size=(4.0, 3.0))
    ax = axes[0, 0]
    points = ax.scatter(lab[:, 1], lab[:, 2], c=hours, s=8, cmap="viridis")
    ax.set_xlabel("a*")
    ax.set_ylabel("b*")
    fig.colorbar(points, ax=ax, label="time [h]")
    ax = axes[0, 1]
    ax.plot(hours, lab[:, 0], label="L*")
    ax.plot(hours, lab[:, 1], label="a*")
    ax.plot(hours, lab[:, 2], label="b*")
    ax.set_xlabel("time after death [h]")
    ax.legend(fontsize=8)
    return save_figure(fig, out_dir, "forensic_lab_trajectory.png")
