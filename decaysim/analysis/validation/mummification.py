"""Mummification claims of F17 6.8: moisture and deformation (Figs. 46-52), shading (58-60).

One :class:`MummificationExperiment` runs the scenario ``validation/mummification.toml`` through
the ordinary :class:`~decaysim.pipeline.timeline.Timeline` (12 h of livor mortis, then 60 days of
drying in 2-day steps: moisture, shrinkage, skin PBD, haemoglobin degradation, default parameters)
and records every drying step. Skin colours come from
:class:`~decaysim.optics.appearance.skin.SkinAppearance` on the simulated per-vertex fields (livor
saturation and oxygen, moisture, methaemoglobin and sulfhaemoglobin).

Regions on the ``arm`` asset (x along the arm, :func:`decaysim.assets` landmarks: wrist at
x = 0.262 m, knuckles at x ~ 0.356 m): fingers beyond :data:`FINGERS_X`, forearm before
:data:`FOREARM_X`; dependent and upper skin as in :mod:`decaysim.analysis.validation.livor`.
"""

from __future__ import annotations

import numpy as np

from decaysim.analysis.validation.common import (
    VISIBLE_DE00,
    claim,
    figure,
    hue_angle,
    invariant,
    lab_to_display,
    load_scenario,
    save_figure,
    shared_body,
    skin_lab,
)
from decaysim.analysis.validation.livor import LivorExperiment
from decaysim.core.body import BodyState
from decaysim.core.units import DAY
from decaysim.optics.colour import delta_e00

FINGERS_X = 0.375
"""Fingers: rest x beyond this [m] (past the knuckles of the arm asset)."""

FOREARM_X = 0.20
"""Forearm: rest x below this [m] (before the wrist of the arm asset)."""

PARTIAL_WATER_LEFT = 0.7
"""Share of the initial water [1] left at the "partially dehydrated" stage (Figs. 46c, 58b)."""

BROWN_HUE_DEG = (30.0, 90.0)
"""CIELAB hue angles [deg] of browns (e.g. sRGB brown #964B00: h_ab ~ 62 deg; red ~ 40 deg)."""


class MummificationExperiment:
    """Livor then drying of the validation scenario; per-step records of the drying phase.

    Attributes:
        body: the arm; moisture, shrinkage, skin: the drying solvers of the timeline.
        records: one dict per drying step (and one at its start): ``time_s``, ``water_left``
            [1], ``moisture`` (n,), ``position`` (n, 3), ``skin`` (n_skin, 3),
            ``methaemoglobin``/``sulfhaemoglobin`` (n,), ``bone_shift`` [m].
        livor_fields: per-vertex livor fields at the end of the livor phase.
    """

    def __init__(self, scenario):
        if scenario.config["body"]["asset"] != "arm" or scenario.config["body"]["skin"]:
            raise ValueError(f"{scenario.path}: the mummification validation needs the arm asset")
        self.scenario, self.body = scenario, shared_body(scenario)
        self.livor = LivorExperiment(scenario)
        self.timeline = scenario.build_timeline(self.body)
        drying = self.timeline.phases[1]
        self.moisture, self.shrinkage, self.skin, _ = drying.processes
        self.records: list[dict] = []
        self.livor_fields = None

    def run(self) -> MummificationExperiment:
        """Run the whole timeline once, recording every drying step."""
        if self.records:
            return self
        state = self.livor.initial_state()
        livor_steps = int(self.timeline.starts[1])
        self.timeline.run(state, stop_step=livor_steps)
        self.livor_fields = self.livor.skin_fields([state])
        self.timeline.initialise(state, 1)
        self.start_volume = self.moisture.moisture_volume(state)
        self._record(state)
        self.timeline.run(state, start_step=livor_steps, on_step=lambda step, s: self._record(s))
        return self

    def _record(self, state) -> None:
        bone = self.body.node_is_bone
        position = state.node_position if state.node_position is not None else self.body.tet_nodes
        self.records.append(
            {
                "time_s": state.time,
                "water_left": self.moisture.moisture_volume(state) / self.start_volume,
                "moisture": state.node_moisture.copy(),
                "position": position.copy(),
                "skin": state.skin_vertex_position.copy(),
                "methaemoglobin": state.node_methaemoglobin_fraction.copy(),
                "sulfhaemoglobin": state.node_sulfhaemoglobin_fraction.copy(),
                "bone_shift": float(np.abs(position[bone] - self.body.tet_nodes[bone]).max()),
            }
        )

    @property
    def partial(self) -> dict:
        """The first record with at most :data:`PARTIAL_WATER_LEFT` of the water left."""
        for record in self.run().records:
            if record["water_left"] <= PARTIAL_WATER_LEFT:
                return record
        raise ValueError(f"the run never dried to {PARTIAL_WATER_LEFT} of its water")

    def skin_regions(self) -> dict:
        """(n_skin,) masks: fingers, forearm, dependent, upper."""
        x = self.body.skin.vertices[:, 0]
        return {"fingers": x > FINGERS_X, "forearm": x < FOREARM_X, **self.livor.regions}

    def lab(self, records) -> dict:
        """Mean Lab (k, 3) of each skin region for each record."""
        to_skin = self.body.node_to_skin
        phi0 = self.moisture.params.tissue.initial_moisture
        k = len(records)
        fields = {name: np.repeat(value, k, axis=0) for name, value in self.livor_fields.items()}
        fields["moisture"] = np.stack([to_skin @ r["moisture"] for r in records]) / phi0
        fields["methaemoglobin_fraction"] = np.stack(
            [to_skin @ r["methaemoglobin"] for r in records]
        )
        fields["sulfhaemoglobin_fraction"] = np.stack(
            [to_skin @ r["sulfhaemoglobin"] for r in records]
        )
        return skin_lab(fields, self.skin_regions())

    def area_ratio(self, record) -> float:
        """Skin area over the area of its tracking points on the deformed volume [1]."""
        import igl

        faces = self.body.skin.faces
        tracked = self.body.tracking_points(record["position"])
        return float(
            igl.doublearea(record["skin"], faces).sum() / igl.doublearea(tracked, faces).sum()
        )


def experiment(scenario_dir=None) -> MummificationExperiment:
    """The mummification validation experiment of ``validation/mummification.toml``, run."""
    return MummificationExperiment(load_scenario("mummification", scenario_dir)).run()


# --------------------------------------------------------------------------- moisture, shape


def fingers_dry_first(exp: MummificationExperiment, out_dir=None) -> dict:
    """Forearm minus finger mean moisture [1] when 30 % of the water has gone (Fig. 46)."""
    x, flesh = exp.body.tet_nodes[:, 0], ~exp.body.node_is_bone
    phi = exp.partial["moisture"]
    fingers, forearm = phi[flesh & (x > FINGERS_X)].mean(), phi[flesh & (x < FOREARM_X)].mean()
    fig, axes = figure(size=(6.0, 2.4))
    skin = exp.body.skin.vertices
    im = axes[0, 0].scatter(
        skin[:, 0], skin[:, 1], c=exp.body.node_to_skin @ phi, s=3, cmap="RdYlBu", vmin=0, vmax=1
    )
    axes[0, 0].set_aspect("equal")
    axes[0, 0].set_title(f"skin moisture, day {exp.partial['time_s'] / DAY - 0.5:.0f} of drying")
    fig.colorbar(im, ax=axes[0, 0], shrink=0.8)
    picture = save_figure(fig, out_dir, "mummification_moisture.png")
    return claim(
        "mummification.fingers_dry_first",
        "\"As expected, the fingers dry out quickest ... nearly completely dehydrated. The "
        "forearm and wrist on the other hand still contain about two third of the initial "
        "water content\" (F17 6.8.1, Fig. 46)",
        forearm - fingers,
        (">=", 0.2),
        "1 (moisture, forearm - fingers)",
        picture,
        fingers=float(fingers),
        forearm=float(forearm),
        water_left=exp.partial["water_left"],
    )


def volume_follows_moisture(exp: MummificationExperiment, out_dir=None) -> dict:
    """|V - V(S_v)| over the expected volume loss at the end of the run [1] (6.94-6.98)."""
    last = exp.run().records[-1]
    state = BodyState(node_moisture=last["moisture"])
    rest = exp.shrinkage.volumes.sum()
    expected = exp.shrinkage.target_volume_ratio(state) @ exp.shrinkage.volumes
    actual = exp.shrinkage.flesh_volume(last["position"])
    return claim(
        "mummification.volume_follows_moisture",
        "\"The change in the moisture content causes internal body strains that lead to the "
        "deformation of the flesh volume\"; \"The arm has shrunk significantly\" "
        "(F17 6.8.2, Figs. 49, 51); volume through S_v (6.95)",
        abs(actual - expected) / (rest - expected),
        ("<=", 0.05),
        "1 (volume error / expected loss)",
        "mummification_shape.png",
        volume_ratio=float(actual / rest),
        expected_ratio=float(expected / rest),
    )


def skin_wrinkles(exp: MummificationExperiment, out_dir=None) -> dict:
    """Rise of the skin-to-volume area ratio from rest to the end of the run [1] (Figs. 55-56)."""
    records = exp.run().records
    ratios = np.array([exp.area_ratio(r) for r in records])
    volume = np.array([exp.shrinkage.flesh_volume(r["position"]) for r in records])
    fig, axes = figure(1, 2, size=(3.6, 2.8))
    days = (np.array([r["time_s"] for r in records]) - records[0]["time_s"]) / DAY
    axes[0, 0].plot(days, volume / exp.shrinkage.volumes.sum(), marker=".")
    axes[0, 0].set_ylabel("flesh volume / rest")
    axes[0, 1].plot(days, ratios, marker=".")
    axes[0, 1].set_ylabel("skin area / volume surface")
    for ax in axes[0]:
        ax.set_xlabel("days of drying")
    picture = save_figure(fig, out_dir, "mummification_shape.png")
    return claim(
        "mummification.skin_wrinkles",
        "\"The skin dynamics are applied ... This results in a more wrinkled look\"; skin "
        "folds as the volume under it shrinks (F17 6.8.3, Figs. 55-56)",
        ratios[-1] - ratios[0],
        (">=", 0.05),
        "1 (area ratio, end - start)",
        picture,
        start=float(ratios[0]),
        end=float(ratios[-1]),
    )


def bones_fixed(exp: MummificationExperiment, out_dir=None) -> dict:
    """Largest bone node displacement over the run relative to the body diagonal [1]: an
    invariant (the shrinkage solve holds bone nodes fixed), reported apart from the claims."""
    diagonal = np.linalg.norm(np.ptp(exp.body.tet_nodes, axis=0))
    worst = max(r["bone_shift"] for r in exp.run().records)
    return invariant(
        "mummification.bones_fixed",
        "bones stay rigid; \"the bone can be seen underneath the skin\" as the flesh shrinks "
        "onto it (F17 6.5, 6.8.2, Fig. 51b)",
        worst / diagonal,
        ("<", 1e-9),
        "1 (displacement / body diagonal)",
    )


# --------------------------------------------------------------------------- shading


def shading(exp: MummificationExperiment, out_dir=None) -> list[dict]:
    """Figs. 58-60: blood-deprived skin browns and darkens, fingers first, pooled skin darker."""
    first, partial, last = exp.run().records[0], exp.partial, exp.records[-1]
    lab = exp.lab([first, partial, last])
    upper, dependent = lab["upper"], lab["dependent"]
    finger_change = float(delta_e00(lab["fingers"][1], lab["fingers"][0]))
    forearm_change = float(delta_e00(lab["forearm"][1], lab["forearm"][0]))
    picture = _plot_swatches(exp, out_dir)
    return [
        claim(
            "shading.darkens",
            "areas \"dehydrated, and as such, are appearing drier and darker\" (F17 6.8.4, "
            "Fig. 60b); blood-deprived (upper) skin",
            float(upper[2, 0] - upper[0, 0]),
            ("<=", -VISIBLE_DE00),
            "L* (end - start of drying)",
            picture,
            start_L=float(upper[0, 0]),
            end_L=float(upper[2, 0]),
        ),
        claim(
            "shading.browns",
            "\"brown colouration on the fingers that spreads to the rest of the arm\"; "
            "\"the brown areas are the blood deprived areas\" (F17 6.8.4, Figs. 58-59): "
            "hue in the brown sector",
            float(hue_angle(upper[2])),
            ("in", BROWN_HUE_DEG),
            "deg (hue angle h_ab, upper skin)",
            picture,
            start_hue=float(hue_angle(upper[0])),
        ),
        claim(
            "shading.fingers_first",
            "\"In Figure 58b the arm has started to dehydrate, showing a brown colouration on the "
            "fingers\" (F17 6.8.4)",
            finger_change / max(forearm_change, 1e-12),
            (">", 1.0),
            "1 (dE00 fingers / dE00 forearm since drying began)",
            picture,
            fingers_dE00=finger_change,
            forearm_dE00=forearm_change,
        ),
        claim(
            "shading.pooled_darker",
            "\"The areas that are full of blood have turned a darker brown than the blood "
            "deprived areas\" (F17 6.8.4, Figs. 58d, 59a)",
            float(upper[2, 0] - dependent[2, 0]),
            (">=", 1.0),
            "L* (upper - dependent skin, end)",
            picture,
        ),
    ]


def _plot_swatches(exp, out_dir):
    records = exp.records[:: max(1, len(exp.records) // 6)] + [exp.records[-1]]
    lab = exp.lab(records)
    fig, axes = figure(size=(6.0, 2.4))
    ax = axes[0, 0]
    names = ("upper", "dependent", "fingers", "forearm")
    image = np.stack([lab_to_display(lab[n]) for n in names])
    ax.imshow(image, aspect="auto")
    ax.set_yticks(range(len(names)), names)
    ax.set_xticks(
        range(len(records)),
        [f"{(r['time_s'] - exp.records[0]['time_s']) / DAY:.0f}" for r in records],
    )
    ax.set_xlabel("days of drying")
    return save_figure(fig, out_dir, "shading_swatches.png")
