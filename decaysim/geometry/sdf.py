"""Signed distance functions (SDFs) and their meshing into closed triangle surfaces.

An :data:`Sdf` maps points (n, 3) [m] to signed distances (n,) [m], negative inside. The
primitives (spheres, capsules, round cones, ellipsoids, rounded boxes and cylinders) combine by
smooth unions, subtractions and intersections and take displacement fields. :func:`mesh_sdf`
meshes a zero set: marching cubes on a regular grid, followed by a few vectorised passes of
tangential Laplacian relaxation and reprojection onto the zero set (x -= f grad f / |grad f|^2),
which leaves well shaped triangles lying on the analytic surface.
"""

from __future__ import annotations

from collections.abc import Callable

import igl
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from decaysim.geometry.surface import SurfaceMesh, vertex_normals

Sdf = Callable[[np.ndarray], np.ndarray]
"""Signed distance function: points [m], shape (n, 3) -> distances [m], shape (n,), negative
inside."""


# ---------------------------------------------------------------------------------------------
# SDF primitives (vectorised over points p of shape (n, 3)); all lengths [m]


def _length(v: np.ndarray) -> np.ndarray:
    """Euclidean length over the last axis: shape (..., 3) -> shape (...)."""
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def sphere(c, r) -> Sdf:
    """Sphere of centre ``c`` [m], shape (3,), and radius ``r`` [m] (exact distance)."""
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
        # |pa l2 - y ba|^2
        x2 = np.maximum(np.einsum("ij,ij->i", pa, pa) * l2 * l2 - y * y * l2, 0.0)
        y2, z2 = y * y * l2, z * z * l2
        k = np.sign(rr) * rr * rr * x2
        d_b = np.sqrt(x2 + z2) / l2 - rb
        d_a = np.sqrt(x2 + y2) / l2 - ra
        d_side = (np.sqrt(x2 * a2 / l2) + y * rr) / l2 - ra
        return np.where(
            np.sign(z) * a2 * z2 > k, d_b, np.where(np.sign(y) * a2 * y2 < k, d_a, d_side)
        )

    return f


def capsule(a, b, r) -> Sdf:
    """Capsule of radius ``r`` [m] around the segment from ``a`` to ``b`` [m], shape (3,)."""
    return round_cone(a, b, r, r)


def euler_rotation(*, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Rotation matrix Rz(yaw) Ry(pitch) Rx(roll) [rad]."""
    cz, sz, cy, sy, cx, sx = (
        np.cos(yaw),
        np.sin(yaw),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(roll),
        np.sin(roll),
    )
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


def ellipsoid(c, radii, rotation=None) -> Sdf:
    """Ellipsoid (centre c, semi-axes radii, local-to-world rotation), near-exact distance bound."""
    c, r = np.asarray(c, float), np.asarray(radii, float)
    rot = np.eye(3) if rotation is None else np.asarray(rotation, float)

    def f(p):
        q = (p - c) @ (rot / r)  # local coordinates over the semi-axes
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
    """``base`` offset by the displacement ``field`` [m] (positive: the surface moves in)."""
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
    grid = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)  # x fastest
    s = sdf(grid)
    border = (
        (gx == axes[0][0])
        | (gx == axes[0][-1])
        | (gy == axes[1][0])
        | (gy == axes[1][-1])
        | (gz == axes[2][0])
        | (gz == axes[2][-1])
    ).ravel()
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
    edges = np.unique(
        np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1),
        axis=0,
    )
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices,) * 2)
    n_parts = connected_components(adj, directed=False)[0]
    return n_parts == 1 and n_vertices - len(edges) + len(faces) == 2


def mesh_sdf(
    sdf: Sdf, lo, hi, spacing: float, name: str, relax_passes: int = 8, max_refinements: int = 6
) -> SurfaceMesh:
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
    edges = np.unique(
        np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0
    )
    adj = sp.coo_matrix(
        (np.ones(2 * len(edges)), (edges.ravel(), edges[:, ::-1].ravel())), shape=(len(v), len(v))
    ).tocsr()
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
