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
iteration, so the final positions satisfy them exactly. The sweeps run as Dr.Jit LLVM kernels
in double precision (:class:`_Kernels`): positions stay Dr.Jit arrays through the iterations,
and per-vertex sums gather over fixed slot lists (no atomics), so a step is bitwise reproducible.
The closest boundary points come from a local kernel per query, and an exact search only for
the few points whose local answer may be wrong (:class:`_BoundaryQuery`).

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
  instead of F17's spatial-hash ray casts, which miss vertices that start inside. F17's ray
  cast knows the side from the crossing; here the side (inside or outside) comes from the
  angle-weighted pseudonormal of the closest point's face, edge or vertex (Baerentzen and
  Aanaes 2005), exact for the closed boundary: the closest face's own normal misjudges points
  beside sharp edges and corners of the shrunken volume as inside, and the collision then
  pulled skin vertices that were clear of the volume down onto those edges (stretching dry,
  freely falling skin by up to 0.1).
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
from functools import cached_property
from typing import ClassVar

import numpy as np
from scipy.spatial import cKDTree

from decaysim.core.config import check_range, validate_ranges
from decaysim.solvers.base import Solver
from decaysim.solvers.jit_arrays import floats, uints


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


def _csr(rows: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Entries of ``rows`` grouped by row: (order, offsets), entry order stable within a row."""
    order = np.argsort(rows, kind="stable")
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))])
    return order, offsets


def _morton_order(points: np.ndarray) -> np.ndarray:
    """Permutation sorting ``points`` (k, 3) along a 3D Morton (Z-order) curve (10 bits per axis)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    cells = ((points - lo) / np.maximum(hi - lo, 1e-300) * 1023.0).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((cells[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


class _Kernels:
    """Dr.Jit LLVM kernels of the skin solve (double precision, deterministic).

    Each constraint writes its impulse on each of its vertices to a slot of its own (a
    permutation scatter); the slots are grouped by vertex, so every per-vertex sum is a loop over
    the vertex's slots in a fixed order, never a floating-point scatter-add, and results are
    bitwise reproducible. Positions stay Dr.Jit arrays through the iterations: one kernel per
    constraint sweep and one per vertex update (``dr.eval``). Internally the vertices are
    renumbered along a Morton curve of the rest skin and the constraints sorted by vertex
    (memory locality, and coherent SIMD lanes in the boundary queries); :meth:`to_dr` and
    :meth:`to_numpy` convert between that order and the mesh order.
    """

    def __init__(self, solver):
        from decaysim.render.backend import drjit

        dr = self.dr = drjit()
        self.Float, self.UInt = dr.llvm.Float64, dr.llvm.UInt32
        n = len(solver.mass)
        self.n = n
        self.perm = _morton_order(solver.body.skin.vertices)      # internal i <- mesh perm[i]
        self.inverse = np.empty_like(self.perm)
        self.inverse[self.perm] = np.arange(n)
        edges, hinges = self.inverse[solver.edges], self.inverse[solver.hinges]
        self.edge_order = np.lexsort((edges.max(axis=1), edges.min(axis=1)))
        self.hinge_order = np.lexsort((hinges[:, 2:].max(axis=1), hinges[:, 2:].min(axis=1)))
        edges, hinges = edges[self.edge_order], hinges[self.hinge_order]
        self.n_edges, self.n_hinges = len(edges), len(hinges)
        self.e = [uints(edges[:, k]) for k in range(2)]
        self.h = [uints(hinges[:, k]) for k in range(4)]
        self.rest_length = floats(solver.rest_length[self.edge_order])
        self.rest_angle = floats(solver.rest_angle[self.hinge_order])
        self.edge_scale = floats(solver._edge_scale[self.edge_order])
        self.hinge_scale = floats(solver._hinge_scale[self.hinge_order])
        self.edge_mass = floats(solver._edge_mass[self.edge_order])
        self.hinge_mass = [floats(solver._hinge_mass[k][self.hinge_order]) for k in range(4)]
        self.inv_mass = floats(solver.inv_mass[self.perm])
        # Per (constraint, role) incidence a slot; slots grouped by vertex.
        self.edge_incidences = self._incidences(edges)
        self.hinge_incidences = self._incidences(hinges)

    def _incidences(self, constraints: np.ndarray):
        """Slots of the (constraint, role) incidences of ``constraints`` (c, r), grouped by vertex.

        Returns ``(slots, start, end)``: ``slots[r]`` (c,) is where constraint j stores its
        impulse on its role-r vertex, and ``start``/``end`` (n,) delimit each vertex's slots.
        """
        order, offsets = _csr(constraints.T.ravel(), self.n)          # role-major entries
        slot = np.empty_like(order)
        slot[order] = np.arange(len(order))
        slots = [uints(row) for row in slot.reshape(constraints.shape[1], -1)]
        return slots, uints(offsets[:-1]), uints(offsets[1:])

    def edge_values(self, a: np.ndarray):
        """Per-edge numpy values (mesh edge order) -> Dr.Jit (internal order)."""
        return floats(a[self.edge_order])

    def hinge_values(self, a: np.ndarray):
        """Per-hinge numpy values (mesh hinge order) -> Dr.Jit (internal order)."""
        return floats(a[self.hinge_order])

    def to_dr(self, a: np.ndarray):
        """(n, 3) numpy in mesh order -> three Dr.Jit component arrays in internal order."""
        a = np.asarray(a, dtype=np.float64)[self.perm]
        return [floats(a[:, k]) for k in range(3)]

    def to_numpy(self, c) -> np.ndarray:
        """Three Dr.Jit component arrays in internal order -> (n, 3) numpy in mesh order."""
        return np.stack([np.array(x, dtype=np.float64) for x in c], axis=1)[self.inverse]

    def _store(self, incidences, impulses) -> list:
        """Three slot buffers holding each role's impulses ``impulses[r]`` (three components over
        the constraints) at that role's slots; the scatters are pending, so they run in the
        constraint kernel (permutation scatters: unique targets, deterministic)."""
        dr, F = self.dr, self.Float
        slots = incidences[0]
        buffers = [dr.empty(F, len(slots) * dr.width(slots[0])) for _ in range(3)]
        for slot, impulse in zip(slots, impulses):
            for buffer, value in zip(buffers, impulse):
                dr.scatter(buffer, value, slot, mode=dr.ReduceMode.Permute)
        return buffers

    def _apply(self, q, incidences, buffers) -> list:
        """``q + W sum(impulses)`` per vertex (lazy): each vertex sums its slots of the evaluated
        ``buffers`` in a fixed order."""
        dr, F = self.dr, self.Float
        _, start, end = incidences

        def body(j, *acc):
            return (j + 1, *(a + dr.gather(F, b, j) for a, b in zip(acc, buffers)))

        zeros = [dr.zeros(F, self.n) for _ in range(3)]
        _, *total = dr.while_loop((self.UInt(start), *zeros), lambda j, *_: j < end, body)
        return [c + self.inv_mass * t for c, t in zip(q, total)]

    def stretch(self, q, lam, alpha):
        """One Jacobi XPBD sweep of the edge-length constraints (6.115): (q, lambda) updated."""
        dr, F = self.dr, self.Float
        d = [dr.gather(F, c, self.e[0]) - dr.gather(F, c, self.e[1]) for c in q]
        length = dr.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        d_lam = self.edge_scale * (-(length - self.rest_length) - alpha * lam) / (self.edge_mass + alpha)
        s = d_lam / dr.maximum(length, 1e-300)
        impulse = [c * s for c in d]
        lam = lam + d_lam
        buffers = self._store(self.edge_incidences, (impulse, [-c for c in impulse]))
        dr.eval(buffers, lam)
        q = self._apply(q, self.edge_incidences, buffers)
        dr.eval(q)
        return q, lam

    def bending(self, q, lam, alpha, contact=None, normal=None, thickness=0.0):
        """One Jacobi XPBD sweep of the dihedral-angle constraints (6.119), then (with ``contact``)
        the collision projection (6.127-6.129) fused into the vertex update: (q, lambda) updated."""
        dr, F = self.dr, self.Float
        x1, x2, x3, x4 = ([dr.gather(F, c, idx) for c in q] for idx in self.h)
        sub = lambda a, b: [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
        dot = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        cross = lambda a, b: [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
        e = sub(x4, x3)
        a13, a14, a23, a24 = sub(x1, x3), sub(x1, x4), sub(x2, x3), sub(x2, x4)
        n1, n2 = cross(a13, a14), cross(a24, a23)
        len_e = dr.sqrt(dot(e, e))
        inv_e = 1.0 / dr.maximum(len_e, 1e-300)
        theta = dr.atan2(dot(cross(n1, n2), e) * inv_e, dot(n1, n2))
        s1 = 1.0 / dr.maximum(dot(n1, n1), 1e-300)
        s2 = 1.0 / dr.maximum(dot(n2, n2), 1e-300)
        m1, m2 = [c * s1 for c in n1], [c * s2 for c in n2]
        f3a, f3b = dot(a14, e) * inv_e, dot(a24, e) * inv_e
        f4a, f4b = dot(a13, e) * inv_e, dot(a23, e) * inv_e
        grad = [[-len_e * c for c in m1], [-len_e * c for c in m2],
                [-(f3a * a + f3b * b) for a, b in zip(m1, m2)],
                [f4a * a + f4b * b for a, b in zip(m1, m2)]]
        t = theta - self.rest_angle + np.pi
        c = t - (2.0 * np.pi) * dr.floor(t * (0.5 / np.pi)) - np.pi
        denominator = alpha
        for k in range(4):
            denominator = denominator + self.hinge_mass[k] * dot(grad[k], grad[k])
        d_lam = self.hinge_scale * (-c - alpha * lam) / dr.maximum(denominator, 1e-300)
        impulse = [[g * d_lam for g in grad[k]] for k in range(4)]
        lam = lam + d_lam
        buffers = self._store(self.hinge_incidences, impulse)
        dr.eval(buffers, lam)
        q = self._apply(q, self.hinge_incidences, buffers)
        if contact is not None:
            q = self.collide(q, contact, normal, thickness, evaluate=False)
        dr.eval(q)
        return q, lam

    def collide(self, q, contact, normal, thickness, evaluate=True):
        """Push vertices deeper than ``thickness`` below their contact plane back to it (6.127)."""
        dr = self.dr
        depth = sum((a - b) * m for a, b, m in zip(q, contact, normal)) + thickness
        push = dr.minimum(depth, 0.0)
        q = [a - push * m for a, m in zip(q, normal)]
        if evaluate:
            dr.eval(q)
        return q


class _BoundaryQuery:
    """Closest points on the deformed volume boundary, one Dr.Jit kernel per query.

    Local search first: each skin vertex tests the faces around its tracking face (those sharing
    a vertex with it, precomputed). Its best point is accepted when it lies inside that patch
    (not on its outer rim, so it is a local minimum of the distance over the whole surface) and
    closer than half the rest separation ``sep`` of the tracking point from the rest of the
    boundary outside its 3-ring (so no other sheet of the surface can be closer). All other
    vertices run the exact search: the boundary faces are sorted along a Morton curve of their
    rest centroids and grouped into clusters of ``CLUSTER`` faces and groups of ``GROUP``
    clusters whose bounding boxes (and each face's) are recomputed per step; a group, cluster or
    face is only examined where its box is closer than the best distance so far (closest point
    on a triangle: Ericson 2005).
    """

    CLUSTER, GROUP = 8, 16

    def __init__(self, kernels: _Kernels, body):
        self.k = kernels
        faces = body.boundary_faces
        self.nodes = np.unique(faces)
        remap = np.full(body.n_nodes, -1, dtype=np.int64)
        remap[self.nodes] = np.arange(len(self.nodes))
        local = remap[faces]
        order = _morton_order(body.tet_nodes[faces].mean(axis=1))
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        self.faces = local[order]
        self.n_faces = len(order)
        self.n_clusters = -(-self.n_faces // self.CLUSTER)
        self.n_groups = -(-self.n_clusters // self.GROUP)
        self.face_index = [uints(self.faces[:, k]) for k in range(3)]
        # Pseudonormal features: the boundary vertices, then the boundary edges (the side of each
        # face opposite its corner k), each with its incident faces and its corner in each face
        # (0-2; 3 for an edge), then an empty feature (a closest point inside a face).
        sides = np.sort(np.stack([self.faces[:, [1, 2]], self.faces[:, [2, 0]], self.faces[:, [0, 1]]], axis=1),
                        axis=2)
        _, face_edges = np.unique(sides.reshape(-1, 2), axis=0, return_inverse=True)
        face_edges = face_edges.reshape(-1, 3)
        self.n_vertices = len(self.nodes)
        self.no_feature = self.n_vertices + int(face_edges.max()) + 1
        self.face_edge = [uints(self.n_vertices + face_edges[:, k]) for k in range(3)]
        incidence = np.arange(3 * self.n_faces)
        f_order, f_offsets = _csr(np.concatenate([self.faces.ravel(), self.n_vertices + face_edges.ravel()]),
                                  self.no_feature + 1)
        self.feature_face = uints(np.concatenate([incidence // 3, incidence // 3])[f_order])
        self.feature_corner = uints(np.concatenate([incidence % 3, np.full(3 * self.n_faces, 3)])[f_order])
        self.feature_start, self.feature_end = uints(f_offsets[:-1]), uints(f_offsets[1:])
        self.cluster_starts = np.arange(0, self.n_faces, self.CLUSTER)
        self.group_starts = np.arange(0, self.n_clusters, self.GROUP)
        # First candidates of each skin vertex (internal order): the faces around its tracking face.
        v_order, v_offsets = _csr(self.faces.ravel(), len(self.nodes))
        ring_faces = v_order // 3                                       # vertex -> incident faces
        corners = self.faces[rank[body.skin_tracking_face[kernels.perm]]]   # (n, 3) local vertices
        counts = (v_offsets[1:] - v_offsets[:-1])[corners]             # (n, 3)
        owner = np.repeat(np.repeat(np.arange(len(corners)), 3), counts.ravel())
        first = v_offsets[:-1][corners].ravel()
        within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts.ravel()) - counts.ravel(), counts.ravel())
        key = np.unique(owner * self.n_faces + ring_faces[np.repeat(first, counts.ravel()) + within])
        cand_owner, cand = key // self.n_faces, key % self.n_faces
        offsets = np.concatenate([[0], np.cumsum(np.bincount(cand_owner, minlength=len(corners)))])
        self.candidates = uints(cand)
        self.cand_start, self.cand_end = uints(offsets[:-1]), uints(offsets[1:])
        # Which corners of each candidate are tracking-face corners (the patch's inner vertices).
        inner = (self.faces[cand][:, :, None] == corners[cand_owner][:, None, :]).any(axis=2)
        self.cand_inner = [floats(inner[:, i]) for i in range(3)]
        self.separation = floats(self._separation(body, corners, rank))

    def _separation(self, body, corners: np.ndarray, rank: np.ndarray) -> np.ndarray:
        """(n_skin,) lower bound [m] on the rest distance of each tracking point (internal order)
        to the boundary faces outside the 3-ring of its tracking face."""
        import scipy.sparse as sp
        from scipy.spatial import cKDTree

        n_faces, n_nodes, n = self.n_faces, len(self.nodes), len(corners)
        incidence = sp.csr_matrix((np.ones(3 * n_faces), (np.repeat(np.arange(n_faces), 3), self.faces.ravel())),
                                  shape=(n_faces, n_nodes))
        adjacency = (incidence.T @ incidence).astype(bool).astype(np.float64)
        seeds = sp.csr_matrix((np.ones(3 * n), (np.repeat(np.arange(n), 3), corners.ravel())), shape=(n, n_nodes))
        ring = ((seeds @ adjacency).astype(bool).astype(np.float64) @ adjacency).astype(bool).astype(np.float64)
        near = (ring @ incidence.T).tocsr()
        near.sort_indices()
        rest = body.tet_nodes[self.nodes][self.faces]
        centroid = rest.mean(axis=1)
        reach = np.linalg.norm(rest - centroid[:, None], axis=2).max()
        tracking = body.tracking_points()[self.k.perm]
        k = min(128, n_faces)
        distance, neighbour = cKDTree(centroid).query(tracking, k=k)
        distance, neighbour = distance.reshape(n, k), neighbour.reshape(n, k)
        keys = np.repeat(np.arange(n), np.diff(near.indptr)) * n_faces + near.indices
        member = np.isin(np.arange(n)[:, None] * n_faces + neighbour, keys)
        bound = np.where(member, np.inf, distance).min(axis=1)
        return np.maximum(np.minimum(bound, distance[:, -1]) - reach, 0.0)

    def prepare(self, nodes: np.ndarray):
        """Per-step data of the deformed boundary (node positions (n, 3) [m])."""
        v = np.ascontiguousarray(nodes[self.nodes], dtype=np.float64)
        a, b, c = (v[self.faces[:, k]] for k in range(3))
        lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
        clo, chi = np.minimum.reduceat(lo, self.cluster_starts), np.maximum.reduceat(hi, self.cluster_starts)
        glo, ghi = np.minimum.reduceat(clo, self.group_starts), np.maximum.reduceat(chi, self.group_starts)
        return [[floats(a[:, axis]) for axis in range(3)] for a in (v, lo, hi, clo, chi, glo, ghi)]

    def _corners(self, vertex, f):
        """Corner positions (3 corners x 3 components) of the boundary faces ``f`` (lazy)."""
        dr, F, U = self.k.dr, self.k.Float, self.k.UInt
        return [[dr.gather(F, c, dr.gather(U, idx, f)) for c in vertex] for idx in self.face_index]

    def _closest(self, p, vertex, f):
        """Squared distance, closest point and its barycentrics on face ``f`` of the points ``p``
        (Ericson 2005, 5.1.5)."""
        dr = self.k.dr
        a, b, c = self._corners(vertex, f)
        ab = [b[i] - a[i] for i in range(3)]
        ac = [c[i] - a[i] for i in range(3)]
        ap, bp, cp = ([p[i] - x[i] for i in range(3)] for x in (a, b, c))
        dot = lambda u, w: u[0] * w[0] + u[1] * w[1] + u[2] * w[2]
        d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        safe = lambda x: dr.select(x != 0.0, x, 1.0)
        inv = 1.0 / safe(va + vb + vc)
        v, w = vb * inv, vc * inv                                              # interior
        t = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
        m = (va <= 0.0) & (d4 - d3 >= 0.0) & (d5 - d6 >= 0.0)                  # edge BC
        v, w = dr.select(m, 1.0 - t, v), dr.select(m, t, w)
        m = (vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0)                            # edge AC
        v, w = dr.select(m, 0.0, v), dr.select(m, d2 / safe(d2 - d6), w)
        m = (d6 >= 0.0) & (d5 <= d6)                                           # vertex C
        v, w = dr.select(m, 0.0, v), dr.select(m, 1.0, w)
        m = (vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0)                            # edge AB
        v, w = dr.select(m, d1 / safe(d1 - d3), v), dr.select(m, 0.0, w)
        m = (d3 >= 0.0) & (d4 <= d3)                                           # vertex B
        v, w = dr.select(m, 1.0, v), dr.select(m, 0.0, w)
        m = (d1 <= 0.0) & (d2 <= 0.0)                                          # vertex A
        v, w = dr.select(m, 0.0, v), dr.select(m, 0.0, w)
        x = [a[i] + v * ab[i] + w * ac[i] for i in range(3)]
        o = [p[i] - x[i] for i in range(3)]
        return dot(o, o), x, (1.0 - v - w, v, w)

    def _local(self, p, vertex):
        """Best point among each vertex's candidate faces: (d2, x0, x1, x2, face) and whether it
        stands (inside the patch and closer than half the separation), evaluated."""
        dr, F, U = self.k.dr, self.k.Float, self.k.UInt

        def body(i, best, x0, x1, x2, face, rim):
            f = dr.gather(U, self.candidates, i)
            d2, x, bary = self._closest(p, vertex, f)
            inner = sum(dr.gather(F, m, i) * b for m, b in zip(self.cand_inner, bary))
            better = d2 < best
            return (i + 1, dr.select(better, d2, best), dr.select(better, x[0], x0), dr.select(better, x[1], x1),
                    dr.select(better, x[2], x2), dr.select(better, f, face), dr.select(better, inner <= 1e-9, rim))

        width = dr.width(p[0])
        state = (dr.full(F, np.inf, width), dr.zeros(F, width), dr.zeros(F, width), dr.zeros(F, width),
                 dr.zeros(U, width), dr.full(dr.llvm.Bool, True, width))
        *state, rim = dr.while_loop((U(self.cand_start), *state), lambda i, *_: i < self.cand_end, body)[1:]
        local = ~rim & (state[0] <= dr.square(0.5 * self.separation))
        dr.eval(state, local)
        return state, local

    def _exact(self, p, prepared, state):
        """Improve ``state`` (d2, x0, x1, x2, face) of the points ``p`` by the exact search over
        the group, cluster and face boxes (lazy)."""
        dr, F, U = self.k.dr, self.k.Float, self.k.UInt
        vertex, flo, fhi, clo, chi, glo, ghi = prepared
        n_faces, cluster, group, n_clusters = self.n_faces, self.CLUSTER, self.GROUP, self.n_clusters

        def box2(lo, hi, index):
            total = F(0.0)
            for axis in range(3):
                g = dr.maximum(dr.maximum(dr.gather(F, lo[axis], index) - p[axis],
                                          p[axis] - dr.gather(F, hi[axis], index)), 0.0)
                total = total + g * g
            return total

        def test(f, best, x0, x1, x2, face):
            d2, x, _ = self._closest(p, vertex, f)
            better = d2 < best
            return (dr.select(better, d2, best), dr.select(better, x[0], x0), dr.select(better, x[1], x1),
                    dr.select(better, x[2], x2), dr.select(better, f, face))

        def faces(j, end, *state):
            def body(j, *state):
                hit = box2(flo, fhi, j) < state[0]
                state = dr.if_stmt((j, *state), hit, lambda j, *s: test(j, *s), lambda j, *s: s)
                return (j + 1, *state)
            return dr.while_loop((j, *state), lambda j, *_: j < end, body)[1:]

        def clusters(c, end, *state):
            def body(c, *state):
                start = c * cluster
                stop = dr.minimum(start + cluster, n_faces)
                j = dr.select(box2(clo, chi, c) < state[0], start, stop)
                return (c + 1, *faces(j, stop, *state))
            return dr.while_loop((c, *state), lambda c, *_: c < end, body)[1:]

        def groups(g, *state):
            start = g * group
            stop = dr.minimum(start + group, n_clusters)
            c = dr.select(box2(glo, ghi, g) < state[0], start, stop)
            return (g + 1, *clusters(c, stop, *state))

        return dr.while_loop((U(0), *state), lambda g, *_: g < self.n_groups, groups)[1:]

    def _pseudonormal(self, p, vertex, face, face_normal):
        """Angle-weighted pseudonormal (Baerentzen and Aanaes 2005) [1] (not unit) at the closest
        point of the points ``p`` on their closest faces ``face`` (lazy): ``face_normal`` inside
        the face, the sum of the incident face normals on an edge, and their sum weighted by the
        corner angles [rad] at a vertex. Its sign against the offset from the closest point is
        the exact inside/outside test of a closed surface; a single face's normal misjudges
        points near sharp edges and corners (where the adjacent normals point apart)."""
        dr, F, U = self.k.dr, self.k.Float, self.k.UInt
        *_, bary = self._closest(p, vertex, face)
        zero = [w <= 1e-12 for w in bary]
        feature = dr.full(U, self.no_feature, dr.width(face))
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            feature = dr.select(zero[k] & ~zero[i] & ~zero[j], dr.gather(U, self.face_edge[k], face), feature)
            feature = dr.select(zero[i] & zero[j], dr.gather(U, self.face_index[k], face), feature)

        def body(m, *acc):
            f, corner = dr.gather(U, self.feature_face, m), dr.gather(U, self.feature_corner, m)
            a, b, c = self._corners(vertex, f)
            pick = lambda x1, x2, x0: [dr.select(corner == 1, u, dr.select(corner == 2, w, z))
                                       for u, w, z in zip(x1, x2, x0)]
            at, after, before = pick(b, c, a), pick(c, a, b), pick(a, b, c)
            ab = [b[i] - a[i] for i in range(3)]
            ac = [c[i] - a[i] for i in range(3)]
            n = [ab[1] * ac[2] - ab[2] * ac[1], ab[2] * ac[0] - ab[0] * ac[2], ab[0] * ac[1] - ab[1] * ac[0]]
            twice_area = dr.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
            cosine = sum((u - x) * (w - x) for u, w, x in zip(after, before, at))
            weight = dr.select(corner == 3, 1.0, dr.atan2(twice_area, cosine))
            scale = weight / dr.maximum(twice_area, 1e-300)
            return (m + 1, *(s + u * scale for s, u in zip(acc, n)))

        start, end = dr.gather(U, self.feature_start, feature), dr.gather(U, self.feature_end, feature)
        _, *pseudo = dr.while_loop((start, *(dr.zeros(F, dr.width(face)) for _ in range(3))),
                                   lambda m, *_: m < end, body)
        in_face = feature == self.no_feature
        return [dr.select(in_face, u, s) for u, s in zip(face_normal, pseudo)]

    def query(self, p, prepared):
        """Closest boundary points and contact normals (see :meth:`SkinSolver.closest_boundary`)
        of the points ``p`` (three Dr.Jit component arrays, internal order), evaluated.

        The exact search runs only on the points whose local answer does not stand, compacted
        (so they share SIMD packets instead of each holding up its own)."""
        dr, F = self.k.dr, self.k.Float
        vertex = prepared[0]
        state, local = self._local(p, vertex)
        far = dr.compress(~local)
        if dr.width(far) > 0:
            exact = self._exact([dr.gather(F, c, far) for c in p], prepared,
                                [dr.gather(type(s), s, far) for s in state])
            for target, value in zip(state, exact):
                dr.scatter(target, value, far)
        best, x0, x1, x2, face = state
        a, b, c = self._corners(vertex, face)
        ab = [b[i] - a[i] for i in range(3)]
        ac = [c[i] - a[i] for i in range(3)]
        nrm = [ab[1] * ac[2] - ab[2] * ac[1], ab[2] * ac[0] - ab[0] * ac[2], ab[0] * ac[1] - ab[1] * ac[0]]
        inv = 1.0 / dr.maximum(dr.sqrt(nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]), 1e-300)
        nrm = [u * inv for u in nrm]
        x = [x0, x1, x2]
        offset = [p[i] - x[i] for i in range(3)]
        distance = dr.sqrt(best)
        pseudo = self._pseudonormal(p, vertex, face, nrm)
        side = dr.select(offset[0] * pseudo[0] + offset[1] * pseudo[1] + offset[2] * pseudo[2] < 0.0, -1.0, 1.0)
        away = distance > 1e-12
        scale = side / dr.select(away, distance, 1.0)
        nrm = [dr.select(away, o * scale, u) for o, u in zip(offset, nrm)]
        dr.eval(x, nrm)
        return x, nrm


class SkinSolver(Solver):
    """XPBD skin over the deforming volume (F17 6.6, Alg. 3-4; Macklin et al. 2016).

    Reads ``state.node_position`` (n, 3) [m], ``state.node_moisture`` (n,) [1],
    ``state.skin_vertex_position`` (n_skin, 3) [m] and ``state.skin_vertex_velocity``
    (n_skin, 3) [m/s]; writes the skin position and velocity. Gravity comes from the
    conditions (:attr:`Conditions.gravity_body`, Alg. 3 line 6). All constraint data (edges,
    hinges, rest lengths and angles, masses) are computed here from the rest skin, so a resumed
    run steps exactly like an uninterrupted one.

    Args:
        body: the :class:`~decaysim.body.LayeredBody`.
        params: :class:`SkinParams`.
    """

    reads = ("node_position", "node_moisture", "skin_vertex_position", "skin_vertex_velocity")
    writes = ("skin_vertex_position", "skin_vertex_velocity")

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
        self._hinge_mass = self.inv_mass[self.hinges.T]
        self._edge_mass = self.inv_mass[self.edges].sum(axis=1)
        self._boundary = body.boundary_faces

    @cached_property
    def _kernels(self) -> _Kernels:
        """Dr.Jit constraint data (built on first use)."""
        return _Kernels(self)

    @cached_property
    def _boundary_query(self) -> _BoundaryQuery:
        """Closest-point structure of the volume boundary (built on first use)."""
        return _BoundaryQuery(self._kernels, self.body)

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
        """Closest points (k, 3) [m] on the deformed volume boundary and contact normals (k, 3)
        of the skin vertices at ``points`` (n_skin, 3) (each searched from its tracking face).

        The normal is ``n'`` of 6.128 (erratum: a unit vector): the direction from the closest
        point to the point, flipped to the outside by the pseudonormal of the closest point's
        face, edge or vertex (F17 6.6.2 collision constraints; Baerentzen and Aanaes 2005), so
        the signed distance along it [m] is the exact signed distance also where the closest
        point lies on an edge or vertex; the face normal where the point is on the surface. The
        closest point is exact (a bounding-box hierarchy over the boundary faces, see
        :class:`_BoundaryQuery`).
        """
        k = self._kernels
        query = self._boundary_query
        closest, normal = query.query(k.to_dr(np.asarray(points, dtype=np.float64)), query.prepare(nodes))
        return k.to_numpy(closest), k.to_numpy(normal)

    # ----------------------------------------------------------------- step
    def step(self, state, dt: float) -> None:
        """Run ``substeps`` PBD steps (F17 Alg. 3) toward the current volume shape.

        The skin is quasi-static over the process step ``dt`` [s] and advances in its own
        pseudo time (``params.time_step``).
        """
        self.require(state, *self.reads)
        p = self.params
        h = p.time_step
        nodes = state.node_position
        moisture = self.skin_moisture(state)
        k_track = p.tracking_stiffness_at(moisture)
        radius = (1.0 - k_track) * p.max_radius + self.rest_tracking_distance
        target = self.tracking_points(state)
        edge_moisture = 0.5 * (moisture[self.edges[:, 0]] + moisture[self.edges[:, 1]])
        hinge_moisture = 0.5 * (moisture[self.hinges[:, 2]] + moisture[self.hinges[:, 3]])
        stretch_alpha = p.compliance_at(edge_moisture, p.stretch_compliance_wet, p.stretch_compliance_dry) / h ** 2
        bend_alpha = p.compliance_at(hinge_moisture, p.bend_compliance_wet, p.bend_compliance_dry) / h ** 2
        gravity = self.conditions.gravity_body
        k, query = self._kernels, self._boundary_query
        dr = k.dr
        stretch_alpha, bend_alpha = k.edge_values(stretch_alpha), k.hinge_values(bend_alpha)
        boundary = query.prepare(nodes)
        x = state.skin_vertex_position.copy()
        v = state.skin_vertex_velocity.copy()
        for _ in range(int(p.substeps)):
            v += h * (gravity + self.pull_acceleration(x, target, radius, k_track))   # lines 6-7
            v = self.damp_velocities(x, v)                                              # line 8
            predicted = x + h * v                                                       # line 11
            q = k.to_dr(predicted)
            contact, normal = query.query(q, boundary)                                  # line 14
            pairs = self.self_contacts(predicted)
            lam_s, lam_b = dr.zeros(k.Float, len(self.edges)), dr.zeros(k.Float, len(self.hinges))
            for _ in range(int(p.iterations)):                                          # line 16
                q, lam_s = k.stretch(q, lam_s, stretch_alpha)
                if len(pairs) == 0:   # bending and collision in one vertex update
                    q, lam_b = k.bending(q, lam_b, bend_alpha, contact, normal, p.thickness)
                else:
                    q, lam_b = k.bending(q, lam_b, bend_alpha)
                    qn = k.to_numpy(q).T.copy()
                    self._project_self(qn, pairs)
                    q = k.collide(k.to_dr(qn.T), contact, normal, p.thickness)
            # The contact planes of the prediction go stale where the solve moved a vertex:
            # project once more against the closest boundary points of the solved positions.
            contact, normal = query.query(q, boundary)
            q = k.collide(q, contact, normal, p.thickness)
            q, contact, normal = k.to_numpy(q), k.to_numpy(contact), k.to_numpy(normal)
            v = (q - x) / h                                                             # line 20
            inward = np.einsum("ij,ij->i", v, normal)
            touching = np.einsum("ij,ij->i", q - contact, normal) <= -p.thickness * (1.0 - 1e-9)
            v -= np.where(touching & (inward < 0.0), inward, 0.0)[:, None] * normal      # line 23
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
        mr = r * m[:, None]
        moment = mr.T @ v                                 # sum_i m_i r_i v_i^T
        angular = np.array([moment[1, 2] - moment[2, 1], moment[2, 0] - moment[0, 2],
                            moment[0, 1] - moment[1, 0]])  # sum_i m_i r_i x v_i
        second = mr.T @ r                                 # sum_i m_i r_i r_i^T
        inertia = np.trace(second) * np.eye(3) - second
        wx, wy, wz = np.linalg.lstsq(inertia, angular, rcond=None)[0]
        spin = np.array([[0.0, wz, -wy], [-wz, 0.0, wx], [wy, -wx, 0.0]])   # r @ spin = omega x r
        return v + self.params.damping * (v_cm + r @ spin - v)

    # ----------------------------------------------------------------- constraints
    # ----------------------------------------------------------------- self-collision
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
