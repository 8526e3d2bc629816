"""Livor mortis claims of F17 5.5 (Figs. 29-35) measured on the default-parameter simulation.

One :class:`LivorExperiment` (scenario ``validation/livor_lying.toml``: the ``test`` arm lying
palm down, gravity only, default :class:`~decaysim.solvers.livor.LivorParams`) is run once and
probed: snapshots every output interval, copies turned by 180 degrees (Fig. 34) and copies
pressed by a fingertip for a short time (Fig. 35). The same experiment feeds the forensic timing
table (:mod:`decaysim.analysis.validation.forensic`).

Regions (rest skin, world frame of the scenario's initial orientation): the *dependent* skin is
the lowest quarter of the skin's height range along gravity, the *upper* skin the highest
quarter.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from decaysim.analysis.validation.common import (
    JND_DE00,
    VISIBLE_DE00,
    appearance,
    claim,
    figure,
    load_scenario,
    save_figure,
    shared_body,
    skin_lab,
)
from decaysim.core.conditions import Conditions, PressureSphere, rotation_matrix
from decaysim.core.units import HOUR, MINUTE, unit
from decaysim.optics.colour import delta_e00, linear_srgb_to_lab
from decaysim.pipeline.timeline import advance
from decaysim.solvers.livor import LivorSolver

REGION_QUANTILE = 0.25
"""Share of the skin's height range along gravity that makes the dependent (upper) region [1]."""

PRESS_DURATION = 1.0 * MINUTE
"""How long a finger press lasts [s]: forensic thumb pressure lasts seconds; three 20 s steps."""

FINGER = dict(depth=0.008, radius=0.012, falloff=0.01)
"""Fingertip press: depth into the skin [m], tip radius [m], capacity falloff [m]."""

TURN_AFTER = 3.0 * HOUR
"""How long the turned copies lie before they are compared [s] (Fig. 34)."""

TURN_TIMES_H = {"early": 2.0, "during": 8.0, "after": 12.5}
"""Turn times [h]: early livor, during fixation (onset 6 h), after fixation (F17 Fig. 34 b-d)."""

VARIANCE_FLOOR = 1e-12
"""Smallest saturation variance [1] told apart from rounding (a uniformly full or empty region)."""

PRESS_TIMES_H = {"before": 2.0, "during": 8.0, "after": 12.5}
"""Press times [h] of Fig. 35 b-d (before, during and after fixation)."""


class LivorExperiment:
    """The default livor run of a validation scenario, with snapshots and probes.

    Args:
        scenario: a :class:`~decaysim.pipeline.scenario.Scenario` whose first phase is ``livor``.

    Attributes:
        body, solver: the body and its :class:`LivorSolver` (scenario parameters and gravity).
        dt: time step [s]; duration: simulated time [s]; record_every: steps between snapshots.
        regions: (n_skin,) masks ``dependent`` and ``upper``.
        finger: the :class:`PressureSphere` of the press probes; ``pressed``: skin under it.
    """

    def __init__(self, scenario):
        phase = scenario.config["phase"][0]
        if phase["process"] != "livor":
            raise ValueError(
                f"{scenario.path}: the first phase must be livor, got {phase['process']!r}"
            )
        (params,) = scenario.solver_params()[0]
        self.body = shared_body(scenario)
        b = scenario.config["body"]
        self.orientation = rotation_matrix(b["orientation_axis"], b["orientation_deg"])
        self.gravity = unit(scenario.config["environment"]["gravity"])
        self.conditions = Conditions(
            rotation=self.orientation, gravity_world=scenario.config["environment"]["gravity"]
        )
        self.solver = LivorSolver(self.body, params=params)
        self.solver.set_conditions(self.conditions)
        self.dt, self.duration = phase["dt_s"], phase["duration_h"] * HOUR
        self.record_every = scenario.config["output"]["every_steps"]
        g_body = self.orientation.T @ self.gravity
        skin = self.body.skin.vertices
        height = skin @ -g_body
        low, high = height.min(), height.max()
        span = REGION_QUANTILE * (high - low)
        self.regions = {"dependent": height <= low + span, "upper": height >= high - span}
        # Finger: the lowest skin point in the middle half of the body's longest axis.
        extent = np.ptp(skin, axis=0)
        self.long_axis = np.eye(3)[np.argmax(extent)]
        along = skin @ self.long_axis
        middle = np.abs(along - np.median(along)) <= 0.25 * np.ptp(along)
        tip = skin[np.flatnonzero(middle)[np.argmin(height[middle])]]
        self.finger = PressureSphere.finger(tip, -g_body, **FINGER)
        self.pressed = self.finger.distance(skin) <= 0
        self.snapshots: list = []
        self.max_oxygen_rise = None

    # ----------------------------------------------------------------- the run
    def run(self) -> LivorExperiment:
        """Step to :attr:`duration`, keeping a snapshot every :attr:`record_every` steps (once)."""
        if self.snapshots:
            return self
        state = self.initial_state()
        self.snapshots.append(self._snapshot(state))
        rise, steps = -np.inf, int(round(self.duration / self.dt))
        for k in range(1, steps + 1):
            before = state.node_oxygen_pressure.copy()
            self.solver.set_conditions(self.conditions)
            self.solver.step(state, self.dt)
            state.time += self.dt
            rise = max(rise, float((state.node_oxygen_pressure - before).max()))
            if k % self.record_every == 0:
                self.snapshots.append(self._snapshot(state))
        self.max_oxygen_rise = rise
        return self

    @staticmethod
    def _snapshot(state):
        """A copy of the livor fields of ``state`` (all that the solver reads)."""
        from decaysim.core.body import BodyState

        return BodyState(
            time=state.time,
            body_orientation=state.body_orientation.copy(),
            node_haemoglobin=state.node_haemoglobin.copy(),
            node_fixed_haemoglobin=state.node_fixed_haemoglobin.copy(),
            node_oxygen_pressure=state.node_oxygen_pressure.copy(),
        )

    def initial_state(self):
        """A state at death in the scenario's orientation."""
        from decaysim.core.body import BodyState

        state = BodyState.at_rest(self.body)
        self.solver.initialise(state)
        state.body_orientation = self.orientation.copy()
        return state

    @property
    def times(self) -> np.ndarray:
        """(k,) snapshot times [s]."""
        return np.array([s.time for s in self.run().snapshots])

    def at(self, hours: float):
        """A copy of the snapshot at ``hours`` [h] (must be a snapshot time)."""
        k = int(np.argmin(np.abs(self.times - hours * HOUR)))
        if abs(self.times[k] - hours * HOUR) > 1e-6:
            raise ValueError(f"no snapshot at {hours} h (every {self.record_every * self.dt} s)")
        return copy.deepcopy(self.snapshots[k])

    # ----------------------------------------------------------------- colours and probes
    def skin_fields(self, states) -> dict:
        """Per-vertex livor fields [1], shape (k, n_skin), of a list of states."""
        to_skin = self.body.node_to_skin
        per_state = [
            {name: to_skin @ value for name, value in self.solver.diagnostics(s).items()}
            for s in states
        ]
        return {
            k: np.stack([f[k] for f in per_state])
            for k in ("haemoglobin_saturation", "oxygen_saturation")
        }

    def region_lab(self, states, regions=None) -> dict:
        """Mean Lab (k, 3) of the regions (default :attr:`regions`) for each state."""
        return skin_lab(self.skin_fields(states), regions or self.regions)

    def press(self, hours: float) -> dict:
        """Press the finger for :data:`PRESS_DURATION` at ``hours`` [h] and compare the colours.

        Returns the Lab of the pressed skin with (``pressed``) and without (``free``) the press
        after the same time, and their CIEDE2000 ``dE00``.
        """
        free, pressed = self.at(hours), self.at(hours)
        finger = dataclasses.replace(self.conditions, pressures=(self.finger,))
        advance([self.solver], free, PRESS_DURATION, self.dt, conditions=self.conditions)
        advance([self.solver], pressed, PRESS_DURATION, self.dt, conditions=finger)
        lab = self.region_lab([free, pressed], {"pressed": self.pressed})["pressed"]
        return {"free": lab[0], "pressed": lab[1], "dE00": float(delta_e00(lab[0], lab[1]))}

    def turn(self, hours: float) -> dict:
        """Turn a copy by 180 degrees about the long axis at ``hours`` [h]; lie it for TURN_AFTER.

        Returns the offsets [m] of the blood centroid from the capacity centroid along the new
        gravity (body frame) before and after, and the states after the same time turned and
        not turned.
        """
        turned, still = self.at(hours), self.at(hours)
        R = rotation_matrix(self.orientation @ self.long_axis, 180.0)
        turned.body_orientation = R @ turned.body_orientation
        after = dataclasses.replace(self.conditions, rotation=turned.body_orientation)
        advance([self.solver], turned, TURN_AFTER, self.dt, conditions=after)
        advance([self.solver], still, TURN_AFTER, self.dt, conditions=self.conditions)
        g_new = (R @ self.orientation).T @ self.gravity
        x, c = self.body.tet_nodes, self.solver.capacity
        centre = c @ x / c.sum()

        def offset(state):
            blood = state.node_haemoglobin + state.node_fixed_haemoglobin
            return float((blood @ x / blood.sum() - centre) @ g_new)

        return {"before": offset(still), "after": offset(turned), "turned": turned, "still": still}


def experiment(scenario_dir=None, name: str = "livor_lying") -> LivorExperiment:
    """A livor validation experiment, run: ``livor_lying`` (the thesis' Table 5.1 parameters,
    for the figures' claims) or ``livor_forensic`` (the package defaults, for the timing table)."""
    return LivorExperiment(load_scenario(name, scenario_dir)).run()


# --------------------------------------------------------------------------- metrics


def _saturation(exp: LivorExperiment, hours: float, region: str) -> np.ndarray:
    fields = exp.skin_fields([exp.at(hours)])["haemoglobin_saturation"][0]
    return fields[exp.regions[region]]


def dependent_side(exp: LivorExperiment, out_dir=None) -> dict:
    """Lower skin turns pink (saturation above the value at death), upper skin pale (below).

    Value: ``min(s_dep - s_0, s_0 - s_up)`` at 6 h with ``s`` the mean skin haemoglobin
    saturation (h + f)/c [1] of the region and ``s_0`` the haematocrit at death; above 0 both
    happen. Picture: skin saturation at 30 min and 6 h, side view.
    """
    s0 = exp.solver.params.haematocrit
    dep, up = _saturation(exp, 6.0, "dependent").mean(), _saturation(exp, 6.0, "upper").mean()
    fig, axes = figure(1, 2, size=(5.0, 2.6))
    skin = exp.body.skin.vertices @ exp.orientation.T
    along = skin @ (exp.orientation @ exp.long_axis)
    for ax, hours in zip(axes[0], (0.5, 6.0)):
        s = exp.skin_fields([exp.at(hours)])["haemoglobin_saturation"][0]
        im = ax.scatter(along, skin @ -exp.gravity, c=s, s=3, cmap="magma", vmin=0, vmax=1)
        ax.set_title(f"skin (h+f)/c at {hours:g} h")
        ax.set_xlabel("along the arm [m]")
        ax.set_ylabel("height [m]")
        ax.set_aspect("equal")
    fig.colorbar(im, ax=axes[0, 1], shrink=0.8)
    picture = save_figure(fig, out_dir, "livor_saturation.png")
    return claim(
        "livor.dependent_side",
        "\"lower areas turn pink and higher areas turn pale\"; livor is visible in the lower "
        "lying areas (F17 5.5.1, Figs. 29-31)",
        min(dep - s0, s0 - up),
        (">", 0.0),
        "1 (saturation above/below that at death)",
        picture,
        dependent_saturation=float(dep),
        upper_saturation=float(up),
        at_death=float(s0),
    )


def sinks_along_gravity(exp: LivorExperiment, out_dir=None) -> dict:
    """Cosine between the blood centroid's displacement (0 -> 2 h) and gravity [1]."""
    x = exp.body.tet_nodes

    def centroid(state):
        blood = state.node_haemoglobin + state.node_fixed_haemoglobin
        return blood @ x / blood.sum()

    shift = centroid(exp.at(2.0)) - centroid(exp.at(0.0))
    g_body = exp.orientation.T @ exp.gravity
    cosine = float(shift @ g_body / np.linalg.norm(shift))
    return claim(
        "livor.sinks_along_gravity",
        "\"the red blood cells move downwards under the influence of gravity\" "
        "(F17 5.2, 5.5.1, Fig. 29)",
        cosine,
        (">=", 0.9),
        "1 (cosine)",
        None,
        shift_m=float(np.linalg.norm(shift)),
    )


def patchy_then_confluent(exp: LivorExperiment, out_dir=None) -> dict:
    """Variance of the dependent skin's saturation at 30 min over that at 6 h [1].

    No vessel texture: F17 attributes the early patchiness to the irregular tet edge network.
    Variances below :data:`VARIANCE_FLOOR` are rounding and count as the floor.
    """
    early, late = _saturation(exp, 0.5, "dependent"), _saturation(exp, 6.0, "dependent")
    return claim(
        "livor.patchy_then_confluent",
        "\"At the start of livor mortis the skin looks patchy ... The irregular edge network "
        "causes a similar patchy appearance\"; the patches then enlarge to confluent "
        "lividity (F17 5.2, 5.5.2, Figs. 30b, 32)",
        early.var() / max(late.var(), VARIANCE_FLOOR),
        (">=", 2.0),
        "1 (variance ratio 30 min / 6 h)",
        "livor_saturation.png",
        variance_30min=float(early.var()),
        variance_6h=float(late.var()),
    )


def turning(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """Fig. 34: lividity follows a turn before fixation, partly during, not after.

    Offsets are along the new gravity from the capacity centroid [m] (negative: the pool is on
    the side that is now up). Early: the new pool's offset relative to the old one. During:
    the shift (after - before) relative to the early shift. After: the mean CIEDE2000 over the
    skin between the turned and the unturned copy.
    """
    result = {name: exp.turn(hours) for name, hours in TURN_TIMES_H.items()}
    shift = {name: r["after"] - r["before"] for name, r in result.items()}
    early = result["early"]
    mirrored = early["after"] / abs(early["before"])
    after = result["after"]
    lab = linear_srgb_to_lab(
        appearance().albedo(exp.skin_fields([after["turned"], after["still"]]))
    )
    de_after = float(delta_e00(lab[0], lab[1]).mean())
    fig, axes = figure(size=(4.2, 3.0))
    ax = axes[0, 0]
    names = list(TURN_TIMES_H)
    ax.bar(
        np.arange(3) - 0.18, [result[n]["before"] * 1e3 for n in names], 0.36, label="not turned"
    )
    ax.bar(np.arange(3) + 0.18, [result[n]["after"] * 1e3 for n in names], 0.36, label="turned")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xticks(range(3), [f"{n}\n{TURN_TIMES_H[n]:g} h" for n in names])
    ax.set_ylabel("blood centroid along new gravity [mm]")
    ax.legend(fontsize=8)
    picture = save_figure(fig, out_dir, "livor_turning.png")
    return [
        claim(
            "livor.turn_before_fixation",
            "\"As the arm was turned early on, all haemoglobin moved into the newly lowered "
            "areas\" (F17 5.5.1, Fig. 34b)",
            mirrored,
            (">=", 0.8),
            "1 (new pool offset / old pool offset)",
            picture,
            offset_before_m=early["before"],
            offset_after_m=early["after"],
        ),
        claim(
            "livor.turn_during_fixation",
            "\"Turning the object during fixation ... shows only a slight reallocation of "
            "lividity\" (F17 5.5.3, Fig. 34c)",
            shift["during"] / shift["early"],
            ("between", (0.05, 0.5)),
            "1 (shift / shift of the early turn)",
            picture,
            shift_m=shift["during"],
        ),
        claim(
            "livor.turn_after_fixation",
            "\"Turning the object after livor mortis has become fixed ... lividity is visible at "
            "the same areas ... not affected by gravity\" (F17 5.5.3, Fig. 34d)",
            de_after,
            ("<", JND_DE00),
            "dE00 (mean over the skin, turned vs not)",
            picture,
            shift_ratio=shift["after"] / shift["early"],
        ),
    ]


def blanching(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """Fig. 35: a finger press blanches before fixation, partly during, not after (CIEDE2000)."""
    de = {name: exp.press(hours) for name, hours in PRESS_TIMES_H.items()}
    before, during, after = (de[n]["dE00"] for n in ("before", "during", "after"))
    lighter = float(de["before"]["pressed"][0] - de["before"]["free"][0])
    return [
        claim(
            "livor.press_before_fixation",
            "\"applying pressure to an area on the skin results in blanching ... The area turns "
            "white as blood is pressed out\" (F17 5.5.4, Figs. 35b, 36)",
            before,
            (">", VISIBLE_DE00),
            "dE00 (pressed vs free skin)",
            "forensic_blanching.png",
            lightness_gain=lighter,
        ),
        claim(
            "livor.press_during_fixation",
            "\"pressure being applied during fixation. Some blanching still occurs, though not "
            "all colouration disappears\" (F17 5.5.4, Fig. 35c)",
            during,
            ("between", (JND_DE00, before)),
            "dE00 (pressed vs free skin)",
            "forensic_blanching.png",
        ),
        claim(
            "livor.press_after_fixation",
            "\"pressure is applied after livor mortis has become fixed no blanching occurs\" "
            "(F17 5.5.4, Fig. 35d)",
            after,
            ("<", JND_DE00),
            "dE00 (pressed vs free skin)",
            "forensic_blanching.png",
        ),
    ]


def oxygen_falls(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """No node regains oxygen; the blood is fully deoxygenated once fixed (F17 5.5.2)."""
    exp.run()
    final = exp.solver.diagnostics(exp.at(12.0))["oxygen_saturation"]
    return [
        claim(
            "livor.oxygen_never_rises",
            "oxygen saturation decreases over time: \"the gradual discolouration of blood filled "
            "area to purple and blue due to oxygen loss\" (F17 5.2, 7.1, Figs. 31d, 33b)",
            exp.max_oxygen_rise,
            ("<=", 0.0),
            "mmHg (largest rise of a node's tension in a step)",
        ),
        claim(
            "livor.deoxygenated_when_fixed",
            "complete deoxygenation within about 11 h (F17 5.5, 2000 steps of 1/3 min)",
            float(final.max()) + 0.0,
            ("<=", 0.01),
            "1 (largest oxygen saturation at 12 h)",
        ),
    ]


def metrics(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """Every livor claim, in report order."""
    return [
        dependent_side(exp, out_dir),
        sinks_along_gravity(exp, out_dir),
        patchy_then_confluent(exp, out_dir),
        *turning(exp, out_dir),
        *blanching(exp, out_dir),
        *oxygen_falls(exp, out_dir),
    ]
