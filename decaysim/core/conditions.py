"""External conditions: the one source of control that the timeline hands to every solver.

A :class:`Conditions` says how the body lies and what presses on it at one time: the body's
rotation into the world, gravity, pressing objects (fingertips, support planes) and a per-texel
pressure mask (belts, fabric folds). Scenario events change conditions (see
:func:`decaysim.pipeline.timeline.conditions_at`); solvers receive them through
``set_conditions`` and never keep a gravity or a pressure configuration of their own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from decaysim.core.config import check_range
from decaysim.core.units import unit, unit_rows

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)
"""Gravity in the world frame (+z up) [m/s^2], shape (3,): the scenario default."""


def rotation_matrix(axis, angle_deg: float) -> np.ndarray:
    """Rotation by ``angle_deg`` [deg] about ``axis`` (right-handed, Rodrigues) [1], shape (3, 3).

    ValueError for a zero or non-finite axis (it has no direction to turn about).
    """
    axis = unit(axis)
    a = np.radians(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


# --------------------------------------------------------------------------- pressing objects


@dataclass(frozen=True)
class PressureObject:
    """Something pressing on the body (F17 5.3.4): lowers the available capacity near it.

    The available capacity of a node is scaled by ``clip(d / falloff, 0, 1)`` with ``d`` its
    distance from the object (0 inside it), and boundary nodes within ``contact`` of it are
    set to zero (F17: "the available capacity of every affected boundary node is set to 0, that of
    non-boundary nodes is linearly reduced according to their distance"). Pressed-out haemoglobin
    moves along :meth:`push_direction` (F17 5.10).

    Attributes:
        falloff: distance over which the capacity recovers [m].
        contact: boundary nodes closer than this are in contact [m].
        frame: ``"body"`` (moves with the body) or ``"world"`` (fixed in the scene).
    """

    falloff: float = 0.01
    contact: float = 0.0
    frame: ClassVar[str] = "body"

    def __post_init__(self):
        check_range("falloff", self.falloff, 0.0, 10.0, "m", low_inclusive=False)
        check_range("contact", self.contact, 0.0, 10.0, "m")

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance [m], shape (k,), of ``points`` (k, 3) (in :attr:`frame`); <= 0 inside."""
        raise NotImplementedError

    def push_direction(self, points: np.ndarray) -> np.ndarray:
        """Unit direction (in :attr:`frame`) in which blood is pressed out [1], shape (k, 3)."""
        raise NotImplementedError

    def capacity_factor(self, points: np.ndarray, is_boundary: np.ndarray) -> np.ndarray:
        """Factor in [0, 1] on the available capacity of the nodes at ``points`` [1], shape (k,)."""
        d = self.distance(points)
        factor = np.clip(d / self.falloff, 0.0, 1.0)
        factor[is_boundary & (d <= self.contact)] = 0.0
        return factor


@dataclass(frozen=True)
class PressureSphere(PressureObject):
    """A sphere pressing into the body, e.g. a fingertip (body frame).

    Attributes:
        centre: sphere centre [m], shape (3,).
        radius: sphere radius [m].
        direction: direction blood is pressed [1], shape (3,), or None for radially away from
            the centre.
    """

    centre: tuple = (0.0, 0.0, 0.0)
    radius: float = 0.01
    direction: tuple | None = None

    @classmethod
    def finger(
        cls,
        tip,
        direction,
        *,
        depth: float = 0.005,
        radius: float = 0.008,
        falloff: float = 0.01,
        contact: float = 0.0,
    ) -> PressureSphere:
        """A fingertip touching the skin at ``tip`` [m], pressed ``depth`` [m] along
        ``direction``."""
        d = unit(direction)
        centre = np.asarray(tip, dtype=np.float64) + (depth - radius) * d
        return cls(falloff, contact, tuple(centre), radius, tuple(d))

    def distance(self, points):
        return np.linalg.norm(points - np.asarray(self.centre), axis=1) - self.radius

    def push_direction(self, points):
        if self.direction is not None:
            return np.broadcast_to(unit(self.direction), points.shape)
        return unit_rows(points - np.asarray(self.centre))


@dataclass(frozen=True)
class SupportPlane(PressureObject):
    """The ground or a table the body lies on (world frame; pressure pushes along the normal).

    Attributes:
        normal: plane normal pointing to the body side [1], shape (3,).
        offset: plane height along the normal [m], or None for the lowest body node (resting on it).
    """

    normal: tuple = (0.0, 0.0, 1.0)
    offset: float | None = None
    frame: ClassVar[str] = "world"

    def distance(self, points):
        height = points @ unit(self.normal)
        return height - (height.min() if self.offset is None else self.offset)

    def push_direction(self, points):
        return np.broadcast_to(unit(self.normal), points.shape)


# --------------------------------------------------------------------------- conditions


@dataclass(frozen=True, eq=False)
class Conditions:
    """How the body lies and what acts on it at one time.

    Attributes:
        rotation: body-to-world rotation [1], shape (3, 3).
        gravity_world: gravitational acceleration in the world frame [m/s^2], shape (3,).
        pressures: objects pressing on the body now (:class:`PressureSphere` in the body frame,
            :class:`SupportPlane` in the world frame).
        pressure_mask: per-texel skin pressure [1] in [0, 1], shape (R, R), 1 = fully pressed
            (belts, fabric folds; F17 7.2.1), or None.
    """

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    gravity_world: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_GRAVITY))
    pressures: tuple = ()
    pressure_mask: np.ndarray | None = None

    def __post_init__(self):
        R = np.asarray(self.rotation, dtype=np.float64)
        if (
            R.shape != (3, 3)
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-9)
            or np.linalg.det(R) < 0
        ):
            raise ValueError(f"rotation must be a proper (3, 3) rotation matrix, got {R.tolist()}")
        g = np.asarray(self.gravity_world, dtype=np.float64)
        if g.shape != (3,) or not np.isfinite(g).all():
            raise ValueError(f"gravity_world must be 3 finite numbers [m/s^2], got {g.tolist()}")
        mask = self.pressure_mask
        if mask is not None:
            mask = np.asarray(mask, dtype=np.float64)
            if (
                mask.ndim != 2
                or mask.shape[0] != mask.shape[1]
                or not np.isfinite(mask).all()
                or mask.min() < 0
                or mask.max() > 1
            ):
                raise ValueError(
                    f"pressure mask must be a square (R, R) image in [0, 1], got "
                    f"shape {mask.shape}, range [{np.nanmin(mask)}, {np.nanmax(mask)}]"
                )
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "gravity_world", g)
        object.__setattr__(self, "pressures", tuple(self.pressures))
        object.__setattr__(self, "pressure_mask", mask)

    @property
    def gravity_direction_world(self) -> np.ndarray:
        """Unit gravity direction in the world frame [1], shape (3,) (zero gravity: ValueError)."""
        return unit(self.gravity_world)

    @property
    def gravity_body(self) -> np.ndarray:
        """Gravity in the body (rest) frame [m/s^2], shape (3,)."""
        return self.rotation.T @ self.gravity_world
