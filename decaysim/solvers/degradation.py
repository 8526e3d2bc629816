"""Haemoglobin degradation: methaemoglobin and sulfhaemoglobin formation after death.

F17 6.7 (eq. 6.135) drives the mummified skin colour by an ad hoc "degradation" d = (o + m)/2 and
notes that it is "not physically or chemically correct". Here degradation is chemistry that the
spectral skin model can render (DESIGN 4): haemoglobin autoxidises to methaemoglobin (Fe3+,
brown), as in ageing bloodstains (Bremmer et al. 2011, Forensic Sci. Int. 206; first-order
conversion over days), faster as the tissue dries; and, in moist tissue, bacterial hydrogen
sulfide turns it into sulfhaemoglobin (green-purple discolouration of putrefaction; Zijlstra
et al. 1991 spectra). With ``H = 1 - M - S`` the remaining intact haemoglobin,

    dM/dt = k_M(phi) H,   dS/dt = k_S(phi) H,
    k_M = k_met (1 + a_dry (1 - phi/phi_0)),   k_S = k_sulf phi/phi_0,

integrated exactly over a step with the moisture of its start, so 0 <= M, S and M + S <= 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from decaysim.core.config import check_range, validate_ranges
from decaysim.core.units import DAY
from decaysim.solvers.base import Solver


@dataclass(frozen=True)
class DegradationParams:
    """Rates of haemoglobin degradation.

    Attributes:
        methaemoglobin_rate: k_met, autoxidation rate of haemoglobin in wet tissue [1/s]
            (default 0.1/day: half-life about a week, bloodstain ageing).
        drying_acceleration: a_dry, relative increase of k_M in fully dried tissue [1].
        sulfhaemoglobin_rate: k_sulf, sulfhaemoglobin formation in fully moist tissue [1/s]
            (default 0.01/day; 0 for a body kept from putrefaction).
        initial_moisture: phi_0, moisture of fresh tissue [1] (as in the moisture solver).
    """

    methaemoglobin_rate: float = 0.1 / DAY
    drying_acceleration: float = 2.0
    sulfhaemoglobin_rate: float = 0.01 / DAY
    initial_moisture: float = 1.0

    RANGES: ClassVar[dict] = {
        "methaemoglobin_rate": (0.0, 10.0 / DAY, "1/s", True),
        "drying_acceleration": (0.0, 100.0, "1", True),
        "sulfhaemoglobin_rate": (0.0, 10.0 / DAY, "1/s", True),
        "initial_moisture": (0.0, 1.0, "1", False),
    }

    def __post_init__(self):
        validate_ranges(self)


class DegradationSolver(Solver):
    """Methaemoglobin and sulfhaemoglobin fractions of the blood per node (see module docstring).

    Reads ``state.node_moisture`` [1] (treated as phi_0 when absent); reads and writes
    ``state.node_methaemoglobin_fraction`` and ``state.node_sulfhaemoglobin_fraction`` (n,)
    [1, fractions of the haemoglobin]; bone nodes carry none.
    """

    reads = ("node_moisture", "node_methaemoglobin_fraction", "node_sulfhaemoglobin_fraction")
    writes = ("node_methaemoglobin_fraction", "node_sulfhaemoglobin_fraction")
    dt_range = (0.0, 365 * DAY, "s", False)

    def __init__(self, body, *, params: DegradationParams | None = None):
        self.body = body
        self.params = params if params is not None else DegradationParams()
        self.flesh = ~body.node_is_bone

    def initialise(self, state) -> None:
        """No degradation at death, unless an earlier phase already started it."""
        zeros = np.zeros(self.body.n_nodes)
        if state.node_methaemoglobin_fraction is None:
            state.node_methaemoglobin_fraction = zeros.copy()
        if state.node_sulfhaemoglobin_fraction is None:
            state.node_sulfhaemoglobin_fraction = zeros.copy()

    def rates(self, moisture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k_M, k_S) [1/s] per node at moisture ``moisture`` [1]."""
        p = self.params
        wet = np.clip(moisture / p.initial_moisture, 0.0, 1.0)
        k_m = p.methaemoglobin_rate * (1.0 + p.drying_acceleration * (1.0 - wet))
        return k_m * self.flesh, p.sulfhaemoglobin_rate * wet * self.flesh

    def step(self, state, dt: float) -> None:
        """Advance the fractions by ``dt`` [s] (exact for the step's rates)."""
        check_range("dt", dt, *self.dt_range)
        self.require(state, "node_methaemoglobin_fraction", "node_sulfhaemoglobin_fraction")
        moisture = (
            state.node_moisture
            if state.node_moisture is not None
            else np.full(self.body.n_nodes, self.params.initial_moisture)
        )
        k_m, k_s = self.rates(moisture)
        m, s = state.node_methaemoglobin_fraction, state.node_sulfhaemoglobin_fraction
        intact = 1.0 - m - s
        total = k_m + k_s
        converted = intact * -np.expm1(-total * dt)
        share = np.divide(k_m, total, out=np.zeros_like(total), where=total > 0)
        state.node_methaemoglobin_fraction = m + share * converted
        state.node_sulfhaemoglobin_fraction = s + (1.0 - share) * converted
