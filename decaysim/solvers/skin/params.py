"""Skin PBD parameters (F17 6.6, Tables 6.2-6.3) and their moisture laws (corrected 6.134,
log-linear stiffening)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from decaysim.core.config import check_range, validate_ranges


@dataclass(frozen=True)
class SkinParams:
    """Skin PBD parameters (F17 6.6, Tables 6.2-6.3), validated on creation.

    Attributes:
        iterations: constraint projection iterations per PBD step (Alg. 3 line 16).
        substeps: PBD steps per :meth:`SkinSolver.step`.
        time_step: pseudo time step ``dt`` of one PBD step [s].
        areal_density: skin mass per area [kg/m^2] (vertex mass: a third of the adjacent
            triangles' mass, F17 6.6.1); ~1.1 for 1 mm of skin.
        stretch_compliance_wet, stretch_compliance_dry: XPBD compliance of an edge's length
            constraint at moisture 1 and 0 [m/N] (inverse membrane stiffness ``E t``).
        bend_compliance_wet, bend_compliance_dry: XPBD compliance of a dihedral-angle constraint
            at moisture 1 and 0 [1/(N m)] (rad^2/J).
        thickness: h, how far a skin vertex may sink into the volume boundary [m]; F17 uses
            the epidermis thickness, 0.1 mm.
        tracking_stiffness: k_t, tracking stiffness of moist skin [1] (6.132-6.134).
        max_radius: r_max, largest distance the skin may lift off its tracking point before it
            is pulled back [m] (6.132).
        pull_strength: kappa, pull acceleration per metre beyond the radius [1/s^2] (6.133);
            keep kappa time_step^2 below ~1 (explicit) and kappa r_max well above gravity.
        damping: k_damping of Mueller et al. (2007), F17 Alg. 4 [1]: 0 none, 1 rigid motion only.
        slip_start: tau_d, moisture below which the tracking stiffness falls [1] (6.134).
        slip_end: tau_n, moisture below which it is zero (the skin slips) [1] (6.134).
        self_distance: skin self-collision: vertices closer than this that are farther apart
            at rest are pushed apart [m]; 0 switches self-collision off.
        relaxation: Jacobi over-relaxation factor omega [1] (see the module notes).
    """

    iterations: int = 10
    substeps: int = 1
    time_step: float = 0.002
    areal_density: float = 1.1
    stretch_compliance_wet: float = 1e-3
    stretch_compliance_dry: float = 1e-5
    bend_compliance_wet: float = 1e3
    bend_compliance_dry: float = 1e1
    thickness: float = 1e-4
    tracking_stiffness: float = 1.0
    max_radius: float = 1e-3
    pull_strength: float = 1e5
    damping: float = 0.1
    slip_start: float = 0.04
    slip_end: float = 0.02
    self_distance: float = 0.0
    relaxation: float = 1.5

    RANGES: ClassVar[dict] = {
        "iterations": (1, 1000, "iterations", True),
        "substeps": (1, 1000, "steps", True),
        "time_step": (0.0, 10.0, "s", False),
        "areal_density": (0.0, 100.0, "kg/m^2", False),
        "stretch_compliance_wet": (0.0, 1.0, "m/N", True),
        "stretch_compliance_dry": (0.0, 1.0, "m/N", True),
        "bend_compliance_wet": (0.0, 1e8, "1/(N m)", True),
        "bend_compliance_dry": (0.0, 1e8, "1/(N m)", True),
        "thickness": (0.0, 0.01, "m", True),
        "tracking_stiffness": (0.0, 1.0, "1", True),
        "max_radius": (0.0, 0.1, "m", True),
        "pull_strength": (0.0, 1e6, "1/s^2", True),
        "damping": (0.0, 1.0, "1", True),
        "slip_start": (0.0, 1.0, "1", True),
        "slip_end": (0.0, 1.0, "1", True),
        "self_distance": (0.0, 0.01, "m", True),
        "relaxation": (0.0, 2.0, "1", False),
    }

    def __post_init__(self):
        validate_ranges(self)
        for f in fields(self):
            if f.type in ("int", int) and int(getattr(self, f.name)) != getattr(self, f.name):
                raise ValueError(f"{f.name} = {getattr(self, f.name)!r} must be an integer")
        check_range("slip_end", self.slip_end, 0.0, self.slip_start, "1 (at most slip_start)")

    def tracking_stiffness_at(self, moisture: np.ndarray) -> np.ndarray:
        """k_j [1] at skin moisture ``moisture`` [1]: corrected 6.134 (DESIGN 3.2)."""
        m = np.asarray(moisture, dtype=np.float64)
        span = self.slip_start - self.slip_end
        ramp = (m - self.slip_end) / span if span > 0 else (m >= self.slip_start).astype(np.float64)
        return self.tracking_stiffness * np.clip(ramp, 0.0, 1.0)

    @staticmethod
    def compliance_at(moisture: np.ndarray, wet: float, dry: float) -> np.ndarray:
        """Compliance [units of ``wet``] at moisture [1]: log-linear from ``dry`` (moisture 0)
        to ``wet`` (moisture 1)."""
        m = np.clip(np.asarray(moisture, dtype=np.float64), 0.0, 1.0)
        if wet <= 0.0 or dry <= 0.0:  # a rigid end: interpolate linearly instead
            return dry + (wet - dry) * m
        return dry * (wet / dry) ** m
