"""Procedural prop: a hydrant-like metal object with a deliberately non-uniform UV atlas.

The prop stands on z = 0; lengths in metres.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from decaysim.assets.parts import Bone
from decaysim.geometry.sdf import (
    Sdf,
    bumps,
    displaced,
    ellipsoid,
    round_cylinder,
    smooth_union,
    sphere,
)


def prop_parts(seed: int) -> tuple[Sdf, list[Bone], Callable | None]:
    """Hydrant: flange with bolts, body with ring, dome cap with nut, three nozzles; no bones.

    Returns the skin SDF, no bones and the texel-density multiplier of face centroids.
    """
    rng = np.random.default_rng(seed)
    body_r, body_h = 0.085, 0.52
    parts = [
        round_cylinder([0, 0, 0], [0, 0, 1], 0.125, 0.030, 0.006),  # base flange
        round_cylinder([0, 0, 0.02], [0, 0, 1], body_r, body_h, 0.010),  # body
        ellipsoid([0, 0, 0.54], [0.092, 0.092, 0.075]),  # dome cap
        round_cylinder([0, 0, 0.60], [0, 0, 1], 0.022, 0.035, 0.004),  # top nut
        round_cylinder([0, 0, 0.30], [0, 0, 1], 0.095, 0.025, 0.006),
    ]  # body ring
    for ang, r, length in ((0.0, 0.034, 0.055), (np.pi, 0.034, 0.055), (np.pi / 2, 0.050, 0.050)):
        axis = np.array([np.cos(ang), np.sin(ang), 0.0])
        parts.append(round_cylinder([0, 0, 0.42] + 0.05 * axis, axis, r, length + 0.03, 0.005))
        parts.append(
            round_cylinder(
                [0, 0, 0.42] + (0.05 + length + 0.02) * axis, axis, r + 0.008, 0.022, 0.005
            )
        )
    bolt_phase = rng.uniform(0, np.pi / 4)
    for k in range(8):
        a = bolt_phase + k * np.pi / 4
        parts.append(sphere([0.105 * np.cos(a), 0.105 * np.sin(a), 0.030], 0.008))
    skin = displaced(smooth_union(parts, 0.006), bumps(seed, 0.0002, 0.05))

    def density(c):
        radial = np.hypot(c[:, 0], c[:, 1])
        nozzle = (radial > body_r + 0.012) & (c[:, 2] > 0.36) & (c[:, 2] < 0.48)
        return np.select([c[:, 2] < 0.045, nozzle, c[:, 2] > 0.53], [0.4, 2.0, 1.4], 1.0)

    return skin, [], density
