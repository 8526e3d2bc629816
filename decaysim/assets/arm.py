"""Procedural arm: forearm, palm and five fingers over 22 bones (ulna, radius, carpals,
metacarpals, phalanges).

The arm runs along +x from the elbow (x = 0), palm facing -z, thumb on +y; lengths in metres.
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
    euler_rotation,
    round_box,
    round_cone,
    smooth_union,
)


def arm_parts(seed: int) -> tuple[Sdf, list[Bone], Callable | None]:
    """Skin SDF, bones and texel-density multiplier of face centroids (None: uniform)."""
    rng = np.random.default_rng(seed)
    wrist_x, palm_len = 0.262, 0.098
    # skin: forearm as two tapered lobes (radial, ulnar side) with a flexor bulge
    forearm = smooth_union(
        [
            round_cone([0.04, 0.012, 0.0], [wrist_x, 0.014, 0.0], 0.040, 0.021),
            round_cone([0.04, -0.012, 0.0], [wrist_x, -0.014, 0.0], 0.040, 0.020),
            ellipsoid([0.09, 0.0, -0.004], [0.075, 0.045, 0.040]),
        ],
        0.02,
    )
    palm_c = np.array([wrist_x + 0.5 * palm_len, 0.0, 0.0])
    palm = round_box(palm_c, [0.5 * palm_len - 0.012, 0.030, 0.003], 0.013)
    thenar = ellipsoid(
        [wrist_x + 0.035, 0.026, -0.006], [0.030, 0.016, 0.014], euler_rotation(yaw=0.6)
    )
    # fingers: (knuckle y, spread angle, segment lengths, base radius); index .. little
    knuckle_x = wrist_x + palm_len - 0.004
    fingers = [
        (0.029, 0.24, (0.043, 0.026, 0.020), 0.0094),
        (0.009, 0.05, (0.048, 0.030, 0.022), 0.0098),
        (-0.011, -0.15, (0.045, 0.029, 0.021), 0.0092),
        (-0.029, -0.37, (0.036, 0.021, 0.019), 0.0082),
    ]
    skin_parts = [forearm, palm, thenar]
    bones: list[Bone] = []
    ulna = round_cone([0.022, -0.013, 0.0], [wrist_x - 0.010, -0.016, 0.0], 0.011, 0.0065)
    radius = round_cone([0.040, 0.011, 0.002], [wrist_x - 0.010, 0.015, 0.0], 0.0075, 0.0105)
    bones += [Bone("ulna", ulna), Bone("radius", radius)]
    bones.append(
        Bone("carpals", round_box([wrist_x + 0.016, 0.0, 0.0], [0.007, 0.019, 0.004], 0.005))
    )
    carpal_end = wrist_x + 0.016 + 0.012
    gap = 0.003  # joint gap between bones [m]
    prev_joints = None  # joints of the previous finger (i > 0)
    for i, (ky, angle, seg, r0) in enumerate(fingers):
        scale = 1.0 + 0.04 * rng.standard_normal()
        seg = np.asarray(seg) * scale
        curl = 0.08 + 0.03 * rng.standard_normal()  # flexion per joint [rad]
        knuckle = np.array([knuckle_x - 0.006 * abs(i - 1.2), ky, 0.0])
        joints = [knuckle]
        for k, length in enumerate(seg):
            d = euler_rotation(yaw=angle, pitch=curl * (k + 1)) @ np.array([1.0, 0.0, 0.0])
            joints.append(joints[-1] + length * d)
        radii = r0 * np.array([1.0, 0.90, 0.82, 0.76])
        skin_parts += [
            round_cone(joints[k], joints[k + 1], radii[k], radii[k + 1]) for k in range(3)
        ]
        if i > 0:  # thick web towards the previous finger, so the gap opens cleanly
            a = 0.5 * (joints[0] + prev_joints[0])
            b = 0.5 * (
                joints[0]
                + 0.3 * (joints[1] - joints[0])
                + prev_joints[0]
                + 0.3 * (prev_joints[1] - prev_joints[0])
            )
            skin_parts.append(round_cone(a, b, 0.9 * r0, 0.6 * r0))
        prev_joints = joints
        base = np.array([carpal_end + gap + 0.0045, 0.62 * ky, 0.0])
        head = knuckle - (gap / 2 + 0.0055) * (knuckle - base) / np.linalg.norm(knuckle - base)
        bones.append(Bone(f"metacarpal_{i + 2}", round_cone(base, head, 0.0042, 0.0055)))
        bones += _phalanges(i + 2, joints, radii, gap)
    # thumb: metacarpal inside the thenar, two phalanges, opposed towards the palm side
    t_scale = 1.0 + 0.04 * rng.standard_normal()
    t_dir = euler_rotation(yaw=0.85, pitch=0.45) @ np.array([1.0, 0.0, 0.0])
    t_base = np.array([wrist_x + 0.014, 0.030, -0.004])
    t_joints = [t_base]
    for k, length in enumerate(np.array([0.046, 0.032, 0.027]) * t_scale):
        d = euler_rotation(yaw=0.85 - 0.10 * k, pitch=0.45 + 0.12 * k) @ np.array([1.0, 0.0, 0.0])
        t_joints.append(t_joints[-1] + length * d)
    t_radii = np.array([0.0155, 0.0118, 0.0108, 0.0092])
    skin_parts += [
        round_cone(t_joints[k], t_joints[k + 1], t_radii[k], t_radii[k + 1]) for k in range(3)
    ]
    mc_base = t_joints[0] + (0.5 * gap + 0.011) * t_dir
    mc_head = t_joints[1] - (0.5 * gap + 0.0055) * t_dir
    bones.append(Bone("metacarpal_1", round_cone(mc_base, mc_head, 0.0055, 0.0055)))
    bones += _phalanges(1, t_joints[1:], t_radii[1:], gap)
    skin = displaced(smooth_union(skin_parts, 0.008), bumps(seed, 0.0004, 0.035))
    return skin, bones, None


def _phalanges(finger: int, joints, radii, gap: float) -> list[Bone]:
    """Phalanx bones between consecutive joints, shortened by the joint gap and bone caps."""
    out = []
    n = len(joints) - 1
    for k in range(n):
        a, b = np.asarray(joints[k]), np.asarray(joints[k + 1])
        d = (b - a) / np.linalg.norm(b - a)
        ra, rb = 0.46 * radii[k], 0.42 * radii[k + 1]
        tip_margin = 0.55 * radii[k + 1] if k == n - 1 else 0.5 * gap + rb
        out.append(
            Bone(
                f"phalanx_{finger}_{k + 1}",
                round_cone(a + (0.5 * gap + ra) * d, b - tip_margin * d, ra, rb),
            )
        )
    return out
