"""Livor mortis claims of F17 5.5 (Figs. 29-35) measured on the default-parameter simulation.

One :class:`LivorExperiment` (scenario ``validation/livor_lying.toml``: the ``test`` arm lying
palm down, gravity only, default :class:`~decaysim.solvers.livor.LivorParams`) is run once and
probed: snapshots every output interval, copies turned by 180 degrees (Fig. 34) and copies
pressed by a fingertip for a short time (Fig. 35). The same experiment feeds the forensic timing
table (:mod:`decaysim.analysis.validation.forensic`).

Every mechanism claim is also measured on a control run with that mechanism switched off
(:data:`CONTROLS`: no sedimentation, no haemolysis, no capillary distension, ...) and passes
only if the control run fails it (:func:`~decaysim.analysis.validation.common.claim`).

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
    invariant,
    load_scenario,
    save_figure,
    shared_body,
    skin_lab,
)
from decaysim.core.conditions import Conditions, PressureSphere, rotation_matrix
from decaysim.core.units import HOUR, MINUTE, unit
from decaysim.optics.appearance.livor import livor_textures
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
"""Turn times [h]: early livor, during fixation, after fixation (F17 Fig. 34 b-d)."""

CONTROLS = {
    "no sedimentation": {"sedimentation_velocity": 1e-9, "capillary_velocity": 1e-9},
    "no haemolysis": {"glucose_depletion_time": 7 * 24 * HOUR},
    "no capillary distension": {"capillary_distension_time": 30 * 24 * HOUR},
    "no oxygen consumption": {"oxygen_consumption_rate": 1e-8},
    "instant deoxygenation": {"oxygen_consumption_rate": 1e-2},
    "no re-oxygenation": {"reoxygenation_rate": 0.0},
}
"""Control runs: the default parameters with one mechanism switched off (range limits)."""

MIN_CONTRAST = 0.05
"""Smallest skin fill contrast [1] that counts as a livor pattern (a twentieth of capacity)."""

TEXTURE_RESOLUTION = 128
"""Texel resolution of the patchiness measurement [texels]."""

PRESS_TIMES_H = {"before": 2.0, "during": 8.0, "after": 12.5}
"""Press times [h] of Fig. 35 b-d (before, during and after fixation)."""


class LivorExperiment:
    """The default livor run of a validation scenario, with snapshots and probes.

    Args:
        scenario: a :class:`~decaysim.pipeline.scenario.Scenario` whose first phase is ``livor``.
        changes: parameter changes over the scenario's (a control run).
        duration: simulated time [s] (default: the phase's).

    Attributes:
        body, solver: the body and its :class:`LivorSolver` (scenario parameters and gravity).
        dt: time step [s]; duration: simulated time [s]; record_every: steps between snapshots.
        regions: (n_skin,) masks ``dependent`` and ``upper``.
        finger: the :class:`PressureSphere` of the press probes; ``pressed``: skin under it.
    """

    def __init__(self, scenario, *, changes: dict | None = None, duration: float | None = None):
        phase = scenario.config["phase"][0]
        if phase["process"] != "livor":
            raise ValueError(
                f"{scenario.path}: the first phase must be livor, got {phase['process']!r}"
            )
        (params,) = scenario.solver_params()[0]
        params = dataclasses.replace(params, **(changes or {}))
        self.scenario = scenario
        self.body = shared_body(scenario)
        b = scenario.config["body"]
        self.orientation = rotation_matrix(b["orientation_axis"], b["orientation_deg"])
        self.gravity = unit(scenario.config["environment"]["gravity"])
        self.conditions = Conditions(
            rotation=self.orientation, gravity_world=scenario.config["environment"]["gravity"]
        )
        self.solver = LivorSolver(self.body, params=params)
        self.solver.set_conditions(self.conditions)
        self.dt = phase["dt_s"]
        self.duration = phase["duration_h"] * HOUR if duration is None else duration
        self._controls: dict = {}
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
        self.max_oxygen_rise = self.max_blood_drift = None

    # ----------------------------------------------------------------- the run
    def run(self) -> LivorExperiment:
        """Step to :attr:`duration`, keeping a snapshot every :attr:`record_every` steps (once)."""
        if self.snapshots:
            return self
        state = self.initial_state()
        self.snapshots.append(self._snapshot(state))
        rise, steps = -np.inf, int(round(self.duration / self.dt))
        inner = ~self.solver.is_boundary

        def blood(s):
            return sum(getattr(s, name).sum() for name in LivorSolver.blood_fields)

        start, drift = blood(state), 0.0
        for k in range(1, steps + 1):
            before = state.node_oxygen_pressure[inner]
            self.solver.set_conditions(self.conditions)
            self.solver.step(state, self.dt)
            state.time += self.dt
            rise = max(rise, float((state.node_oxygen_pressure[inner] - before).max()))
            drift = max(drift, abs(blood(state) - start) / start)
            if k % self.record_every == 0:
                self.snapshots.append(self._snapshot(state))
        self.max_oxygen_rise, self.max_blood_drift = rise, drift
        return self

    @staticmethod
    def _snapshot(state):
        """A copy of the livor fields of ``state`` (all that the solver reads)."""
        from decaysim.core.body import BodyState

        return BodyState(
            time=state.time,
            body_orientation=state.body_orientation.copy(),
            **{name: getattr(state, name).copy() for name in LivorSolver.writes},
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

    def control(self, name: str, hours: float | None = None) -> LivorExperiment:
        """The same experiment with the mechanism :data:`CONTROLS` ``[name]`` switched off,
        run to ``hours`` [h] (default: the whole duration; once per name)."""
        duration = self.duration if hours is None else hours * HOUR
        hit = self._controls.get(name)
        if hit is None or hit.duration < duration:
            hit = LivorExperiment(self.scenario, changes=CONTROLS[name], duration=duration)
            self._controls[name] = hit.run()
        return hit

    def texel_patchiness(self, hours: float, region: str = "dependent") -> float:
        """Blotchiness of the skin's blood below the tet scale at ``hours`` [h] [1].

        The standard deviation over the region's texels of the texel saturation (vessel
        texture, F17 5.15) divided by the saturation interpolated from the nodes: 0 where the
        skin is evenly livid, about the texture's relative spread where it is blotchy.
        """
        state = self.at(hours)
        textures = livor_textures(self.solver, state, TEXTURE_RESOLUTION)
        op = self.body.texture_operator(TEXTURE_RESOLUTION)
        smooth = op.apply(self.skin_fields([state])["haemoglobin_saturation"][0])
        skin = self.body.skin.vertices @ -(self.orientation.T @ self.gravity)  # height [m]
        height = op.apply(skin)
        low, high = skin.min(), skin.max()
        span = REGION_QUANTILE * (high - low)
        inside = height <= low + span if region == "dependent" else height >= high - span
        use = op.covered & inside & (smooth > 0.05)
        return float((textures["haemoglobin_saturation"][use] / smooth[use]).std())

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

        Returns the skin contrast (mean dermal fill of the new dependent quarter minus the new
        upper quarter [1]) of the turned and the unturned copy after the same time, their
        reallocation ``(turned - still) / (2 max(|still|, MIN_CONTRAST))`` (1: the pattern
        moved entirely to the new lower side, 0: it stayed or there was none) and both states.
        """
        turned, still = self.at(hours), self.at(hours)
        R = rotation_matrix(self.orientation @ self.long_axis, 180.0)
        turned.body_orientation = R @ turned.body_orientation
        after = dataclasses.replace(self.conditions, rotation=turned.body_orientation)
        advance([self.solver], turned, TURN_AFTER, self.dt, conditions=after)
        advance([self.solver], still, TURN_AFTER, self.dt, conditions=self.conditions)
        self.solver.set_conditions(self.conditions)
        fields = self.skin_fields([turned, still])["haemoglobin_saturation"]
        # The turn swaps the regions: the old upper quarter is the new dependent one.
        new_low, new_up = self.regions["upper"], self.regions["dependent"]
        contrast = fields[:, new_low].mean(axis=1) - fields[:, new_up].mean(axis=1)
        realloc = (contrast[0] - contrast[1]) / (2.0 * max(abs(contrast[1]), MIN_CONTRAST))
        return {
            "turned_contrast": float(contrast[0]),
            "still_contrast": float(contrast[1]),
            "reallocation": float(realloc),
            "turned": turned,
            "still": still,
        }


def experiment(scenario_dir=None, name: str = "livor_lying") -> LivorExperiment:
    """A livor validation experiment, run: ``livor_lying`` (the package defaults, for the
    thesis' figures and the forensic timing table) or ``livor_cold`` (the same at 4 degC)."""
    return LivorExperiment(load_scenario(name, scenario_dir)).run()


# --------------------------------------------------------------------------- metrics


def _saturation(exp: LivorExperiment, hours: float, region: str) -> np.ndarray:
    fields = exp.skin_fields([exp.at(hours)])["haemoglobin_saturation"][0]
    return fields[exp.regions[region]]


def _sides(exp: LivorExperiment, hours: float = 6.0) -> float:
    """``min(s_dep - s_0, s_0 - s_up)`` [1] at ``hours``: both regions left the fill at death."""
    s0 = exp.solver.params.haematocrit
    dep, up = _saturation(exp, hours, "dependent").mean(), _saturation(exp, hours, "upper").mean()
    return float(min(dep - s0, s0 - up))


def dependent_side(exp: LivorExperiment, out_dir=None) -> dict:
    """Lower skin turns pink (blood fill above the value at death), upper skin pale (below).

    Value: ``min(s_dep - s_0, s_0 - s_up)`` at 6 h with ``s`` the mean skin blood fill of the
    region (the dermal compartment) and ``s_0`` the haematocrit at death; at least 0.1 (a
    tenth of the capacity) both ways. Picture: skin fill at 30 min and 6 h, side view.
    """
    s0 = exp.solver.params.haematocrit
    dep, up = _saturation(exp, 6.0, "dependent").mean(), _saturation(exp, 6.0, "upper").mean()
    fig, axes = figure(1, 2, size=(5.0, 2.6))
    skin = exp.body.skin.vertices @ exp.orientation.T
    along = skin @ (exp.orientation @ exp.long_axis)
    for ax, hours in zip(axes[0], (0.5, 6.0)):
        s = exp.skin_fields([exp.at(hours)])["haemoglobin_saturation"][0]
        im = ax.scatter(along, skin @ -exp.gravity, c=s, s=3, cmap="magma", vmin=0, vmax=1)
        ax.set_title(f"skin blood fill at {hours:g} h")
        ax.set_xlabel("along the arm [m]")
        ax.set_ylabel("height [m]")
        ax.set_aspect("equal")
    fig.colorbar(im, ax=axes[0, 1], shrink=0.8)
    picture = save_figure(fig, out_dir, "livor_saturation.png")
    control = "no sedimentation"
    return claim(
        "livor.dependent_side",
        "\"lower areas turn pink and higher areas turn pale\"; livor is visible in the lower "
        "lying areas (F17 5.5.1, Figs. 29-31)",
        _sides(exp),
        (">=", 0.1),
        "1 (fill above/below that at death)",
        picture,
        control=_sides(exp.control(control, 6.0)),
        control_run=control,
        dependent_saturation=float(dep),
        upper_saturation=float(up),
        at_death=float(s0),
    )


def _sinking(exp: LivorExperiment) -> tuple[float, float]:
    """Blood centroid shift 0 -> 2 h along gravity [mm] and its cosine with gravity [1]."""
    x = exp.body.tet_nodes

    def centroid(state):
        blood = sum(getattr(state, name) for name in LivorSolver.blood_fields)
        return blood @ x / blood.sum()

    shift = centroid(exp.at(2.0)) - centroid(exp.at(0.0))
    g_body = exp.orientation.T @ exp.gravity
    return float(shift @ g_body * 1e3), float(shift @ g_body / np.linalg.norm(shift))


def sinks_along_gravity(exp: LivorExperiment, out_dir=None) -> dict:
    """Shift of the blood centroid along gravity in the first 2 h [mm]; at least 1 mm (the
    control run without sedimentation moves it by rounding only)."""
    along, cosine = _sinking(exp)
    control = "no sedimentation"
    return claim(
        "livor.sinks_along_gravity",
        "\"the red blood cells move downwards under the influence of gravity\" "
        "(F17 5.2, 5.5.1, Fig. 29)",
        along,
        (">=", 1.0),
        "mm (centroid shift along gravity, 0 -> 2 h)",
        None,
        control=_sinking(exp.control(control, 2.0))[0],
        control_run=control,
        cosine=cosine,
    )


def patchy_then_confluent(exp: LivorExperiment, out_dir=None) -> dict:
    """Blotchiness of the dependent skin below the tet scale at 30 min over that at 6 h [1].

    The blotches are the small-vessel texture (F17 5.4.2); they merge as the dependent
    capillaries distend (:meth:`LivorSolver.distension`). See
    :meth:`LivorExperiment.texel_patchiness`.
    """

    def ratio(e):
        return e.texel_patchiness(0.5) / e.texel_patchiness(6.0)

    control = "no capillary distension"
    return claim(
        "livor.patchy_then_confluent",
        "\"At the start of livor mortis the skin looks patchy\"; the patches then enlarge to "
        "confluent lividity (F17 5.2, 5.5.2, Figs. 30b, 32)",
        ratio(exp),
        (">=", 2.0),
        "1 (texel blotchiness 30 min / 6 h)",
        "livor_saturation.png",
        control=ratio(exp.control(control, 6.0)),
        control_run=control,
        patchiness_30min=exp.texel_patchiness(0.5),
        patchiness_6h=exp.texel_patchiness(6.0),
    )


def turning(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """Fig. 34: lividity follows a turn before fixation, partly during, not after.

    Early: the reallocation of the skin's livor pattern 3 h after a turn at 2 h (1: all of
    it moved to the new lower side). During: the reallocation of a turn at 8 h relative to
    the early one. After: the mean CIEDE2000 over the skin between the turned and the
    unturned copy (turn at 12.5 h).
    """
    result = {name: exp.turn(hours) for name, hours in TURN_TIMES_H.items()}
    haemolysis = "no haemolysis"
    unfixed = {
        name: exp.control(haemolysis).turn(hours)
        for name, hours in TURN_TIMES_H.items()
        if name != "early"
    }

    def after_de(r):
        lab = linear_srgb_to_lab(
            appearance().albedo(exp.skin_fields([r["turned"], r["still"]]))
        )
        return float(delta_e00(lab[0], lab[1]).mean())

    early = result["early"]["reallocation"]
    fig, axes = figure(size=(4.2, 3.0))
    ax = axes[0, 0]
    names = list(TURN_TIMES_H)
    ax.bar(np.arange(3) - 0.18, [result[n]["still_contrast"] for n in names], 0.36, label="still")
    ax.bar(np.arange(3) + 0.18, [result[n]["turned_contrast"] for n in names], 0.36, label="turned")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xticks(range(3), [f"{n}\n{TURN_TIMES_H[n]:g} h" for n in names])
    ax.set_ylabel("skin fill, new lower - new upper [1]")
    ax.legend(fontsize=8)
    picture = save_figure(fig, out_dir, "livor_turning.png")
    sedimentation = "no sedimentation"
    return [
        claim(
            "livor.turn_before_fixation",
            "\"As the arm was turned early on, all haemoglobin moved into the newly lowered "
            "areas\" (F17 5.5.1, Fig. 34b)",
            early,
            (">=", 0.8),
            "1 (reallocation of the skin's livor pattern)",
            picture,
            control=exp.control(sedimentation, 5.0).turn(2.0)["reallocation"],
            control_run=sedimentation,
            still_contrast=result["early"]["still_contrast"],
            turned_contrast=result["early"]["turned_contrast"],
        ),
        claim(
            "livor.turn_during_fixation",
            "\"Turning the object during fixation ... shows only a slight reallocation of "
            "lividity\" (F17 5.5.3, Fig. 34c)",
            result["during"]["reallocation"] / early,
            ("between", (0.05, 0.5)),
            "1 (reallocation / that of the early turn)",
            picture,
            control=unfixed["during"]["reallocation"] / early,
            control_run=haemolysis,
        ),
        claim(
            "livor.turn_after_fixation",
            "\"Turning the object after livor mortis has become fixed ... lividity is visible at "
            "the same areas ... not affected by gravity\" (F17 5.5.3, Fig. 34d)",
            after_de(result["after"]),
            ("<", JND_DE00),
            "dE00 (mean over the skin, turned vs not)",
            picture,
            control=after_de(unfixed["after"]),
            control_run=haemolysis,
            reallocation=result["after"]["reallocation"],
        ),
    ]


def blanching(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """Fig. 35: a finger press blanches before fixation, partly during, not after (CIEDE2000).

    During fixation the press must blanch visibly (> 1 dE00) but at least a fifth less than
    before it ("not all colouration disappears")."""
    de = {name: exp.press(hours)["dE00"] for name, hours in PRESS_TIMES_H.items()}
    haemolysis = "no haemolysis"
    unfixed = exp.control(haemolysis)
    free = {name: unfixed.press(hours)["dE00"] for name, hours in PRESS_TIMES_H.items()}
    first = exp.press(PRESS_TIMES_H["before"])
    return [
        claim(
            "livor.press_before_fixation",
            "\"applying pressure to an area on the skin results in blanching ... The area turns "
            "white as blood is pressed out\" (F17 5.5.4, Figs. 35b, 36)",
            de["before"],
            (">", VISIBLE_DE00),
            "dE00 (pressed vs free skin)",
            "forensic_blanching.png",
            lightness_gain=float(first["pressed"][0] - first["free"][0]),
        ),
        claim(
            "livor.press_during_fixation",
            "\"pressure being applied during fixation. Some blanching still occurs, though not "
            "all colouration disappears\" (F17 5.5.4, Fig. 35c)",
            de["during"],
            ("between", (JND_DE00, 0.8 * de["before"])),
            "dE00 (pressed vs free skin)",
            "forensic_blanching.png",
            control=free["during"],
            control_run=haemolysis,
        ),
        claim(
            "livor.press_after_fixation",
            "\"pressure is applied after livor mortis has become fixed no blanching occurs\" "
            "(F17 5.5.4, Fig. 35d)",
            de["after"],
            ("<", JND_DE00),
            "dE00 (pressed vs free skin)",
            "forensic_blanching.png",
            control=free["after"],
            control_run=haemolysis,
        ),
    ]


def invariants(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """Properties true by construction, reported apart from the thesis claims."""
    exp.run()
    return [
        invariant(
            "livor.oxygen_never_rises_inside",
            "no node inside the body regains oxygen (consumption only; re-oxygenation acts "
            "through the skin alone)",
            exp.max_oxygen_rise,
            ("<=", 0.0),
            "mmHg (largest rise of an inner node's tension in a step)",
        ),
        invariant(
            "livor.blood_conserved",
            "haemoglobin is conserved (sum of mobile, fixed and dermal blood)",
            exp.max_blood_drift,
            ("<=", 1e-9),
            "1 (largest relative change of the total over the run)",
        ),
    ]


def metrics(exp: LivorExperiment, out_dir=None) -> list[dict]:
    """Every livor claim and invariant, in report order."""
    return [
        dependent_side(exp, out_dir),
        sinks_along_gravity(exp, out_dir),
        patchy_then_confluent(exp, out_dir),
        *turning(exp, out_dir),
        *blanching(exp, out_dir),
        *invariants(exp, out_dir),
    ]
