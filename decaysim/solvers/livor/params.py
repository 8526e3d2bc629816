"""Livor mortis parameters (F17 Table 5.1, in seconds), the Kelman (1966) oxygen
dissociation curve and the small-vessel texture (F17 5.4.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from decaysim.core.config import check_range, validate_ranges
from decaysim.core.units import HOUR, MINUTE

# Kelman (1966) oxygen dissociation coefficients a1..a7 for p in mmHg (DESIGN 3.1).
KELMAN_COEFFICIENTS = (
    -8.5322289e3,
    2.1214010e3,
    -6.7073989e1,
    9.3596087e5,
    -3.1346258e4,
    2.3961674e3,
    -6.7104406e1,
)


def kelman_saturation(pressure) -> np.ndarray:
    """Oxygen saturation [1] of haemoglobin at oxygen partial pressure ``pressure`` [mmHg].

    Kelman's rational fit (F17 5.6); it dips below zero under about 4 mmHg, so the result is
    clamped to [0, 1].
    """
    p = np.asarray(pressure, dtype=np.float64)
    a1, a2, a3, a4, a5, a6, a7 = KELMAN_COEFFICIENTS
    num = p * (a1 + p * (a2 + p * (a3 + p)))
    den = a4 + p * (a5 + p * (a6 + p * (a7 + p)))
    return np.clip(num / den, 0.0, 1.0)


def kelman_pressure(saturation) -> np.ndarray:
    """Oxygen partial pressure [mmHg] at which Kelman's curve gives ``saturation`` [1].

    Inverse of :func:`kelman_saturation` on its rising branch, tabulated on a uniform grid of
    2^14 saturations (linear interpolation; the pressure's error is below 1e-4 mmHg up to a
    saturation of 0.99, and the table ends at 200 mmHg). Saturation 0 maps to the pressure
    where the clamped curve leaves 0.
    """
    s = np.clip(np.asarray(saturation, dtype=np.float64), 0.0, 1.0) * (_GRID_SIZE - 1)
    index = np.minimum(s.astype(np.intp), _GRID_SIZE - 2)
    s -= index
    low = _PRESSURE_GRID[index]
    return low + s * (_PRESSURE_GRID[index + 1] - low)


def _pressure_grid(size: int) -> np.ndarray:
    """Kelman pressures [mmHg] at ``size`` uniform saturations in [0, 1] (table inversion)."""
    p = np.arange(0.0, 200.0, 0.001)
    s = kelman_saturation(p)
    keep = np.concatenate([[True], np.diff(s) > 0]) & (np.arange(len(p)) >= np.argmax(s > 0) - 1)
    return np.interp(np.linspace(0.0, 1.0, size), s[keep], p[keep])


_GRID_SIZE = 2**14
_PRESSURE_GRID = _pressure_grid(_GRID_SIZE)

MODELS = ("physical", "f17")
"""Transport and chemistry models of :class:`LivorParams`: ``physical`` (default: finite-volume
sedimentation in m/s, temperature-driven oxygen consumption and haemolysis) and ``f17`` (the
thesis' per-edge transport, linear oxygen decline and fixation onset, F17 5.3-5.14)."""


@dataclass(frozen=True)
class LivorParams:
    """Blood dynamics parameters in SI units (validated on creation).

    Out-of-range values raise ValueError naming the parameter, the value and the range.

    ``model = "physical"`` (default) moves blood by a finite-volume sedimentation flux, so the
    pooling times do not depend on the tet size, and lets oxygen consumption and fixation run
    on the body's cooling curve. Haemoglobin fixation is haemolysis: red cells use up their
    glucose (and with it their ATP and membrane integrity) after a normally distributed time
    (mean mu, spread sigma), then lyse at rate k_l, and the free haemoglobin diffuses out of
    the vessels into the tissue where it no longer moves with gravity or blanches under
    pressure (Madea 2016, *Estimation of the Time Since Death*, 3rd ed., ch. "Livor mortis";
    Saukko & Knight 2016, *Knight's Forensic Pathology*, 4th ed., ch. 2). On the
    37 degC-equivalent clock tau (:mod:`.thermal`) the lysed (fixed) share is the
    exponentially modified Gaussian CDF
    ``Phi(z) - exp(-k_l (tau - mu) + k_l^2 sigma^2 / 2) Phi(z - k_l sigma)``,
    ``z = (tau - mu) / sigma``.

    ``model = "f17"`` is the thesis' model: per-edge transport at ``transport_rate``, a linear
    oxygen decline and a fixation that starts at ``fixation_onset`` (F17 Table 5.1, 5.3-5.14),
    kept for the thesis' figures.

    Attributes:
        model: one of :data:`MODELS`.
        total_blood: b, total blood in the body part [ml]; Table 5.1 [1e3, 1e8], 5000.
        time_step: default step for benchmarks and validation (F17's reference step) [s];
            Table 5.1 [1e-4, 1] min, 1/3 min.
        haematocrit: share of the vessels' capacity that blood fills at death, h(0) = c x
            haematocrit (F17 5.2) [1]; default 0.45, range (0, 1].
        sedimentation_velocity: physical model: speed [m/s] at which blood drains downwards
            through the tissue's vascular network in the direction of gravity, between the
            nodes (first stage of hypostasis: the drift velocity of the finite-volume flux,
            hindered by the receivers' fill). Default 5e-5 m/s (18 cm/h): the blood of a limb
            pools in its lower part within the first hour, as in the thesis' figures (F17 5.5,
            Figs. 29-31) and in forensic practice, where livor shifts within an hour or two
            after a turn during the first hours (Madea 2016). Range [1e-9, 1e-3] m/s.
        capillary_velocity: physical model: speed [m/s] at which red cells settle into the
            open dermal capillaries of the dependent skin and out of those of the upper skin
            (second stage: filling of the dependent capillaries over hours; :mod:`.dermis`;
            the capillaries conduct as far as they have opened, see
            ``capillary_distension_time``). Default 6e-7 m/s (2.2 mm/h, time constant
            d / v = 42 min for the default dermis once open): inside the sedimentation rate
            of stagnant blood (Westergren reference range 0-20 mm/h; ICSH 1993), chosen so
            that livor becomes visible within 20 min - 2 h (``validate all``). Range
            [1e-9, 1e-3] m/s.
        dermis_thickness: physical model: thickness of the dermal capillary layer whose blood
            shows as livor [m] (:mod:`.dermis`); default 1.5 mm (dermis of the forearm and
            trunk 1-2 mm; the two-layer skin model of DESIGN 4). Range [0.1, 5] mm.
        initial_oxygen_saturation: physical model: oxygen saturation of the blood at death
            [1]; default 0.70, mixed-venous blood (SvO2 0.65-0.75; Guyton & Hall 2016,
            *Textbook of Medical Physiology*, 13th ed., ch. 41). Range [0, 1].
        oxygen_consumption_rate: physical model: first-order rate at which the surviving
            tissue consumes the blood's oxygen at 37 degC [1/s]; default 1/h. Skin and muscle
            keep respiring for hours after circulatory arrest; with it the validation arm at
            20 degC keeps about two thirds of its saturation at 30 min (pink early livor) and
            loses most of it by 6 h (purple-red). Range [1e-8, 1e-2] 1/s.
        glucose_depletion_time: physical model: mean 37 degC-equivalent time after which the
            red cells of stagnant blood have used up the glucose that keeps their ATP and
            membranes intact [s]; default 1.8 h: red-cell glycolysis (about 1.5 umol glucose per
            ml of cells per hour at 37 degC; Beutler 1984, *Red Cell Metabolism*, 3rd ed.)
            and the surrounding tissue use up the few umol of glucose per ml of blood within
            hours. Range [60 s, 7 days].
        glucose_depletion_spread: standard deviation of that time between cells [s]; default
            0.4 h, range [60 s, 7 days].
        haemolysis_rate: physical model: rate at which depleted red cells lyse and their
            haemoglobin diffuses into the tissue at 37 degC [1/s]; default 3/h. The three
            values are chosen so that the lysed share (the fixed share of the blood) is 0.02
            at 2 h, about one half at 6 h and above 0.9 at 10 h on the validation arm at
            20 degC (livor shifts completely until about 6 h and is fixed after 8-12 h;
            Madea 2016); no measured post-mortem haemolysis kinetics exist to fit. Range
            [1e-8, 1e-2] 1/s.
        capillary_distension_time: physical model: time constant [s] with which the dependent
            capillaries fill and distend under the settled blood, so that the vessel
            texture's blotches merge (second stage of hypostasis: patchy livor becomes
            confluent within hours; Madea 2016); default 3 h, range [60 s, 30 days].
        q10: van 't Hoff factor of the oxygen consumption and the red-cell chemistry [1];
            default 2.5 (mammalian tissue 2-3; Schmidt-Nielsen 1997). Range [1, 5].
        reoxygenation_rate: physical model: rate [1/s] at which oxygen diffusing in from the
            air re-oxygenates the blood of the skin nodes (boundary nodes only); default
            0.25/h. Against the tissue's consumption it matters only where the cold has
            nearly stopped respiration: refrigerated bodies show bright-red livores whose
            oxyhaemoglobin share rises over hours (Bohnert et al. 2008, *Int J Legal Med*
            122:91-96). Range [0, 1e-2] 1/s.
        reoxygenation_tension: physical model: oxygen tension [mmHg] that the air sustains in
            the skin nodes without consumption, at 37 degC; default 8 mmHg (the nodes
            average about a centimetre of tissue of which only the upper dermis exchanges
            with the air). At a tissue temperature T the dissociation curve shifts left
            (Severinghaus 1979: the tension acts as p 10^(0.024 (37 - T)) at 37 degC), so the
            same tension saturates cold blood far more. Range [0, 160] mmHg.
        ambient_temperature: ambient temperature [degC]; default 20, range (0, 40] (the model
            has no freezing).
        body_temperature: body temperature at death [degC]; default 37.2 (Henssge 1988),
            range [30, 42].
        body_mass: mass of the body for Henssge's cooling constant [kg]; 0 (default) takes
            the simulated body part's own mass (its volume x 1060 kg/m^3), range 0 or
            [0.1, 300].
        transport_rate: f17 model: lambda_h, share of a node's capacity that may leave it per
            time [1/s]; Table 5.1 [1e-6, 0.99] per min, F17's value 0.08 per min.
        oxygen_decline_rate: f17 model: lambda_o, decline of the oxygen tension rho
            [mmHg/s]; Table 5.1 [1e-10, 1e-3] with value 1e-6, read per millisecond (F17's
            "per minute" would leave the blood oxygenated for years): [1e-7, 1] mmHg/s,
            default 1e-3 mmHg/s.
        initial_oxygen_tension: f17 model: rho(0) [mmHg]; default 40, range (0, 200].
        fixation_onset: f17 model: time when the vessels start to leak [s]; default 6 h,
            range [0, 7 days].
        fixation_rate: f17 model: lambda_f, share of a node's capacity fixed per time once
            fixation has begun [1/s]; default 1/(4 h), range [1e-6, 0.99] per min.
        vessel_texture: use the body's small-vessel texture (F17 5.4.2) for the capacity of
            the boundary nodes and the texel saturation; default True.
        vessel_feature_size: size of the largest vessel blotches [m]; default 0.02 m (F17
            Fig. 27), range (0, 10].
        vessel_floor: texture value of the least vascular spots [1]; default 0.5, [0, 1).
        vessel_seed: seed of the texture's noise; default 0.
    """

    model: str = "physical"
    total_blood: float = 5000.0
    time_step: float = MINUTE / 3.0
    haematocrit: float = 0.45
    sedimentation_velocity: float = 5e-5
    capillary_velocity: float = 6e-7
    dermis_thickness: float = 1.5e-3
    initial_oxygen_saturation: float = 0.70
    oxygen_consumption_rate: float = 1.0 / HOUR
    glucose_depletion_time: float = 1.8 * HOUR
    glucose_depletion_spread: float = 0.4 * HOUR
    haemolysis_rate: float = 3.0 / HOUR
    capillary_distension_time: float = 3.0 * HOUR
    q10: float = 2.5
    reoxygenation_rate: float = 0.25 / HOUR
    reoxygenation_tension: float = 8.0
    ambient_temperature: float = 20.0
    body_temperature: float = 37.2
    body_mass: float = 0.0
    transport_rate: float = 0.08 / MINUTE
    oxygen_decline_rate: float = 1e-3
    initial_oxygen_tension: float = 40.0
    fixation_onset: float = 6.0 * HOUR
    fixation_rate: float = 1.0 / (4.0 * HOUR)
    vessel_texture: bool = True
    vessel_feature_size: float = 0.02
    vessel_floor: float = 0.5
    vessel_seed: int = 0

    # (low, high, unit, low inclusive); ranges from F17 Table 5.1 where it has them.
    RANGES: ClassVar[dict] = {
        "total_blood": (1e3, 1e8, "ml", True),
        "time_step": (1e-4 * MINUTE, 1.0 * MINUTE, "s", True),
        "haematocrit": (0.0, 1.0, "1", False),
        "sedimentation_velocity": (1e-9, 1e-3, "m/s", True),
        "capillary_velocity": (1e-9, 1e-3, "m/s", True),
        "dermis_thickness": (1e-4, 5e-3, "m", True),
        "initial_oxygen_saturation": (0.0, 1.0, "1", True),
        "oxygen_consumption_rate": (1e-8, 1e-2, "1/s", True),
        "glucose_depletion_time": (60.0, 7 * 24 * HOUR, "s", True),
        "glucose_depletion_spread": (60.0, 7 * 24 * HOUR, "s", True),
        "haemolysis_rate": (1e-8, 1e-2, "1/s", True),
        "capillary_distension_time": (60.0, 30 * 24 * HOUR, "s", True),
        "q10": (1.0, 5.0, "1", True),
        "reoxygenation_rate": (0.0, 1e-2, "1/s", True),
        "reoxygenation_tension": (0.0, 160.0, "mmHg", True),
        "ambient_temperature": (0.0, 40.0, "degC", False),
        "body_temperature": (30.0, 42.0, "degC", True),
        "body_mass": (0.0, 300.0, "kg", True),
        "transport_rate": (1e-6 / MINUTE, 0.99 / MINUTE, "1/s", True),
        "oxygen_decline_rate": (1e-10 * 1e3, 1e-3 * 1e3, "mmHg/s", True),
        "initial_oxygen_tension": (0.0, 200.0, "mmHg", False),
        "fixation_onset": (0.0, 7 * 24 * HOUR, "s", True),
        "fixation_rate": (1e-6 / MINUTE, 0.99 / MINUTE, "1/s", True),
        "vessel_feature_size": (0.0, 10.0, "m", False),
        "vessel_floor": (0.0, 1.0, "1", True),
    }

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"model = {self.model!r} is not one of {', '.join(MODELS)}")
        if not isinstance(self.vessel_texture, bool):
            raise ValueError(f"vessel_texture = {self.vessel_texture!r} must be true or false")
        validate_ranges(self)
        if 0.0 < self.body_mass < 0.1:
            raise ValueError(
                f"body_mass = {self.body_mass} kg: use 0 (the body part's own mass) or a "
                "mass in [0.1, 300] kg"
            )
        if self.vessel_floor >= 1.0:
            raise ValueError(f"vessel_floor = {self.vessel_floor} must be below 1")
        if self.model == "physical" and not self.ambient_temperature < self.body_temperature:
            raise ValueError(
                f"ambient_temperature = {self.ambient_temperature} degC is not below "
                f"body_temperature = {self.body_temperature} degC: the cooling curve would "
                "heat the body"
            )

    def vessel(self) -> VesselTexture | None:
        """The small-vessel texture these parameters ask for, or None."""
        if not self.vessel_texture:
            return None
        return VesselTexture(
            feature_size=self.vessel_feature_size, floor=self.vessel_floor, seed=self.vessel_seed
        )


class VesselTexture:
    """Procedural small-vessel texture m in [floor, 1] (F17 5.4.2): solid Perlin fBm noise.

    F17 paints 2-D Perlin noise scaled to the object's world-space size; evaluating 3-D noise at
    world positions gives the same world-space scale without seams. ``m`` scales the available
    capacity of boundary nodes and the saturation of each texel (5.15).

    Args:
        feature_size: size of the largest blotches [m].
        floor: value of the darkest (least vascular) spots [1], in [0, 1).
        octaves: number of noise octaves (each halves the size).
        seed: permutation seed.
    """

    _GRADIENTS = np.array(
        [
            [1, 1, 0],
            [-1, 1, 0],
            [1, -1, 0],
            [-1, -1, 0],
            [1, 0, 1],
            [-1, 0, 1],
            [1, 0, -1],
            [-1, 0, -1],
            [0, 1, 1],
            [0, -1, 1],
            [0, 1, -1],
            [0, -1, -1],
        ],
        dtype=np.float64,
    )

    def __init__(
        self, feature_size: float = 0.02, floor: float = 0.5, octaves: int = 3, seed: int = 0
    ):
        check_range("feature_size", feature_size, 0.0, 10.0, "m", low_inclusive=False)
        check_range("floor", floor, 0.0, 1.0, "1")
        if floor == 1.0 or int(octaves) != octaves or not 1 <= octaves <= 8:
            raise ValueError(
                f"floor must be < 1 (got {floor}) and octaves an integer in [1, 8] (got {octaves})"
            )
        self.feature_size, self.floor, self.octaves = feature_size, floor, int(octaves)
        perm = np.random.default_rng(seed).permutation(256)
        self._perm = np.concatenate([perm, perm])

    def _perlin(self, p: np.ndarray) -> np.ndarray:
        """Improved Perlin noise (Perlin 2002) at (k, 3) points, roughly in [-1, 1]."""
        cell = np.floor(p)
        frac = p - cell
        cell = cell.astype(np.int64) & 255
        fade = frac**3 * (frac * (frac * 6.0 - 15.0) + 10.0)
        perm, total = self._perm, np.zeros(len(p))
        for corner in np.ndindex(2, 2, 2):
            c = np.asarray(corner)
            idx = perm[perm[perm[cell[:, 0] + c[0]] + cell[:, 1] + c[1]] + cell[:, 2] + c[2]]
            grad = self._GRADIENTS[idx % 12]
            weight = np.prod(np.where(c, fade, 1.0 - fade), axis=1)
            total += weight * np.einsum("ij,ij->i", grad, frac - c)
        return total

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(k,) texture value in [floor, 1] at (k, 3) world points [m]."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3) / self.feature_size
        value, amplitude = np.zeros(len(p)), 1.0
        for octave in range(self.octaves):
            value += amplitude * self._perlin(p * 2.0**octave + 17.31 * octave)
            amplitude *= 0.5
        unit = np.clip(0.5 + value / (2.0 - 2.0 ** (1 - self.octaves)), 0.0, 1.0)
        return self.floor + (1.0 - self.floor) * unit
