"""Shared pieces of the validation suite: claim records, scenarios, bodies, colours, figures.

Every metric returns one claim record (:func:`claim`): the thesis' wording with its figure, the
measured value, the threshold fixed in advance from that wording or from the forensic
literature, whether it passed, the units and optionally a picture. Thresholds are written as
``(operator, limit)`` with the operators of :data:`OPERATORS`.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np

JND_DE00 = 1.0
"""Just noticeable colour difference [CIEDE2000] (DESIGN 4; Sharma et al. 2005)."""

VISIBLE_DE00 = 3.0
"""Colour difference [CIEDE2000] above which a change counts as clearly visible (issue 8)."""

OPERATORS = {
    "<": lambda v, t: v < t,
    "<=": lambda v, t: v <= t,
    ">": lambda v, t: v > t,
    ">=": lambda v, t: v >= t,
    "in": lambda v, t: t[0] <= v <= t[1],
    "between": lambda v, t: t[0] < v < t[1],
}


def threshold_text(threshold) -> str:
    """``(op, limit)`` as text: ``> 3``, ``in [0.33, 2]``, ``between (0.05, 0.5)``."""
    op, limit = threshold
    if op == "in":
        return f"in [{limit[0]:g}, {limit[1]:g}]"
    if op == "between":
        return f"in ({limit[0]:g}, {limit[1]:g})"
    return f"{op} {limit:g}"


def claim(
    name: str,
    claim_text: str,
    value: float,
    threshold,
    units: str,
    picture: str | None = None,
    *,
    control: float | None = None,
    control_run: str | None = None,
    **details,
) -> dict:
    """One mechanism claim; it passes only where the mechanism makes it pass.

    ``value`` is checked against ``threshold``. A claim about a mechanism also names the same
    metric measured on a control run with that mechanism switched off (``control``, with
    ``control_run`` describing the switch): the claim passes only if ``value`` meets the
    threshold **and** ``control`` does not, so a metric that a body with nothing happening
    would also satisfy cannot pass. The threshold carries the stated margin.

    Args:
        name: short identifier (``livor.dependent_side``).
        claim_text: the claim in the thesis' (or the forensic literature's) words, with the
            figure or source.
        value: the measured value (NaN counts as failed).
        threshold: ``(operator, limit)``, operator one of :data:`OPERATORS`.
        units: units of ``value`` and the limit.
        picture: file name of a PNG in the report folder, or None.
        control: the metric on the control run (mechanism off), or None where the claim
            compares two states of one run (then ``details`` say which).
        control_run: what the control run switched off (``"no transport"``); required with
            ``control``.
        details: further numbers for the report (plain floats, lists or strings).
    """
    if (control is None) != (control_run is None):
        raise ValueError(f"claim {name}: control and control_run go together")
    op, limit = threshold
    value = float(value)
    passed = bool(math.isfinite(value) and OPERATORS[op](value, limit))
    control_passed = None
    if control is not None:
        control = float(control)
        control_passed = bool(math.isfinite(control) and OPERATORS[op](control, limit))
        passed = passed and not control_passed
    return {
        "name": name,
        "kind": "claim",
        "claim": claim_text,
        "value": value,
        "threshold": threshold_text(threshold),
        "passed": passed,
        "units": units,
        "picture": picture,
        "control": control,
        "control_run": control_run,
        "control_passed": control_passed,
        "details": details,
    }


def invariant(name: str, text: str, value: float, threshold, units: str, **details) -> dict:
    """A property true by construction (conservation, monotone oxygen, fixed bones).

    Reported in its own section of the report, never counted as a thesis claim: it checks the
    implementation, not the model. Same fields as :func:`claim`, ``kind = "invariant"``.
    """
    record = claim(name, text, value, threshold, units, **details)
    record["kind"] = "invariant"
    return record


def load_scenario(name: str, scenario_dir: str | Path | None = None):
    """The validation scenario ``name`` (``validation/<name>.toml``) as a checked Scenario."""
    from decaysim.io.package_data import scene_path
    from decaysim.pipeline.scenario import Scenario

    if scenario_dir is not None:
        return Scenario.load(Path(scenario_dir) / f"{name}.toml")
    return Scenario.load(scene_path(name, folder="validation"))


_BODIES: dict = {}


def shared_body(scenario):
    """The scenario's LayeredBody, built once per body description in this process."""
    key = json.dumps(scenario.config["body"], sort_keys=True)
    if key not in _BODIES:
        _BODIES[key] = scenario.build_body()
    return _BODIES[key]


@functools.lru_cache(maxsize=1)
def appearance():
    """The default :class:`~decaysim.optics.appearance.skin.SkinAppearance` (table built once)."""
    from decaysim.optics.appearance.skin import SkinAppearance

    return SkinAppearance()


def skin_lab(fields: dict, regions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Mean CIE Lab (D65) of skin regions for per-vertex field arrays.

    ``fields`` maps :data:`~decaysim.optics.appearance.skin.FIELDS` names to (..., n_skin) arrays
    [1]; ``regions`` maps names to (n_skin,) boolean masks. The colour of each vertex is the
    linear-sRGB base albedo of :meth:`SkinAppearance.albedo`; a region's colour is the mean
    linear sRGB of its vertices (what a camera integrating over the region sees) converted to
    Lab by :func:`decaysim.analysis.compare.rgb_to_lab`. Returns (..., 3) Lab per region.
    """
    from decaysim.optics.colour import linear_srgb_to_lab

    union = np.zeros_like(next(iter(regions.values())))
    for mask in regions.values():
        union |= mask
    rgb = appearance().albedo({k: np.asarray(v)[..., union] for k, v in fields.items()})
    local = {name: mask[union] for name, mask in regions.items()}
    return {name: linear_srgb_to_lab(rgb[..., m, :].mean(axis=-2)) for name, m in local.items()}


def hue_angle(lab) -> np.ndarray:
    """CIELAB hue angle h_ab [deg] in [0, 360)."""
    lab = np.asarray(lab, float)
    return np.degrees(np.arctan2(lab[..., 2], lab[..., 1])) % 360.0


def lab_to_display(lab) -> np.ndarray:
    """CIE Lab (D65) -> display sRGB in [0, 1] (sRGB transfer encoded, clipped) for swatches."""
    import colour

    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    rgb = colour.XYZ_to_RGB(colour.Lab_to_XYZ(lab, d65), "sRGB", apply_cctf_encoding=True)
    return np.clip(rgb, 0.0, 1.0)


def figure(rows: int = 1, columns: int = 1, *, size=(4.0, 3.2)):
    """A matplotlib (Agg) figure and its axes array (rows x columns)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        rows, columns, figsize=(size[0] * columns, size[1] * rows), squeeze=False
    )
    return fig, axes


def save_figure(fig, out_dir: str | Path | None, name: str) -> str | None:
    """Write ``fig`` as ``out_dir/name`` (PNG) and return ``name``; None without a folder."""
    import matplotlib.pyplot as plt

    if out_dir is None:
        plt.close(fig)
        return None
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(Path(out_dir) / name, dpi=100)
    plt.close(fig)
    return name
