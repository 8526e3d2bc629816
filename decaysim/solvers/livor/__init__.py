"""Livor mortis (F17 5.3): blood pooling along the tet edges, deoxygenation, pressure blanching
and fixation. :mod:`.params` holds the parameters, the Kelman curve and the vessel texture,
:mod:`.transfer` the sparse transfer kernel, :mod:`.solver` the solver."""

from decaysim.solvers.livor.params import LivorParams, VesselTexture, kelman_saturation
from decaysim.solvers.livor.solver import LivorSolver

__all__ = ["LivorParams", "LivorSolver", "VesselTexture", "kelman_saturation"]
