"""Procedural embedded assets: an arm with bones and fingers, a head with a skull, a hydrant prop.

Every surface is the zero set of an analytic signed distance function (SDF) built from capsules,
round cones, ellipsoids and rounded boxes with smooth unions and subtractions. Meshes come from
marching cubes on a regular grid, followed by a few vectorised passes of tangential Laplacian
relaxation and reprojection onto the zero set (x -= f grad f / |grad f|^2), which leaves well
shaped triangles lying on the analytic surface. Bones are clipped to the skin eroded by a flesh
margin, so the flesh over bone has a guaranteed minimum thickness, and neighbouring bones are kept
apart by joint gaps. All lengths are in metres; the arm runs along +x from the elbow (x = 0), palm
facing -z, thumb on +y; the head looks along +y with z up; the prop stands on z = 0.

Everything is deterministic for a given (name, preset, seed, resolution).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import igl
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from decaysim.geometry.surface import SurfaceMesh, vertex_normals
from decaysim.geometry.uv_atlas import build_atlas

PRESETS = ("test", "preview", "thesis")
ASSET_NAMES = ("arm", "head", "prop")

Sdf = Callable[[np.ndarray], np.ndarray]


@dataclass
class LayeredAsset:
    """Skin over bones, ready for tetrahedralisation.

    Attributes:
        name: "arm" | "head" | "prop".
        skin: closed, 2-manifold, outward-facing, UV-mapped skin surface [m].
        bones: closed, manifold, outward-facing bone surfaces, each named; empty for the prop.
        tet_edge_length: target tet edge length for the preset [m] (fTetWild edge_length_abs).
        tet_envelope: fTetWild envelope [m] (absolute; epsilon = envelope / bbox diagonal).
        skin_sdf: (n, 3) -> (n,) signed distance to the analytic skin [m], negative inside.
        bone_sdf: union of all bones, same convention; None for the prop.
        face_chart: (n_skin_faces,) chart (UV island) id of each skin face.
        flesh: optional separate flesh boundary (None for these assets).
    """

    name: str
    skin: SurfaceMesh
    bones: list[SurfaceMesh]
    tet_edge_length: float
    tet_envelope: float
    skin_sdf: Sdf
    bone_sdf: Sdf | None
    face_chart: np.ndarray
    flesh: SurfaceMesh | None = None


# ---------------------------------------------------------------------------------------------
# SDF primitives (vectorised over points p of shape (n, 3)); all lengths [m]

def _length(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def sphere(c, r) -> Sdf:
    c = np.asarray(c, float)
    return lambda p: _length(p - c) - r


def round_cone(a, b, ra, rb) -> Sdf:
    """Capsule from a (radius ra) to b (radius rb) with tangent cone sides (exact distance)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ba = b - a
    l2 = ba @ ba
    rr = ra - rb
    a2 = l2 - rr * rr
    if a2 <= 0:
        raise ValueError("round_cone: one sphere contains the other")

    def f(p):
        pa = p - a
        y = pa @ ba
        z = y - l2
        x2 = np.maximum(np.einsum("ij,ij->i", pa, pa) * l2 * l2 - y * y * l2, 0.0)  # |pa l2 - y ba|^2
        y2, z2 = y * y * l2, z * z * l2
        k = np.sign(rr) * rr * rr * x2
        d_b = np.sqrt(x2 + z2) / l2 - rb
        d_a = np.sqrt(x2 + y2) / l2 - ra
        d_side = (np.sqrt(x2 * a2 / l2) + y * rr) / l2 - ra
        return np.where(np.sign(z) * a2 * z2 > k, d_b, np.where(np.sign(y) * a2 * y2 < k, d_a, d_side))
    return f


def capsule(a, b, r) -> Sdf:
    return round_cone(a, b, r, r)


def _rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Rotation matrix Rz(yaw) Ry(pitch) Rx(roll) [rad]."""
    cz, sz, cy, sy, cx, sx = (np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch),
                              np.cos(roll), np.sin(roll))
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


def ellipsoid(c, radii, rotation=None) -> Sdf:
    """Ellipsoid (centre c, semi-axes radii, local-to-world rotation), near-exact distance bound."""
    c, r = np.asarray(c, float), np.asarray(radii, float)
    rot = np.eye(3) if rotation is None else np.asarray(rotation, float)

    def f(p):
        q = (p - c) @ (rot / r)                      # local coordinates over the semi-axes
        k0 = _length(q)
        k1 = _length(q / r)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)
    return f


def round_box(c, half, rounding, rotation=None) -> Sdf:
    """Box with half extents ``half`` (rounding excluded) and edge rounding radius ``rounding``."""
    c, b = np.asarray(c, float), np.asarray(half, float)
    rot = np.eye(3) if rotation is None else np.asarray(rotation, float)

    def f(p):
        q = np.abs((p - c) @ rot) - b
        return _length(np.maximum(q, 0.0)) + np.minimum(q.max(axis=1), 0.0) - rounding
    return f


def round_cylinder(base, axis, radius, height, rounding) -> Sdf:
    """Cylinder from ``base`` along unit ``axis`` (length ``height``) with rounded rims."""
    base, axis = np.asarray(base, float), np.asarray(axis, float) / np.linalg.norm(axis)
    centre = base + 0.5 * height * axis

    def f(p):
        q = p - centre
        along = q @ axis
        radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", q, q) - along * along, 0.0))
        d = np.stack([radial - radius + rounding, np.abs(along) - 0.5 * height + rounding], axis=1)
        return np.minimum(d.max(axis=1), 0.0) + _length(np.maximum(d, 0.0)) - rounding
    return f


def smooth_union(parts: list[Sdf], k: float) -> Sdf:
    """Polynomial smooth minimum of all parts with blend radius k [m] (k = 0: plain union)."""
    def f(p):
        d = parts[0](p)
        for part in parts[1:]:
            e = part(p)
            if k > 0:
                h = np.clip(0.5 + 0.5 * (e - d) / k, 0.0, 1.0)
                d = e + (d - e) * h - k * h * (1.0 - h)
            else:
                d = np.minimum(d, e)
        return d
    return f


def smooth_subtract(base: Sdf, cut: Sdf, k: float) -> Sdf:
    """base minus cut, blended over radius k [m]."""
    return smooth_intersect(base, lambda p: -cut(p), k)


def smooth_intersect(a: Sdf, b: Sdf, k: float) -> Sdf:
    """Polynomial smooth maximum of a and b with blend radius k [m]."""
    def f(p):
        d, e = a(p), b(p)
        h = np.clip(0.5 - 0.5 * (e - d) / k, 0.0, 1.0)
        return e + (d - e) * h + k * h * (1.0 - h)
    return f


def bumps(seed: int, amplitude: float, wavelength: float, n_waves: int = 6) -> Sdf:
    """Seed-dependent smooth displacement field: a sum of plane waves [m]."""
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = 2 * np.pi / wavelength * rng.uniform(0.7, 1.3, n_waves)
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    amp = amplitude / np.sqrt(n_waves)
    return lambda p: amp * np.sin((p @ dirs.T) * freq + phase).sum(axis=1)


def displaced(base: Sdf, field: Sdf) -> Sdf:
    return lambda p: base(p) + field(p)


def sdf_value_and_gradient(sdf: Sdf, p: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Values (n,) and forward-difference gradient (n, 3) of ``sdf`` with step ``step`` [m]."""
    offsets = np.vstack([np.zeros(3), np.eye(3) * step])
    values = sdf((p[None] + offsets[:, None]).reshape(-1, 3)).reshape(4, len(p))
    return values[0], (values[1:] - values[0]).T / step


# ---------------------------------------------------------------------------------------------
# meshing

def project_to_zero_set(sdf: Sdf, v: np.ndarray, step: float, iterations: int = 3) -> np.ndarray:
    """Newton steps x -= f grad f / |grad f|^2 onto the zero set of ``sdf``."""
    for _ in range(iterations):
        f, g = sdf_value_and_gradient(sdf, v, step)
        v = v - (f / np.maximum(np.einsum("ij,ij->i", g, g), 1e-12))[:, None] * g
    return v


def _marching_cubes(sdf: Sdf, lo: np.ndarray, hi: np.ndarray, spacing: float, name: str):
    """Raw marching-cubes triangles (outward-facing) of the zero set of ``sdf`` over [lo, hi]."""
    n = np.ceil((hi - lo) / spacing).astype(int) + 1
    axes = [lo[k] + spacing * np.arange(n[k]) for k in range(3)]
    gz, gy, gx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    grid = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)   # x fastest
    s = sdf(grid)
    border = ((gx == axes[0][0]) | (gx == axes[0][-1]) | (gy == axes[1][0]) | (gy == axes[1][-1])
              | (gz == axes[2][0]) | (gz == axes[2][-1])).ravel()
    if np.any(s[border] <= 0):
        raise ValueError(f"{name}: surface reaches the meshing box")
    eps = 0.05 * spacing
    s = np.where(np.abs(s) < eps, np.where(s < 0, -eps, eps), s)
    v, f, _ = igl.marching_cubes(s, grid, int(n[0]), int(n[1]), int(n[2]), 0.0)
    used, f = np.unique(f, return_inverse=True)
    mesh = SurfaceMesh(v[used], f.reshape(-1, 3), name=name)
    if mesh.enclosed_volume() < 0:
        mesh.faces = mesh.faces[:, ::-1].copy()
    return mesh


def _is_sphere(faces: np.ndarray, n_vertices: int) -> bool:
    """True for one connected closed surface of genus 0 (Euler characteristic 2)."""
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]),
                              axis=1), axis=0)
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices,) * 2)
    n_parts = connected_components(adj, directed=False)[0]
    return n_parts == 1 and n_vertices - len(edges) + len(faces) == 2


def mesh_sdf(sdf: Sdf, lo, hi, spacing: float, name: str, relax_passes: int = 8,
             max_refinements: int = 6) -> SurfaceMesh:
    """Closed, genus-0, outward-facing triangle mesh of the zero set of ``sdf`` inside [lo, hi].

    Marching cubes on a grid of ``spacing`` [m] (grid values within 5 % of the spacing of zero are
    pushed away from it, so no vertex lands on a grid corner). Where the grid is too coarse for a
    narrow gap and the result is not a single sphere-like surface, the spacing shrinks by 6 % up
    to ``max_refinements`` times. Then ``relax_passes`` rounds of tangential uniform Laplacian
    smoothing, each followed by reprojection onto the zero set. The box must contain the surface.
    """
    lo = np.asarray(lo, float) - spacing
    hi = np.asarray(hi, float) + spacing
    for _ in range(max_refinements + 1):
        mesh = _marching_cubes(sdf, lo, hi, spacing, name)
        if _is_sphere(mesh.faces, len(mesh.vertices)):
            break
        spacing *= 0.94
    else:
        raise RuntimeError(f"{name}: no genus-0 surface down to grid spacing {spacing:.4g} m")
    v, f = mesh.vertices, mesh.faces
    edges = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    adj = sp.coo_matrix((np.ones(2 * len(edges)), (edges.ravel(), edges[:, ::-1].ravel())),
                        shape=(len(v), len(v))).tocsr()
    degree = np.asarray(adj.sum(axis=1)).ravel()
    step = 0.02 * spacing
    v = project_to_zero_set(sdf, v, step)
    for _ in range(relax_passes):
        lap = adj @ v / degree[:, None] - v
        nrm = vertex_normals(v, f)
        lap -= np.einsum("ij,ij->i", lap, nrm)[:, None] * nrm
        v = project_to_zero_set(sdf, v + 0.6 * lap, step, iterations=2)
    mesh.vertices = v
    return mesh


def triangle_min_angles(mesh: SurfaceMesh) -> np.ndarray:
    """(m,) smallest interior angle of each face [deg]."""
    p = mesh.vertices[mesh.faces]
    ang = []
    for k in range(3):
        a = p[:, (k + 1) % 3] - p[:, k]
        b = p[:, (k + 2) % 3] - p[:, k]
        cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        ang.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.min(ang, axis=0)


# ---------------------------------------------------------------------------------------------
# asset definitions

@dataclass(frozen=True)
class _Preset:
    skin_edge: float      # [m] target skin edge length
    bone_edge: float      # [m] target bone edge length
    tet_edge: float       # [m]
    tet_envelope: float   # [m]


# skin_edge is the marching-cubes grid spacing; relaxed meshes have mean edges ~7 % shorter
_PRESETS = {
    "arm": {"test": _Preset(0.0075, 0.005, 0.020, 0.0006),
            "preview": _Preset(0.0055, 0.004, 0.013, 0.0004),
            "thesis": _Preset(0.0040, 0.003, 0.0054, 0.0003)},
    "head": {"test": _Preset(0.0075, 0.007, 0.022, 0.0006),
             "preview": _Preset(0.0055, 0.0055, 0.015, 0.0004),
             "thesis": _Preset(0.0045, 0.0045, 0.010, 0.0003)},
    "prop": {"test": _Preset(0.013, 0.0, 0.025, 0.001),
             "preview": _Preset(0.0095, 0.0, 0.018, 0.0007),
             "thesis": _Preset(0.007, 0.0, 0.012, 0.0005)},
}

FLESH_MARGIN = 0.003
"""[m] bones are clipped to the skin eroded by this margin (the meshes keep >= 1.5 mm)."""


BONE_CELLS_ACROSS = 4.0
"""thin bones are meshed with at least this many grid cells across their bounding box."""


@dataclass
class _Bone:
    name: str
    sdf: Sdf


def _clip_to_flesh(bone: Sdf, skin: Sdf) -> Sdf:
    """Bone shape limited to the skin interior eroded by FLESH_MARGIN."""
    return smooth_intersect(bone, lambda p: skin(p) + FLESH_MARGIN, 0.002)


def _arm(seed: int) -> tuple[Sdf, list[_Bone], Callable | None]:
    """Skin SDF, bones and texel-density multiplier of face centroids (None: uniform)."""
    rng = np.random.default_rng(seed)
    wrist_x, palm_len = 0.262, 0.098
    # skin: forearm as two tapered lobes (radial, ulnar side) with a flexor bulge
    forearm = smooth_union([
        round_cone([0.04, 0.012, 0.0], [wrist_x, 0.014, 0.0], 0.040, 0.021),
        round_cone([0.04, -0.012, 0.0], [wrist_x, -0.014, 0.0], 0.040, 0.020),
        ellipsoid([0.09, 0.0, -0.004], [0.075, 0.045, 0.040]),
    ], 0.02)
    palm_c = np.array([wrist_x + 0.5 * palm_len, 0.0, 0.0])
    palm = round_box(palm_c, [0.5 * palm_len - 0.012, 0.030, 0.003], 0.013)
    thenar = ellipsoid([wrist_x + 0.035, 0.026, -0.006], [0.030, 0.016, 0.014], _rotation(yaw=0.6))
    # fingers: (knuckle y, spread angle, segment lengths, base radius); index .. little
    knuckle_x = wrist_x + palm_len - 0.004
    fingers = [(0.029, 0.24, (0.043, 0.026, 0.020), 0.0094),
               (0.009, 0.05, (0.048, 0.030, 0.022), 0.0098),
               (-0.011, -0.15, (0.045, 0.029, 0.021), 0.0092),
               (-0.029, -0.37, (0.036, 0.021, 0.019), 0.0082)]
    skin_parts = [forearm, palm, thenar]
    bones: list[_Bone] = []
    ulna = round_cone([0.022, -0.013, 0.0], [wrist_x - 0.010, -0.016, 0.0], 0.011, 0.0065)
    radius = round_cone([0.040, 0.011, 0.002], [wrist_x - 0.010, 0.015, 0.0], 0.0075, 0.0105)
    bones += [_Bone("ulna", ulna), _Bone("radius", radius)]
    bones.append(_Bone("carpals", round_box([wrist_x + 0.016, 0.0, 0.0], [0.007, 0.019, 0.004], 0.005)))
    carpal_end = wrist_x + 0.016 + 0.012
    gap = 0.003                                      # joint gap between bones [m]
    for i, (ky, angle, seg, r0) in enumerate(fingers):
        scale = 1.0 + 0.04 * rng.standard_normal()
        seg = np.asarray(seg) * scale
        curl = 0.08 + 0.03 * rng.standard_normal()  # flexion per joint [rad]
        knuckle = np.array([knuckle_x - 0.006 * abs(i - 1.2), ky, 0.0])
        joints = [knuckle]
        for k, length in enumerate(seg):
            d = _rotation(yaw=angle, pitch=curl * (k + 1)) @ np.array([1.0, 0.0, 0.0])
            joints.append(joints[-1] + length * d)
        radii = r0 * np.array([1.0, 0.90, 0.82, 0.76])
        skin_parts += [round_cone(joints[k], joints[k + 1], radii[k], radii[k + 1]) for k in range(3)]
        if i > 0:   # thick web towards the previous finger, so the gap opens cleanly
            a = 0.5 * (joints[0] + prev_joints[0])
            b = 0.5 * (joints[0] + 0.3 * (joints[1] - joints[0]) + prev_joints[0]
                       + 0.3 * (prev_joints[1] - prev_joints[0]))
            skin_parts.append(round_cone(a, b, 0.9 * r0, 0.6 * r0))
        prev_joints = joints
        base = np.array([carpal_end + gap + 0.0045, 0.62 * ky, 0.0])
        head = knuckle - (gap / 2 + 0.0055) * (knuckle - base) / np.linalg.norm(knuckle - base)
        bones.append(_Bone(f"metacarpal_{i + 2}", round_cone(base, head, 0.0042, 0.0055)))
        bones += _phalanges(i + 2, joints, radii, gap)
    # thumb: metacarpal inside the thenar, two phalanges, opposed towards the palm side
    t_scale = 1.0 + 0.04 * rng.standard_normal()
    t_dir = _rotation(yaw=0.85, pitch=0.45) @ np.array([1.0, 0.0, 0.0])
    t_base = np.array([wrist_x + 0.014, 0.030, -0.004])
    t_joints = [t_base]
    for k, length in enumerate(np.array([0.046, 0.032, 0.027]) * t_scale):
        d = _rotation(yaw=0.85 - 0.10 * k, pitch=0.45 + 0.12 * k) @ np.array([1.0, 0.0, 0.0])
        t_joints.append(t_joints[-1] + length * d)
    t_radii = np.array([0.0155, 0.0118, 0.0108, 0.0092])
    skin_parts += [round_cone(t_joints[k], t_joints[k + 1], t_radii[k], t_radii[k + 1]) for k in range(3)]
    mc_base = t_joints[0] + (0.5 * gap + 0.011) * t_dir
    mc_head = t_joints[1] - (0.5 * gap + 0.0055) * t_dir
    bones.append(_Bone("metacarpal_1", round_cone(mc_base, mc_head, 0.0055, 0.0055)))
    bones += _phalanges(1, t_joints[1:], t_radii[1:], gap)
    skin = displaced(smooth_union(skin_parts, 0.008), bumps(seed, 0.0004, 0.035))
    return skin, bones, None


def _phalanges(finger: int, joints, radii, gap: float) -> list[_Bone]:
    """Phalanx bones between consecutive joints, shortened by the joint gap and bone caps."""
    out = []
    n = len(joints) - 1
    for k in range(n):
        a, b = np.asarray(joints[k]), np.asarray(joints[k + 1])
        d = (b - a) / np.linalg.norm(b - a)
        ra, rb = 0.46 * radii[k], 0.42 * radii[k + 1]
        tip_margin = 0.55 * radii[k + 1] if k == n - 1 else 0.5 * gap + rb
        out.append(_Bone(f"phalanx_{finger}_{k + 1}",
                         round_cone(a + (0.5 * gap + ra) * d, b - tip_margin * d, ra, rb)))
    return out


def _head(seed: int) -> tuple[Sdf, list[_Bone], Callable | None]:
    """Head with neck stump, nose, lips, brows, ears; skull (cranium) and mandible bones."""
    rng = np.random.default_rng(seed)
    j = 1.0 + 0.03 * rng.standard_normal(3)       # small proportion changes
    cranium = ellipsoid([0.0, -0.008, 0.035], [0.074 * j[0], 0.094, 0.088 * j[1]])
    face = ellipsoid([0.0, 0.030, -0.030], [0.060 * j[0], 0.062, 0.066 * j[2]])
    jaw = round_cone([0.0, 0.060, -0.075], [0.0, 0.010, -0.040], 0.020, 0.045)
    neck = round_cone([0.0, -0.010, -0.045], [0.0, -0.020, -0.150], 0.052, 0.058)
    nose = smooth_union([
        round_cone([0.0, 0.088, 0.022], [0.0, 0.110, -0.018], 0.007, 0.010),
        sphere([0.010, 0.096, -0.018], 0.008), sphere([-0.010, 0.096, -0.018], 0.008)], 0.008)
    lips = [capsule([-0.020, 0.082, -0.042], [0.020, 0.082, -0.042], 0.0065),
            capsule([-0.017, 0.079, -0.053], [0.017, 0.079, -0.053], 0.0070)]
    brows = [capsule([s * 0.014, 0.080, 0.046], [s * 0.044, 0.068, 0.045], 0.005) for s in (1, -1)]
    ears = []
    for s in (1, -1):
        rot = _rotation(yaw=s * 0.25, roll=-0.15)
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
    cheeks = [capsule([s * 0.040, 0.062, 0.002], [s * 0.058, 0.010, 0.004], 0.0075) for s in (1, -1)]
    skull = smooth_union([skull_cranium, maxilla, *cheeks], 0.012)
    sockets = [sphere([s * 0.031, 0.078, 0.020], 0.019) for s in (1, -1)]
    skull = smooth_subtract(skull, smooth_union(sockets, 0.0), 0.004)
    foramen = capsule([0.0, -0.030, -0.060], [0.0, -0.020, -0.010], 0.012)   # room for the neck
    cranium_bone = smooth_subtract(skull, foramen, 0.004)
    # mandible: chin arc and two rami, kept clear of the cranium by a jaw gap
    mandible = smooth_union([
        round_cone([0.0, 0.066, -0.070], [0.034, 0.040, -0.062], 0.009, 0.007),
        round_cone([0.0, 0.066, -0.070], [-0.034, 0.040, -0.062], 0.009, 0.007),
        round_cone([0.034, 0.040, -0.062], [0.050, -0.002, -0.052], 0.007, 0.0065),
        round_cone([-0.034, 0.040, -0.062], [-0.050, -0.002, -0.052], 0.007, 0.0065),
        round_cone([0.050, -0.002, -0.052], [0.053, -0.006, -0.018], 0.0065, 0.006),
        round_cone([-0.050, -0.002, -0.052], [-0.053, -0.006, -0.018], 0.0065, 0.006)], 0.006)
    jaw_gap = 0.003
    mandible = smooth_intersect(mandible, lambda p: jaw_gap - cranium_bone(p), 0.001)
    bones = [_Bone("cranium", cranium_bone), _Bone("mandible", mandible)]
    def density(c):   # ears get finer texels
        return np.where(np.abs(c[:, 0]) > 0.070, 2.0, 1.0)
    return skin, bones, density


def _prop(seed: int) -> tuple[Sdf, list[_Bone], Callable | None]:
    """Hydrant: flange with bolts, body with ring, dome cap with nut, three nozzles; no bones."""
    rng = np.random.default_rng(seed)
    body_r, body_h = 0.085, 0.52
    parts = [round_cylinder([0, 0, 0], [0, 0, 1], 0.125, 0.030, 0.006),          # base flange
             round_cylinder([0, 0, 0.02], [0, 0, 1], body_r, body_h, 0.010),      # body
             ellipsoid([0, 0, 0.54], [0.092, 0.092, 0.075]),                      # dome cap
             round_cylinder([0, 0, 0.60], [0, 0, 1], 0.022, 0.035, 0.004),        # top nut
             round_cylinder([0, 0, 0.30], [0, 0, 1], 0.095, 0.025, 0.006)]        # body ring
    for ang, r, length in ((0.0, 0.034, 0.055), (np.pi, 0.034, 0.055), (np.pi / 2, 0.050, 0.050)):
        axis = np.array([np.cos(ang), np.sin(ang), 0.0])
        parts.append(round_cylinder([0, 0, 0.42] + 0.05 * axis, axis, r, length + 0.03, 0.005))
        parts.append(round_cylinder([0, 0, 0.42] + (0.05 + length + 0.02) * axis, axis, r + 0.008,
                                    0.022, 0.005))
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


_BUILDERS = {"arm": _arm, "head": _head, "prop": _prop}


def _bounds(sdf: Sdf, points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Box [m] of the region sdf < 0 from samples ``points`` of a grid with ``spacing``."""
    inside = points[sdf(points) < spacing]
    if len(inside) == 0:
        raise ValueError("empty shape")
    return inside.min(axis=0) - spacing, inside.max(axis=0) + spacing


def _grid(lo, hi, spacing: float) -> np.ndarray:
    """(n, 3) points of a regular grid covering [lo, hi] [m]."""
    axes = [np.arange(lo[k], hi[k] + spacing, spacing) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


_BOXES = {"arm": ([-0.02, -0.10, -0.08], [0.50, 0.14, 0.06]),
          "head": ([-0.12, -0.14, -0.23], [0.12, 0.15, 0.16]),
          "prop": ([-0.16, -0.16, -0.01], [0.16, 0.16, 0.66])}


def build_asset(name: str, preset: str = "test", seed: int = 0,
                resolution: float | None = None) -> LayeredAsset:
    """Build a procedural asset.

    Args:
        name: one of ASSET_NAMES.
        preset: one of PRESETS (mesh and tet sizes).
        seed: variation seed (finger lengths, proportions, surface bumps).
        resolution: optional skin edge length override [m]; bones scale with it.

    Raises:
        ValueError: unknown name or preset, or a non-positive resolution.
    """
    if name not in ASSET_NAMES:
        raise ValueError(f"unknown asset {name!r}; allowed: {', '.join(ASSET_NAMES)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    if resolution is not None and not resolution > 0:
        raise ValueError(f"resolution must be a positive edge length [m], got {resolution!r}")
    cfg = _PRESETS[name][preset]
    skin_edge = cfg.skin_edge if resolution is None else float(resolution)
    bone_edge = cfg.bone_edge * skin_edge / cfg.skin_edge
    skin_sdf, bone_parts, density = _BUILDERS[name](seed)
    lo, hi = _bounds(skin_sdf, _grid(*_BOXES[name], 0.01), 0.01)
    skin = mesh_sdf(skin_sdf, lo, hi, skin_edge, name=f"{name}_skin")
    scale = None if density is None else density(skin.vertices[skin.faces].mean(axis=1))
    skin.uvs, skin.uv_faces, face_chart = build_atlas(skin.vertices, skin.faces, scale)
    bones = []
    pad = 0.004
    flesh_points = _grid(lo, hi, pad)
    flesh_points = flesh_points[skin_sdf(flesh_points) < 0]
    for part in bone_parts:
        blo, bhi = _bounds(part.sdf, flesh_points, pad)
        spacing = min(bone_edge, ((bhi - blo).min() - 2 * pad) / BONE_CELLS_ACROSS)
        bones.append(mesh_sdf(_clip_to_flesh(part.sdf, skin_sdf), blo, bhi,
                              spacing, name=part.name))
    bone_sdf = None
    if bone_parts:
        clipped_all = [_clip_to_flesh(part.sdf, skin_sdf) for part in bone_parts]
        bone_sdf = smooth_union(clipped_all, 0.0)
    return LayeredAsset(name=name, skin=skin, bones=bones, tet_edge_length=cfg.tet_edge,
                        tet_envelope=cfg.tet_envelope, skin_sdf=skin_sdf, bone_sdf=bone_sdf,
                        face_chart=face_chart)
