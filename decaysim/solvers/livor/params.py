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


@dataclass(frozen=True)
class LivorParams:
    """Blood dynamics parameters (F17 Table 5.1, converted to seconds; validated on creation).

    The Table 5.1 ranges are the validation ranges; out-of-range values raise ValueError naming
    the parameter, the value and the range. With the defaults full fixation and deoxygenation
    take about 11 h, i.e. about 2000 steps of 1/3 min, as in F17 5.5.

    Attributes:
        total_blood: b, total blood in the body part [ml]; Table 5.1 [1e3, 1e8], 5000.
        time_step: default step for benchmarks and validation (F17's reference step) [s];
            Table 5.1 [1e-4, 1] min, 1/3 min.
        transport_rate: lambda_h, share of a node's capacity that may leave it per time
            [1/s]; Table 5.1 [1e-6, 0.99] per min (F17 prints "m/min"; it is a rate). F17 uses
            0.08 per min, which makes livor visible (dE00 > 3 on the dependent skin) 2 min after
            death on the ``test`` arm; the default 0.0025 per min is calibrated to the forensic
            onset (visible after 20 min - 2 h, shifting until about 6 h; Madea 2016), see
            ``validation/livor_forensic.toml``. Pooling is per edge hop, so it also depends on
            the tet spacing.
        oxygen_decline_rate: lambda_o, decline of the oxygen tension rho [mmHg/s]; Table 5.1
            [1e-10, 1e-3] with value 1e-6. F17 prints the unit mmHg/min, but then rho would fall
            by 7e-4 mmHg in the 11 h in which F17 reports complete deoxygenation; read per
            millisecond it falls by the 40 mmHg of venous blood in 11 h. The range is therefore
            taken per millisecond: [1e-7, 1] mmHg/s, default 1e-3 mmHg/s.
        initial_oxygen_tension: rho(0) [mmHg]; default 40 (mixed venous blood), range (0, 200].
        haematocrit: share of blood that is haemoglobin at death, h(0) = haematocrit c (F17 5.2)
            [1]; default 0.45, range (0, 1].
        fixation_onset: time after death when the vessels start to leak [s]; default 6 h
            (livor shifts completely until about 6 h and is fixed after 8-12 h), range
            [0, 7 days].
        fixation_rate: lambda_f, share of a node's capacity fixed per time once fixation has
            begun [1/s]; F17 5.13 reuses lambda_h, which fixes a full node in 12 min. Default
            1/(4 h): 99 % of the haemoglobin is fixed 11 h after death (2000 steps), all of it
            by about 12 h; range [1e-6, 0.99] per min like lambda_h.
    """

    total_blood: float = 5000.0
    time_step: float = MINUTE / 3.0
    transport_rate: float = 0.0025 / MINUTE
    oxygen_decline_rate: float = 1e-3
    initial_oxygen_tension: float = 40.0
    haematocrit: float = 0.45
    fixation_onset: float = 6.0 * HOUR
    fixation_rate: float = 1.0 / (4.0 * HOUR)

    # (low, high, unit, low inclusive); ranges from F17 Table 5.1 where it has them.
    RANGES: ClassVar[dict] = {
        "total_blood": (1e3, 1e8, "ml", True),
        "time_step": (1e-4 * MINUTE, 1.0 * MINUTE, "s", True),
        "transport_rate": (1e-6 / MINUTE, 0.99 / MINUTE, "1/s", True),
        "oxygen_decline_rate": (1e-10 * 1e3, 1e-3 * 1e3, "mmHg/s", True),
        "initial_oxygen_tension": (0.0, 200.0, "mmHg", False),
        "haematocrit": (0.0, 1.0, "1", False),
        "fixation_onset": (0.0, 7 * 24 * HOUR, "s", True),
        "fixation_rate": (1e-6 / MINUTE, 0.99 / MINUTE, "1/s", True),
    }

    def __post_init__(self):
        validate_ranges(self)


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
