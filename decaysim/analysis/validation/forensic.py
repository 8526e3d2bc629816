"""Forensic timing table of the default livor parameters and the livor colour trajectory.

Measured on the :class:`~decaysim.analysis.validation.livor.LivorExperiment` (default
:class:`~decaysim.solvers.livor.LivorParams`, ``test`` arm lying palm down). Colours are the
mean linear-sRGB base albedo of :class:`~decaysim.optics.appearance.skin.SkinAppearance` over a skin
region, converted to CIE Lab (D65) and compared with CIEDE2000 (Sharma et al. 2005).

* Livor visible: the first snapshot time at which the dependent skin differs from its colour at
  death by more than 3 dE00 (:data:`~decaysim.analysis.validation.common.VISIBLE_DE00`).
* Fixed against pressure: a fingertip press of
  :data:`~decaysim.analysis.validation.livor.PRESS_DURATION` is applied at each of
  :data:`PRESS_EVERY_H`-spaced times; the time after which every press leaves the pressed skin
  within 1 dE00 (a just noticeable difference) of the unpressed skin.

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
    hue_angle,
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
    """Lab (k, 3) of the dependent skin at every snapshot, its dE00 to death, and the times [s]."""
    lab = exp.region_lab(exp.run().snapshots, {"dependent": exp.regions["dependent"]})["dependent"]
    return {"time_s": exp.times, "lab": lab, "dE00": delta_e00(lab, lab[0])}


def press_series(exp) -> dict:
    """dE00 between pressed and free skin for presses every :data:`PRESS_EVERY_H` hours."""
    hours = np.arange(0.0, exp.duration / HOUR + 1e-9, PRESS_EVERY_H)
    return {"time_s": hours * HOUR, "dE00": np.array([exp.press(h)["dE00"] for h in hours])}


def first_time_above(times, values, limit) -> float:
    """First time [s] with ``values > limit``; NaN if never."""
    above = np.flatnonzero(np.asarray(values) > limit)
    return float(times[above[0]]) if above.size else float("nan")


def time_from_which_below(times, values, limit) -> float:
    """First time [s] from which every later value is below ``limit``; NaN if the last is not."""
    values = np.asarray(values)
    if not values[-1] < limit:
        return float("nan")
    not_below = np.flatnonzero(values >= limit)
    return float(times[not_below[-1] + 1]) if not_below.size else float(times[0])


def timing_table(exp, out_dir=None) -> tuple[list[dict], list[dict]]:
    """(claims, table rows) of the forensic timings and the Lab trajectory of livor.

    Each table row has the quantity, the simulated time [h], the forensic range [h], the
    source and whether the simulation falls inside it. The claims are the same comparisons as
    records of :func:`~decaysim.analysis.validation.common.claim` plus the trajectory claims.
    """
    colours, presses = colour_series(exp), press_series(exp)
    visible = first_time_above(colours["time_s"], colours["dE00"], VISIBLE_DE00)
    fixed = time_from_which_below(presses["time_s"], presses["dE00"], JND_DE00)
    picture_timing = _plot_timing(colours, presses, visible, fixed, out_dir)
    picture_lab = _plot_lab(colours, out_dir)
    lab = colours["lab"]
    start, end = lab[0], lab[-1]
    hue_drop = float((hue_angle(start) - hue_angle(end)) % 360.0)
    claims = [
        claim(
            "forensic.livor_visible",
            "livor becomes visible 20 min to 2 h after death (" + SOURCES + "); visible: dE00 "
            "of the dependent skin to its colour at death > 3",
            visible / MINUTE,
            ("in", tuple(v / MINUTE for v in VISIBLE_RANGE_S)),
            "min",
            picture_timing,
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
        ),
        claim(
            "forensic.trajectory_a_rises",
            "pooling skin reddens: a* rises (F17 5.5.2 \"turning the areas a pinkish colour\")",
            float(end[1] - start[1]),
            (">", 0.0),
            "a* (end of run - death)",
            picture_lab,
        ),
        claim(
            "forensic.trajectory_L_falls",
            "livid skin darkens: L* falls (F17 5.5.2, Fig. 33: deep red to purple)",
            float(end[0] - start[0]),
            ("<", 0.0),
            "L* (end of run - death)",
            picture_lab,
        ),
        claim(
            "forensic.trajectory_hue_to_purple",
            "\"the skin colour turns more purple as the blood turns a deeper red ... due to "
            "oxygen dissociation\" (F17 5.5.2, Fig. 27d): the hue angle falls from skin's "
            "orange-red towards red-purple",
            hue_drop,
            ("between", (0.0, 180.0)),
            "deg (hue angle at death - at the end)",
            picture_lab,
        ),
    ]
    rows = [
        {
            "quantity": "livor visible (dE00 > 3, dependent skin)",
            "simulated_h": visible / HOUR,
            "range_h": [v / HOUR for v in VISIBLE_RANGE_S],
            "source": SOURCES,
            "inside": claims[0]["passed"],
        },
        {
            "quantity": "fixed: finger press no longer blanches (dE00 < 1)",
            "simulated_h": fixed / HOUR,
            "range_h": [v / HOUR for v in FIXED_RANGE_S],
            "source": SOURCES,
            "inside": claims[1]["passed"],
        },
    ]
    return claims, rows


def _plot_timing(colours, presses, visible, fixed, out_dir):
    fig, axes = figure(1, 2, size=(4.2, 3.0))
    ax = axes[0, 0]
    ax.plot(colours["time_s"] / HOUR, colours["dE00"], lw=1.2)
    ax.axhline(VISIBLE_DE00, color="k", ls=":", lw=0.8)
    ax.axvspan(
        *(v / HOUR for v in VISIBLE_RANGE_S), color="tab:green", alpha=0.15, label="forensic"
    )
    ax.axvline(visible / HOUR, color="tab:red", lw=0.8, label="simulated")
    ax.set_xlim(0, 4)
    ax.set_xlabel("time after death [h]")
    ax.set_ylabel("dE00 dependent skin vs death")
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
