"""Post-mortem body cooling and the temperature-weighted clocks of the livor chemistry.

Body temperature follows Henssge's two-exponential cooling law (Marshall & Hoare 1962; Henssge
1988, *Forensic Sci. Int.* 38:209-236), the standard model of forensic time-since-death
estimation, with the body mass ``m`` [kg] and a constant ambient temperature ``T_a`` [degC]:

    Q(t) = (T(t) - T_a) / (T_0 - T_a) = A exp(B t) - (A - 1) exp(A/(A-1) B t),
    B = -1.2815 m^-0.625 + 0.0284 [1/h],

with A = 1.25 for T_a <= 23.2 degC and A = 1.11 above (so A/(A-1) = 5 or about 10).

Every livor process that the tissue's chemistry drives (oxygen consumption, red-cell ATP
depletion, haemolysis) runs on a temperature-weighted clock, the *37 degC-equivalent time*

    tau(t) = integral_0^t Q10^((T(s) - 37 degC) / 10 K) ds,

so a rate k at 37 degC acts as ``exp(-k tau)``. Q10 is the usual van 't Hoff factor of
biological rates (2-3 for mammalian tissue metabolism; Schmidt-Nielsen 1997, *Animal
Physiology*, ch. 6). Both curves depend on time alone, so the solver's state stays the blood
fields and a resumed run sees the same clocks.
"""

from __future__ import annotations

import numpy as np

from decaysim.core.units import HOUR, MINUTE

REFERENCE_TEMPERATURE = 37.0
"""Temperature at which the livor rates are given [degC]."""

GRID = MINUTE
"""Spacing of the tabulated equivalent-time clock [s] (trapezoid rule on this grid)."""


def henssge_b(mass: float) -> float:
    """Henssge's cooling constant B [1/s] for a body of ``mass`` [kg] (Henssge 1988, eq. 2)."""
    return (-1.2815 * mass**-0.625 + 0.0284) / HOUR


class CoolingBody:
    """Body temperature after death and the 37 degC-equivalent time of a constant climate.

    Args:
        ambient: ambient temperature T_a [degC].
        at_death: body temperature at death T_0 [degC] (Henssge: 37.2).
        mass: body mass m [kg] (Henssge's formula is fitted on 3-120 kg bodies).
        q10: van 't Hoff factor of the livor chemistry [1].
    """

    def __init__(self, *, ambient: float, at_death: float, mass: float, q10: float):
        if not ambient < at_death:
            raise ValueError(
                f"ambient_temperature = {ambient} degC is not below body_temperature = "
                f"{at_death} degC: Henssge's law describes a cooling body, not a warming one"
            )
        self.ambient, self.at_death, self.mass, self.q10 = ambient, at_death, mass, q10
        self.amplitude = 1.25 if ambient <= 23.2 else 1.11
        self.b = henssge_b(mass)
        self._table = np.zeros(1)

    def temperature(self, t) -> np.ndarray:
        """Body temperature [degC] at times ``t`` [s] after death, any shape."""
        t = np.asarray(t, dtype=np.float64)
        a = self.amplitude
        q = a * np.exp(self.b * t) - (a - 1.0) * np.exp(a / (a - 1.0) * self.b * t)
        return self.ambient + q * (self.at_death - self.ambient)

    def rate_factor(self, t) -> np.ndarray:
        """Q10^((T(t) - 37)/10): speed of the livor chemistry relative to 37 degC [1]."""
        return self.q10 ** ((self.temperature(t) - REFERENCE_TEMPERATURE) / 10.0)

    def equivalent_time(self, t: float) -> float:
        """37 degC-equivalent time tau(t) [s] (trapezoid rule on a fixed 1-minute grid, so
        the value at a time never depends on how far the table was extended before)."""
        if t < 0:
            raise ValueError(f"time {t} s is before death")
        k = int(t // GRID) + 1
        if len(self._table) <= k:
            grid = np.arange(k + 1 + int(HOUR // GRID)) * GRID
            factor = self.rate_factor(grid)
            self._table = np.concatenate([[0.0], np.cumsum(0.5 * (factor[1:] + factor[:-1]))])
            self._table *= GRID
        k = int(t // GRID)
        start = self._table[k]
        rest = t - k * GRID
        if rest == 0.0:
            return float(start)
        f0, f1 = self.rate_factor(np.array([k * GRID, t]))
        return float(start + 0.5 * (f0 + f1) * rest)
