"""Skin dynamics over the shrinking volume: position based dynamics (F17 6.6, DESIGN 3.2).

The skin triangle mesh is a cloth-like particle system (F17 Alg. 3) with stretch (6.115-6.118),
dihedral bending (6.119), collision against the deforming tet boundary with thickness ``h``
(6.127-6.129) and tracking pull forces toward the boundary (6.130-6.133), with Mueller et al.
(2007) damping (F17 Alg. 4), moisture-dependent tracking stiffness (skin slippage, 6.134) and
moisture-dependent stiffening (F17 6.6.4). Constraints are solved as XPBD (Macklin, Mueller and
Chentanez 2016, "XPBD: position-based simulation of compliant constrained dynamics"): each
constraint carries a compliance ``alpha`` [units of C^2 / J] and a multiplier ``lambda``, so its
stiffness does not depend on the iteration count (F17's ``k' = 1 - (1 - k_s)^(1/n_s)`` does).

Solver layout (vectorised, no Python loop over constraints or vertices): per iteration the
stretch constraints, then the bending constraints, are each projected as one Jacobi sweep
(block Gauss-Seidel between constraint kinds); each constraint's multiplier step is relaxed by
``relaxation / c_j``, ``c_j`` the largest number of constraints of its kind at one of its
vertices, so positions and multipliers stay consistent (``x = p + W grad C^T lambda``) and the
sweep converges. The collisions (one per vertex, no conflicts) are projected last in each
iteration, so the final positions satisfy them exactly.

Deviations from F17, each for a stated reason:

* XPBD compliance instead of PBD stiffness (DESIGN 3.2): iteration-count independent.
* Bending uses the signed dihedral angle ``theta = atan2((n1 x n2) . e, n1 . n2)`` and its
  closed-form gradient (Bridson, Marino and Fedkiw 2003) instead of ``arccos(n1 . n2)`` and
  6.122-6.126: ``arccos`` loses the fold direction (a fold up and a fold down look alike) and
  its gradient is singular for flat hinges, the rest state of most of the skin.
* Collision (6.127, erratum in 6.128: ``n'`` is the unit normal, no factor ``h``) and F17's
  one-sided attachment (the outward case of the tracking constraint, Fig. 44 right) are one
  constraint: a skin vertex may sink at most ``h`` into the volume, ``(p - c) . n >= -h`` with
  ``c`` the closest boundary point of the predicted position and ``n`` that face's unit
  normal. Contacts are generated once per PBD step (Alg. 3 line 14) by a closest-point query
  instead of F17's spatial-hash ray casts, which miss vertices that start inside.
* The tracking radius adds the rest distance ``l_i`` of vertex and tracking point (F17 stores
  it, 6.6.3, but 6.130 omits it): ``r_j = (1 - k_j) r_max + l_i``, so the rest skin feels no pull.
* The pull force of 6.133 is a length; here it is an acceleration
  ``f = k_j kappa (|t - p| - r_j) (t - p)/|t - p|`` with ``kappa`` [1/s^2], added as
  ``v += dt f`` (Alg. 3 line 7), so it is dimensionally consistent and independent of ``dt``.
* 6.134 corrected (DESIGN 3.2): ``k = k_t`` for ``m >= tau_d``,
  ``k_t (m - tau_n)/(tau_d - tau_n)`` for ``tau_n <= m < tau_d``, 0 below ``tau_n``.
* Stiffening: the stretch and bending compliances go log-linearly from their wet values
  (moisture 1) to their dry values (moisture 0); F17 6.6.4 describes the effect but no law.
* Time: the skin is quasi-static over the days-long process step, so each :meth:`step` runs
  ``substeps`` PBD steps of the pseudo time step ``time_step`` (F17 runs one PBD step per
  process step as well); velocities are in that pseudo time.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..config import check_range, validate_ranges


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
        gravity: magnitude of gravity along the world -z axis [m/s^2] (Alg. 3 line 6).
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
    gravity: float = 9.81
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
        "gravity": (0.0, 100.0, "m/s^2", True),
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
        """Compliance [units of ``wet``] at moisture [1]: log-linear from ``dry`` (0) to ``wet`` (1)."""
        m = np.clip(np.asarray(moisture, dtype=np.float64), 0.0, 1.0)
        if wet <= 0.0 or dry <= 0.0:   # a rigid end: interpolate linearly instead
            return dry + (wet - dry) * m
        return dry * (wet / dry) ** m


def skin_hinges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges and bending hinges of a triangle mesh.

    Returns ``edges`` (E, 2), each undirected edge once, and ``hinges`` (B, 4): for each interior
    edge ``(i, j)`` with the faces ``(i, j, k)`` and ``(j, i, l)``, the row ``(k, l, i, j)``
    (opposite vertices first, the shared edge last, as in Bridson et al. 2003).
    """
    half = np.stack([faces[:, [0, 1, 2]], faces[:, [1, 2, 0]], faces[:, [2, 0, 1]]], axis=1).reshape(-1, 3)
    key = np.sort(half[:, :2], axis=1)
    _, first, inverse, counts = np.unique(key, axis=0, return_index=True, return_inverse=True,
                                          return_counts=True)
    inverse = inverse.ravel()
    edges = key[first]
    order = np.argsort(inverse, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    shared = counts == 2
    a, b = half[order[starts[shared]]], half[order[starts[shared] + 1]]
    return edges, np.stack([a[:, 2], b[:, 2], a[:, 0], a[:, 1]], axis=1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (3, k) component arrays (faster than ``np.cross``)."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Column-wise dot products of (3, k) component arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def dihedral_angle(p: np.ndarray, hinges: np.ndarray, with_gradient: bool = False):
    """Signed dihedral angles theta (B,) [rad] of ``hinges`` (rows ``k, l, i, j``).

    ``p`` holds the positions as components, (3, n) [m]. ``theta`` is 0 for a flat hinge and
    positive where the surface bends away from its normals (convex, as everywhere on a convex
    closed surface). With ``with_gradient``, also the (4, 3, B) gradient d theta / d p of the
    four vertices [1/m] (Bridson, Marino and Fedkiw 2003, their bending directions u1..u4).
    """
    x1, x2, x3, x4 = (p[:, hinges[:, k]] for k in range(4))
    e = x4 - x3
    n1 = _cross(x1 - x3, x1 - x4)
    n2 = _cross(x2 - x4, x2 - x3)
    len_e = np.sqrt(_dot(e, e))
    inv_e = 1.0 / np.maximum(len_e, 1e-300)
    theta = np.arctan2(_dot(_cross(n1, n2), e) * inv_e, _dot(n1, n2))
    if not with_gradient:
        return theta
    m1 = n1 / np.maximum(_dot(n1, n1), 1e-300)
    m2 = n2 / np.maximum(_dot(n2, n2), 1e-300)
    u3 = _dot(x1 - x4, e) * inv_e * m1 + _dot(x2 - x4, e) * inv_e * m2
    u4 = -_dot(x1 - x3, e) * inv_e * m1 - _dot(x2 - x3, e) * inv_e * m2
    return theta, np.stack([-len_e * m1, -len_e * m2, -u3, -u4])


def face_normals(p: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals of ``faces`` at positions ``p``."""
    n = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _scatter(rows: np.ndarray, n: int) -> sp.csr_matrix:
    """(n, len(rows)) 0/1 matrix summing per-entry vectors into their vertices."""
    return sp.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(n, len(rows)))


def _apply(matrix: sp.csr_matrix, components: np.ndarray) -> np.ndarray:
    """``matrix`` applied to each row of (3, k) ``components`` (faster than one 3-column product)."""
    return np.stack([matrix @ c for c in components])


class SkinSolver:
    """XPBD skin over the deforming volume (F17 6.6, Alg. 3-4; Macklin et al. 2016).

    Reads ``state.node_position`` (n, 3) [m], ``state.node_moisture`` (n,) [1],
    ``state.skin_vertex_position`` (n_skin, 3) [m], ``state.skin_vertex_velocity``
    (n_skin, 3) [m/s] and ``state.body_orientation`` (gravity direction); writes the skin
    position and velocity. Does not advance ``state.time``. All constraint data (edges, hinges,
    rest lengths and angles, masses) are computed here from the rest skin, so a resumed run
    steps exactly like an uninterrupted one.

    Args:
        body: the :class:`~decaysim.body.LayeredBody`.
        params: :class:`SkinParams`.
    """

    def __init__(self, body, *, params: SkinParams | None = None):
        self.body = body
        self.params = params or SkinParams()
        rest = body.skin.vertices
        faces = body.skin.faces
        n = len(rest)
        self.edges, self.hinges = skin_hinges(faces)
        self.rest_length = np.linalg.norm(rest[self.edges[:, 0]] - rest[self.edges[:, 1]], axis=1)
        self.rest_angle = dihedral_angle(rest.T, self.hinges)
        areas = body.skin.face_areas()
        self.mass = self.params.areal_density * np.bincount(faces.ravel(), np.repeat(areas / 3.0, 3), n)
        self.inv_mass = 1.0 / self.mass
        self.rest_tracking_distance = np.linalg.norm(body.tracking_points() - rest, axis=1)
        # Jacobi relaxation per constraint: omega over the largest constraint count at a vertex.
        omega = self.params.relaxation
        self._edge_scale = omega / np.bincount(self.edges.ravel(), minlength=n)[self.edges].max(axis=1)
        self._hinge_scale = omega / np.bincount(self.hinges.ravel(), minlength=n)[self.hinges].max(axis=1)
        self._edge_sum = _scatter(self.edges[:, 0], n) - _scatter(self.edges[:, 1], n)
        self._hinge_sum = _scatter(self.hinges.T.ravel(), n)   # rows: vertex k of all hinges, k = 0..3
        self._hinge_mass = self.inv_mass[self.hinges.T]
        self._edge_mass = self.inv_mass[self.edges].sum(axis=1)
        self._boundary = body.boundary_faces

    # ----------------------------------------------------------------- state
    def initialise(self, state) -> None:
        """The rest skin at rest: positions from the skin mesh, zero velocities (if unset)."""
        if state.skin_vertex_position is None:
            state.skin_vertex_position = self.body.skin.vertices.copy()
        if state.skin_vertex_velocity is None:
            state.skin_vertex_velocity = np.zeros_like(self.body.skin.vertices)

    def skin_moisture(self, state) -> np.ndarray:
        """(n_skin,) moisture [1] at the skin's tracking points."""
        return self.body.node_to_skin @ state.node_moisture

    def tracking_points(self, state) -> np.ndarray:
        """(n_skin, 3) tracking points on the deformed boundary [m]."""
        return self.body.tracking_points(state.node_position)

    def closest_boundary(self, points: np.ndarray, nodes: np.ndarray):
        """Closest points (k, 3) [m] on the deformed volume boundary and contact normals (k, 3).

        The normal is ``n'`` of 6.128 (erratum: a unit vector): the direction from the closest
        point to the point, flipped to the outside by the closest face's normal, so the signed
        distance along it is the true distance also where the closest point lies on an edge;
        the face normal where the point is on the surface.
        """
        import igl

        _, face, closest = igl.point_mesh_squared_distance(points, nodes, self._boundary)
        normal = face_normals(nodes, self._boundary[face])
        offset = points - closest
        distance = np.linalg.norm(offset, axis=1)
        side = np.where(np.einsum("ij,ij->i", offset, normal) < 0.0, -1.0, 1.0)
        away = distance > 1e-12
        normal[away] = offset[away] * (side[away] / distance[away])[:, None]
        return closest, normal

    # ----------------------------------------------------------------- step
    def step(self, state, dt: float | None = None) -> None:
        """Run ``substeps`` PBD steps (F17 Alg. 3) toward the current volume shape.

        ``dt`` (the process step [s]) is accepted for the common solver interface; the skin is
        quasi-static over it and advances in its own pseudo time (``params.time_step``).
        """
        for name in ("node_position", "node_moisture", "skin_vertex_position", "skin_vertex_velocity"):
            if getattr(state, name) is None:
                raise ValueError(f"state has no {name}: initialise the volume, moisture and skin first")
        p = self.params
        h = p.time_step
        nodes = state.node_position
        moisture = self.skin_moisture(state)
        k_track = p.tracking_stiffness_at(moisture)
        radius = (1.0 - k_track) * p.max_radius + self.rest_tracking_distance
        target = self.tracking_points(state)
        edge_moisture = moisture[self.edges].mean(axis=1)
        hinge_moisture = moisture[self.hinges[:, 2:]].mean(axis=1)
        stretch_alpha = p.compliance_at(edge_moisture, p.stretch_compliance_wet, p.stretch_compliance_dry) / h ** 2
        bend_alpha = p.compliance_at(hinge_moisture, p.bend_compliance_wet, p.bend_compliance_dry) / h ** 2
        orientation = np.eye(3) if state.body_orientation is None else state.body_orientation
        gravity = orientation.T @ np.array([0.0, 0.0, -p.gravity])
        x = state.skin_vertex_position.copy()
        v = state.skin_vertex_velocity.copy()
        for _ in range(int(p.substeps)):
            v += h * (gravity + self.pull_acceleration(x, target, radius, k_track))   # lines 6-7
            v = self.damp_velocities(x, v)                                              # line 8
            predicted = x + h * v                                                       # line 11
            contact, normal = self.closest_boundary(predicted, nodes)                   # line 14
            pairs = self.self_contacts(predicted)
            q, contact, normal = predicted.T.copy(), contact.T.copy(), normal.T.copy()  # (3, n)
            lam_s, lam_b = np.zeros(len(self.edges)), np.zeros(len(self.hinges))
            for _ in range(int(p.iterations)):                                          # line 16
                lam_s += self._project_stretch(q, lam_s, stretch_alpha)
                lam_b += self._project_bending(q, lam_b, bend_alpha)
                self._project_self(q, pairs)
                self._project_collision(q, contact, normal)
            # The contact planes of the prediction go stale where the solve moved a vertex:
            # project once more against the closest boundary points of the solved positions.
            contact, normal = (a.T.copy() for a in self.closest_boundary(q.T, nodes))
            self._project_collision(q, contact, normal)
            q = q.T
            v = (q - x) / h                                                             # line 20
            inward = _dot(v.T, normal)
            touching = _dot(q.T - contact, normal) <= -p.thickness * (1.0 - 1e-9)
            v -= (np.where(touching & (inward < 0.0), inward, 0.0) * normal).T          # line 23
            x = q
        state.skin_vertex_position = np.ascontiguousarray(x)
        state.skin_vertex_velocity = np.ascontiguousarray(v)

    # ----------------------------------------------------------------- forces
    def pull_acceleration(self, x: np.ndarray, target: np.ndarray, radius: np.ndarray,
                          k_track: np.ndarray) -> np.ndarray:
        """(n_skin, 3) tracking pull [m/s^2] toward the tracking points beyond ``radius`` (6.130-6.133)."""
        d = target - x
        length = np.linalg.norm(d, axis=1)
        excess = np.maximum(length - radius, 0.0)
        return d * (self.params.pull_strength * k_track * excess / np.maximum(length, 1e-300))[:, None]

    def damp_velocities(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Velocities damped toward the rigid motion of the skin (Mueller et al. 2007, F17 Alg. 4)."""
        m = self.mass
        total = m.sum()
        x_cm = m @ x / total
        v_cm = m @ v / total
        r = x - x_cm
        angular = np.cross(r, v * m[:, None]).sum(axis=0)
        inertia = (m @ np.einsum("ij,ij->i", r, r)) * np.eye(3) - (r * m[:, None]).T @ r
        omega = np.linalg.lstsq(inertia, angular, rcond=None)[0]
        return v + self.params.damping * (v_cm + np.cross(omega, r) - v)

    # ----------------------------------------------------------------- constraints
    # The projections work on component arrays q (3, n_skin) [m], updated in place.
    def _project_stretch(self, q: np.ndarray, lam: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """One Jacobi XPBD sweep of the edge-length constraints (6.115); returns d lambda."""
        d = q[:, self.edges[:, 0]] - q[:, self.edges[:, 1]]
        length = np.sqrt(_dot(d, d))
        c = length - self.rest_length
        d_lam = self._edge_scale * (-c - alpha * lam) / (self._edge_mass + alpha)
        impulse = d * (d_lam / np.maximum(length, 1e-300))
        q += self.inv_mass * _apply(self._edge_sum, impulse)
        return d_lam

    def _project_bending(self, q: np.ndarray, lam: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """One Jacobi XPBD sweep of the dihedral-angle constraints (6.119); returns d lambda."""
        theta, grad = dihedral_angle(q, self.hinges, with_gradient=True)
        c = np.mod(theta - self.rest_angle + np.pi, 2.0 * np.pi) - np.pi
        denominator = (self._hinge_mass * (grad * grad).sum(axis=1)).sum(axis=0) + alpha
        d_lam = self._hinge_scale * (-c - alpha * lam) / np.maximum(denominator, 1e-300)
        impulse = (grad * d_lam).transpose(1, 0, 2).reshape(3, -1)
        q += self.inv_mass * _apply(self._hinge_sum, impulse)
        return d_lam

    def _project_collision(self, q: np.ndarray, contact: np.ndarray, normal: np.ndarray) -> None:
        """Push vertices deeper than ``h`` below their contact plane back to ``-h`` (6.127-6.129)."""
        depth = _dot(q - contact, normal) + self.params.thickness
        q -= np.minimum(depth, 0.0) * normal

    def self_contacts(self, points: np.ndarray) -> np.ndarray:
        """(k, 2) vertex pairs of ``points`` (n_skin, 3) closer than ``self_distance`` that are
        farther apart at rest."""
        r = self.params.self_distance
        if r <= 0.0:
            return np.zeros((0, 2), dtype=np.int64)
        pairs = cKDTree(points).query_pairs(r, output_type="ndarray")
        rest = self.body.skin.vertices
        far = np.linalg.norm(rest[pairs[:, 0]] - rest[pairs[:, 1]], axis=1) > 2.0 * r
        return pairs[far]

    def _project_self(self, q: np.ndarray, pairs: np.ndarray) -> None:
        """Separate self-contact pairs to ``self_distance`` (Jacobi, averaged per vertex)."""
        if len(pairs) == 0:
            return
        n = q.shape[1]
        d = q[:, pairs[:, 0]] - q[:, pairs[:, 1]]
        length = np.sqrt(_dot(d, d))
        w = self.inv_mass[pairs]
        s = np.minimum(length - self.params.self_distance, 0.0) / (w.sum(axis=1) * np.maximum(length, 1e-300))
        count = np.maximum(np.bincount(pairs.ravel(), minlength=n), 1)
        step = d * s
        for axis in range(3):
            q[axis] += (np.bincount(pairs[:, 1], w[:, 1] * step[axis], n)
                        - np.bincount(pairs[:, 0], w[:, 0] * step[axis], n)) / count

    # ----------------------------------------------------------------- measures
    def edge_strain(self, positions: np.ndarray) -> np.ndarray:
        """(E,) edge strains |x_i - x_j| / l_0 - 1 [1]."""
        d = positions[self.edges[:, 0]] - positions[self.edges[:, 1]]
        return np.linalg.norm(d, axis=1) / self.rest_length - 1.0
