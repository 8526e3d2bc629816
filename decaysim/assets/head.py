"""Procedural head: neck stump, nose, lips, brows and ears over a skull and a mandible.

The head looks along +y with z up; lengths in metres.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from decaysim.assets.parts import Bone
from decaysim.geometry.sdf import (
    Sdf,
    bumps,
    capsule,
    displaced,
    ellipsoid,
    euler_rotation,
    round_box,
    round_cone,
    smooth_intersect,
    smooth_subtract,
    smooth_union,
    sphere,
)


def head_parts(seed: int) -> tuple[Sdf, list[Bone], Callable | None]:
    """Head with neck stump, nose, lips, brows, ears; skull (cranium) and mandible bones.

    Returns the skin SDF, the bones and the texel-density multiplier of face centroids.
    """
    rng = np.random.default_rng(seed)
    j = 1.0 + 0.03 * rng.standard_normal(3)  # small proportion changes
    cranium = ellipsoid([0.0, -0.008, 0.035], [0.074 * j[0], 0.094, 0.088 * j[1]])
    face = ellipsoid([0.0, 0.030, -0.030], [0.060 * j[0], 0.062, 0.066 * j[2]])
    jaw = round_cone([0.0, 0.060, -0.075], [0.0, 0.010, -0.040], 0.020, 0.045)
    neck = round_cone([0.0, -0.010, -0.045], [0.0, -0.020, -0.150], 0.052, 0.058)
    nose = smooth_union(
        [
            round_cone([0.0, 0.088, 0.022], [0.0, 0.110, -0.018], 0.007, 0.010),
            sphere([0.010, 0.096, -0.018], 0.008),
            sphere([-0.010, 0.096, -0.018], 0.008),
        ],
        0.008,
    )
    lips = [
        capsule([-0.020, 0.082, -0.042], [0.020, 0.082, -0.042], 0.0065),
        capsule([-0.017, 0.079, -0.053], [0.017, 0.079, -0.053], 0.0070),
    ]
    brows = [capsule([s * 0.014, 0.080, 0.046], [s * 0.044, 0.068, 0.045], 0.005) for s in (1, -1)]
    ears = []
    for s in (1, -1):
        rot = euler_rotation(yaw=s * 0.25, roll=-0.15)
        outer = ellipsoid([s * 0.077, -0.012, 0.010], [0.011, 0.018, 0.031], rot)
        concha = ellipsoid([s * 0.089, -0.008, 0.004], [0.004, 0.010, 0.016], rot)
        ears.append(smooth_subtract(outer, concha, 0.003))
    head = smooth_union([cranium, face, jaw, neck], 0.025)
    head = smooth_union([head, nose], 0.012)
    head = smooth_union([head, *lips, *brows], 0.006)
    head = smooth_union([head, *ears], 0.006)
    skin = displaced(head, bumps(seed, 0.0003, 0.04))
    # skull: cranium + facial skeleton with eye sockets and cheek bones (one mesh)
    skull_cranium = ellipsoid([0.0, -0.010, 0.038], [0.066 * j[0], 0.085, 0.078 * j[1]])
    maxilla = round_box([0.0, 0.045, -0.010], [0.022, 0.022, 0.026], 0.012)
    cheeks = [
        capsule([s * 0.040, 0.062, 0.002], [s * 0.058, 0.010, 0.004], 0.0075) for s in (1, -1)
    ]
    skull = smooth_union([skull_cranium, maxilla, *cheeks], 0.012)
    sockets = [sphere([s * 0.031, 0.078, 0.020], 0.019) for s in (1, -1)]
    skull = smooth_subtract(skull, smooth_union(sockets, 0.0), 0.004)
    foramen = capsule([0.0, -0.030, -0.060], [0.0, -0.020, -0.010], 0.012)  # room for the neck
    cranium_bone = smooth_subtract(skull, foramen, 0.004)
    # mandible: chin arc and two rami, kept clear of the cranium by a jaw gap
    mandible = smooth_union(
        [
            round_cone([0.0, 0.066, -0.070], [0.034, 0.040, -0.062], 0.009, 0.007),
            round_cone([0.0, 0.066, -0.070], [-0.034, 0.040, -0.062], 0.009, 0.007),
            round_cone([0.034, 0.040, -0.062], [0.050, -0.002, -0.052], 0.007, 0.0065),
            round_cone([-0.034, 0.040, -0.062], [-0.050, -0.002, -0.052], 0.007, 0.0065),
            round_cone([0.050, -0.002, -0.052], [0.053, -0.006, -0.018], 0.0065, 0.006),
            round_cone([-0.050, -0.002, -0.052], [-0.053, -0.006, -0.018], 0.0065, 0.006),
        ],
        0.006,
    )
    jaw_gap = 0.003
    mandible = smooth_intersect(mandible, lambda p: jaw_gap - cranium_bone(p), 0.001)
    bones = [Bone("cranium", cranium_bone), Bone("mandible", mandible)]

    def density(c):  # ears get finer texels
        return np.where(np.abs(c[:, 0]) > 0.070, 2.0, 1.0)

    return skin, bones, density
