"""Livor mortis on the layered body: blood pooling, oxygen loss, blanching, fixation (F17 5.3).

The tet edges between flesh nodes act as the vascular network. Each flesh node has a blood
capacity ``c`` (F17 5.1), mobile haemoglobin ``h`` that sinks along the edges under gravity
(5.3-5.5) and is pressed out of loaded nodes (5.9-5.10), fixed haemoglobin ``f`` that leaks into
the tissue once the vessels break down (5.11-5.14) and an oxygen tension that falls with time
(Kelman 1966 dissociation curve, 5.6-5.8). Skin colour inputs follow F17 5.15.

Every transfer uses one vectorised kernel (:func:`_transfer`): sparse matrix-vector products over
the edge network, limited per receiver by its free space, so haemoglobin is conserved to
rounding and ``0 <= h``, ``h + f <= c`` hold after every step.

Deviations from F17 (each one where it is implemented): the free space of 5.9 (sign of its min
term), the leak of 5.12 (DESIGN 3.1 erratum), a rate-limited ``min(dt lambda c, h)`` instead of
``dt min(lambda c, h)`` in 5.4/5.13, dimensionless leak weights in 5.14, an oxygen tension that
can only fall (5.7 alone creates oxygen in pooling nodes), per-receiver capacity limits (F17 lets
several senders overfill a node), and a per-texel pressure mask (F17 7.2.1 future work).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.sparse as sp
from scipy.sparse._sparsetools import csr_matvec as _csr_matvec

from decaysim.io.files import write_exr
from decaysim.core.config import check_range, validate_ranges

# Kelman (1966) oxygen dissociation coefficients a1..a7 for p in mmHg (DESIGN 3.1).
KELMAN_COEFFICIENTS = (-8.5322289e3, 2.1214010e3, -6.7073989e1, 9.3596087e5, -3.1346258e4,
                       2.3961674e3, -6.7104406e1)


def kelman_saturation(pressure) -> np.ndarray:
    """Oxygen saturation [1] of haemoglobin at oxygen partial pressure ``pressure`` [mmHg].

    Kelman's rational fit (F17 5.6); it dips below zero under about 4 mmHg, so the result is
    clamped to [0, 1].
    """
    p = np.asarray(pressure, dtype=np.float64)
    a1, a2, a3, a4, a5, a6, a7 = KELMAN_COEFFICIENTS
    num = p * (a1 + p * (a2 + p * (a3 + p)))
    den = a4 + p * (a5 + p * (a6 + p * (a7 + p)))
    return np.clip(num / den, 0.0, 1.0)


# --------------------------------------------------------------------------- parameters

MINUTE = 60.0
# Excess over the available capacity below this share of c is rounding, not pressure [1].
EXCESS_TOLERANCE = 1e-12
# Self weight of a transfer that keeps nothing at the sender: it only changes the share of a
# node whose receivers have (almost) no space, so that such a node sends nothing [1].
NO_SELF_WEIGHT = 1e-300
# Edges pressed-out blood may travel through full nodes within one step.
PRESS_HOPS = 32
HOUR = 3600.0


@dataclass(frozen=True)
class LivorParams:
    """Blood dynamics parameters (F17 Table 5.1, converted to seconds; validated on creation).

    The Table 5.1 ranges are the validation ranges; out-of-range values raise ValueError naming
    the parameter, the value and the range. With the defaults full fixation and deoxygenation
    take about 11 h, i.e. about 2000 steps of 1/3 min, as in F17 5.5.

    Attributes:
        total_blood: b, total blood in the body part [ml]; Table 5.1 [1e3, 1e8], 5000.
        time_step: default step for :meth:`LivorMortis.advance` [s]; Table 5.1 [1e-4, 1] min,
            1/3 min.
        transport_rate: lambda_h, share of a node's capacity that may leave it per time
            [1/s]; Table 5.1 [1e-6, 0.99] per min (F17 prints "m/min"; it is a rate). F17 uses
            0.08 per min, which makes livor visible (dE00 > 3 on the dependent skin) 2 min after
            death on the ``test`` arm; the default 0.0025 per min is calibrated to the forensic
            onset (visible after 20 min - 2 h, shifting until about 6 h; Madea 2016), see
            ``validation/livor_forensic.toml``. Pooling is per edge hop, so it also depends on
            the tet spacing.
        oxygen_decline_rate: lambda_o, decline of the oxygen tension rho [mmHg/s]; Table 5.1
            [1e-10, 1e-3] with value 1e-6. F17 prints the unit mmHg/min, but then rho would fall
            by 7e-4 mmHg in the 11 h in which F17 reports complete deoxygenation; read per
            millisecond it falls by the 40 mmHg of venous blood in 11 h. The range is therefore
            taken per millisecond: [1e-7, 1] mmHg/s, default 1e-3 mmHg/s.
        initial_oxygen_tension: rho(0) [mmHg]; default 40 (mixed venous blood), range (0, 200].
        haematocrit: share of blood that is haemoglobin at death, h(0) = haematocrit c (F17 5.2)
            [1]; default 0.45, range (0, 1].
        fixation_onset: time after death when the vessels start to leak [s]; default 6 h
            (livor shifts completely until about 6 h and is fixed after 8-12 h), range
            [0, 7 days].
        fixation_rate: lambda_f, share of a node's capacity fixed per time once fixation has
            begun [1/s]; F17 5.13 reuses lambda_h, which fixes a full node in 12 min. Default
            1/(4 h): 99 % of the haemoglobin is fixed 11 h after death (2000 steps), all of it
            by about 12 h; range [1e-6, 0.99] per min like lambda_h.
    """

    total_blood: float = 5000.0
    time_step: float = MINUTE / 3.0
    transport_rate: float = 0.0025 / MINUTE
    oxygen_decline_rate: float = 1e-3
    initial_oxygen_tension: float = 40.0
    haematocrit: float = 0.45
    fixation_onset: float = 6.0 * HOUR
    fixation_rate: float = 1.0 / (4.0 * HOUR)

    # (low, high, unit, low inclusive); ranges from F17 Table 5.1 where it has them.
    RANGES: ClassVar[dict] = {
        "total_blood": (1e3, 1e8, "ml", True),
        "time_step": (1e-4 * MINUTE, 1.0 * MINUTE, "s", True),
        "transport_rate": (1e-6 / MINUTE, 0.99 / MINUTE, "1/s", True),
        "oxygen_decline_rate": (1e-10 * 1e3, 1e-3 * 1e3, "mmHg/s", True),
        "initial_oxygen_tension": (0.0, 200.0, "mmHg", False),
        "haematocrit": (0.0, 1.0, "1", False),
        "fixation_onset": (0.0, 7 * 24 * HOUR, "s", True),
        "fixation_rate": (1e-6 / MINUTE, 0.99 / MINUTE, "1/s", True),
    }

    def __post_init__(self):
        validate_ranges(self)


# --------------------------------------------------------------------------- vessel texture

class VesselTexture:
    """Procedural small-vessel texture m in [floor, 1] (F17 5.4.2): solid Perlin fBm noise.

    F17 paints 2-D Perlin noise scaled to the object's world-space size; evaluating 3-D noise at
    world positions gives the same world-space scale without seams. ``m`` scales the available
    capacity of boundary nodes and the saturation of each texel (5.15).

    Args:
        feature_size: size of the largest blotches [m].
        floor: value of the darkest (least vascular) spots [1], in [0, 1).
        octaves: number of noise octaves (each halves the size).
        seed: permutation seed.
    """

    _GRADIENTS = np.array([[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0], [1, 0, 1], [-1, 0, 1],
                           [1, 0, -1], [-1, 0, -1], [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1]],
                          dtype=np.float64)

    def __init__(self, feature_size: float = 0.02, floor: float = 0.5, octaves: int = 3,
                 seed: int = 0):
        check_range("feature_size", feature_size, 0.0, 10.0, "m", low_inclusive=False)
        check_range("floor", floor, 0.0, 1.0, "1")
        if floor == 1.0 or int(octaves) != octaves or not 1 <= octaves <= 8:
            raise ValueError(f"floor must be < 1 (got {floor}) and octaves an integer in [1, 8] "
                             f"(got {octaves})")
        self.feature_size, self.floor, self.octaves = feature_size, floor, int(octaves)
        perm = np.random.default_rng(seed).permutation(256)
        self._perm = np.concatenate([perm, perm])

    def _perlin(self, p: np.ndarray) -> np.ndarray:
        """Improved Perlin noise (Perlin 2002) at (k, 3) points, roughly in [-1, 1]."""
        cell = np.floor(p)
        frac = p - cell
        cell = cell.astype(np.int64) & 255
        fade = frac ** 3 * (frac * (frac * 6.0 - 15.0) + 10.0)
        perm, total = self._perm, np.zeros(len(p))
        for corner in np.ndindex(2, 2, 2):
            c = np.asarray(corner)
            idx = perm[perm[perm[cell[:, 0] + c[0]] + cell[:, 1] + c[1]] + cell[:, 2] + c[2]]
            grad = self._GRADIENTS[idx % 12]
            weight = np.prod(np.where(c, fade, 1.0 - fade), axis=1)
            total += weight * np.einsum("ij,ij->i", grad, frac - c)
        return total

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(k,) texture value in [floor, 1] at (k, 3) world points [m]."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3) / self.feature_size
        value, amplitude = np.zeros(len(p)), 1.0
        for octave in range(self.octaves):
            value += amplitude * self._perlin(p * 2.0 ** octave + 17.31 * octave)
            amplitude *= 0.5
        unit = np.clip(0.5 + value / (2.0 - 2.0 ** (1 - self.octaves)), 0.0, 1.0)
        return self.floor + (1.0 - self.floor) * unit


# --------------------------------------------------------------------------- pressure objects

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
        """(k,) distance [m] of (k, 3) points (in :attr:`frame`) from the object, <= 0 inside."""
        raise NotImplementedError

    def push_direction(self, points: np.ndarray) -> np.ndarray:
        """(k, 3) unit direction (in :attr:`frame`) in which blood is pressed out."""
        raise NotImplementedError

    def capacity_factor(self, points: np.ndarray, is_boundary: np.ndarray) -> np.ndarray:
        """(k,) factor in [0, 1] on the available capacity of the nodes at ``points``."""
        d = self.distance(points)
        factor = np.clip(d / self.falloff, 0.0, 1.0)
        factor[is_boundary & (d <= self.contact)] = 0.0
        return factor


@dataclass(frozen=True)
class PressureSphere(PressureObject):
    """A sphere pressing into the body, e.g. a fingertip (body frame).

    Attributes:
        centre: (3,) sphere centre [m].
        radius: sphere radius [m].
        direction: (3,) direction blood is pressed [1], or None for radially away from the centre.
    """

    centre: tuple = (0.0, 0.0, 0.0)
    radius: float = 0.01
    direction: tuple | None = None

    @classmethod
    def finger(cls, tip, direction, depth: float = 0.005, radius: float = 0.008,
               falloff: float = 0.01, contact: float = 0.0) -> "PressureSphere":
        """A fingertip touching the skin at ``tip`` [m], pressed ``depth`` [m] along ``direction``."""
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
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
        normal: (3,) plane normal pointing to the body side [1].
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


def unit(v) -> np.ndarray:
    """``v`` normalised; ValueError for a zero vector."""
    v = np.asarray(v, dtype=np.float64)
    norm = np.linalg.norm(v)
    if not (np.isfinite(norm) and norm > 0):
        raise ValueError(f"direction {v.tolist()} has no length")
    return v / norm


def unit_rows(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` normalised (zero rows stay zero)."""
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def texel_positions(body, resolution: int) -> np.ndarray:
    """(R, R, 3) rest skin position [m] of each texel (0 outside the charts); builds masks."""
    op = body.texture_operator(resolution)
    return op.apply(body.skin.vertices)


# --------------------------------------------------------------------------- transfer kernel

def _transfer(W: sp.csr_matrix, WT: sp.csr_matrix, out: np.ndarray, preference: np.ndarray,
              space: np.ndarray, self_weight: float, work: list[np.ndarray]):
    """Move up to ``out[i]`` from each node i to nodes j along the edges of ``W``.

    Node i sends to j in proportion to ``W[i, j] * preference[j]``; a self weight (> 0) keeps
    a share at i (:data:`NO_SELF_WEIGHT`: none, except all of ``out[i]`` when no receiver of i
    has space). Node j takes at most ``space[j]`` in total. Two sparse products; receivers that
    would overflow take exactly their space and refuse the rest, which their senders keep
    (computed on the few edges into those receivers only). ``work``: >= 5 scratch arrays. Returns
    (inflow, outflow) per node, views of ``work`` valid until the next call; their totals agree
    to rounding.
    """
    edge_total, share, inflow, outflow, flag = work[0], work[1], work[2], work[3], work[4]
    flag = flag.view(bool)[:len(out)]
    _matvec(W, preference, edge_total)
    np.add(edge_total, self_weight, out=share)      # weights, preferences >= 0: share finite
    np.divide(out, share, out=share)
    _matvec(WT, share, inflow)
    inflow *= preference
    np.multiply(share, edge_total, out=outflow)
    if not np.greater(inflow, space, out=flag).any():
        return inflow, outflow
    receivers = np.flatnonzero(flag)
    # Receiver j takes space_j of inflow_j: each sender i keeps W_ij share_i refused_j.
    refused = preference[receivers] * (1.0 - space[receivers] / inflow[receivers])
    entries, owner = _row_entries(WT.indptr, receivers)
    senders = WT.indices[entries]
    kept = np.bincount(senders, WT.data[entries] * refused[owner], minlength=len(out))
    outflow -= np.multiply(share, kept, out=kept)
    inflow[receivers] = space[receivers]
    return inflow, outflow


def _row_entries(indptr: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the CSR entries of ``rows`` and, per entry, its position in ``rows``."""
    count = indptr[rows + 1] - indptr[rows]
    owner = np.repeat(np.arange(len(rows)), count)
    first = np.repeat(indptr[rows] - np.cumsum(count) + count, count)
    return first + np.arange(len(owner)), owner


def _matvec(A: sp.csr_matrix, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y = A @ x`` into ``y`` (scipy's own CSR kernel, so bitwise equal to ``A @ x``)."""
    y.fill(0.0)
    _csr_matvec(A.shape[0], A.shape[1], A.indptr, A.indices, A.data, x, y)
    return y


def _pair_matrix(rows, cols, weights, n) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(W, W^T) CSR for directed edge weights; zero weights (e.g. a node's longest edge in
    5.14) are left out, so the products skip them."""
    keep = weights != 0
    W = sp.csr_matrix((weights[keep], (rows[keep], cols[keep])), shape=(n, n))
    return W, W.T.tocsr()


# --------------------------------------------------------------------------- solver

class LivorMortis:
    """Livor mortis blood dynamics on a :class:`~decaysim.body.LayeredBody` (F17 5.3).

    Reads ``state.time`` [s], ``state.node_haemoglobin`` h, ``state.node_fixed_haemoglobin`` f
    [ml of blood-capacity units, F17 5.1], ``state.node_oxygen_pressure`` [mmHg] and
    ``state.body_orientation`` ((3, 3) rotation body -> world [1], identity when absent).
    Writes ``node_haemoglobin``, ``node_fixed_haemoglobin`` and ``node_oxygen_pressure``
    (``step`` leaves ``time`` to the caller; :meth:`advance` advances it); :meth:`rotate_body`
    writes ``body_orientation``.

    Static (not in the state): node capacity c (5.1), the vessel texture, gravity in the world
    frame, and the pressure configuration (objects and skin mask), which scenario events set.

    Args:
        body: the layered body.
        params: :class:`LivorParams`.
        vessel_texture: callable (k, 3) world points [m] -> (k,) values in [0, 1], e.g.
            :class:`VesselTexture`; scales boundary capacity and texel saturation (F17 5.4.2).
        gravity: gravity direction in the world frame (only the direction is used).
    """

    def __init__(self, body, *, params: LivorParams | None = None, vessel_texture=None,
                 gravity=(0.0, 0.0, -1.0)):
        self.body = body
        self.params = params if params is not None else LivorParams()
        self.vessel_texture = vessel_texture
        n = body.n_nodes
        flesh = ~body.node_is_bone
        # 5.1: mean volume of the incident tets, M = 0 on bone.
        mean_volume = 4.0 * body.node_volumes / np.maximum(body.node_tet_count, 1)
        weight = np.where(flesh, mean_volume, 0.0)
        self.capacity = weight * (self.params.total_blood / weight.sum())
        self._capacity_safe = np.where(self.capacity > 0, self.capacity, 1.0)
        self.is_boundary = np.zeros(n, dtype=bool)
        self.is_boundary[body.boundary_nodes] = True
        self.vessel = np.ones(n)
        if vessel_texture is not None:
            b = self.is_boundary
            self.vessel[b] = np.clip(vessel_texture(body.tet_nodes[b]), 0.0, 1.0)
        self.boundary_normals = self._boundary_normals()

        # The vascular network: edges between two flesh nodes, both directions (for the leak).
        e = body.edges[flesh[body.edges[:, 0]] & flesh[body.edges[:, 1]]]
        vec = body.tet_nodes[e[:, 1]] - body.tet_nodes[e[:, 0]]
        length = np.linalg.norm(vec, axis=1)
        self._edges, self._edge_unit = e, vec / length[:, None]
        src, dst = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])
        longest = np.zeros(n)
        np.maximum.at(longest, src, np.concatenate([length, length]))
        closeness = 1.0 - np.concatenate([length, length]) / longest[src]        # 5.14
        self._leak_W, self._leak_WT = _pair_matrix(src, dst, closeness, n)
        order = np.argsort(src, kind="stable")
        self._out_dst = dst[order]        # out-edges grouped by sender, CSR-style
        self._out_unit = np.concatenate([self._edge_unit, -self._edge_unit])[order]
        self._out_start = np.searchsorted(src[order], np.arange(n + 1))

        self.gravity = unit(gravity)
        self._pressure_objects: list[PressureObject] = []
        self._mask = None               # (R, R) per-texel pressure in [0, 1]
        self._mask_nodes = np.zeros(n)  # the mask averaged onto boundary nodes
        self._config = 0                # bumped when gravity or pressure change
        self._cache_key = None

    # ----------------------------------------------------------------- set-up
    def _boundary_normals(self) -> np.ndarray:
        """(n, 3) outward area-weighted normals of boundary nodes (0 inside)."""
        faces, x = self.body.boundary_faces, self.body.tet_nodes
        area_normal = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
        normals = np.zeros((self.body.n_nodes, 3))
        for k in range(3):
            np.add.at(normals, faces[:, k], area_normal)
        return unit_rows(normals)

    def initialise(self, state) -> None:
        """Set h = haematocrit c (F17 5.2), f = 0, the oxygen tension and the orientation."""
        c = self.capacity
        state.node_haemoglobin = self.params.haematocrit * c
        state.node_fixed_haemoglobin = np.zeros_like(c)
        state.node_oxygen_pressure = np.where(c > 0, self.params.initial_oxygen_tension
                                              * self.params.haematocrit, 0.0)
        if state.body_orientation is None:
            state.body_orientation = np.eye(3)

    # ----------------------------------------------------------------- events
    def set_gravity(self, gravity) -> None:
        """Gravity direction in the world frame."""
        self.gravity = unit(gravity)
        self._config += 1

    @staticmethod
    def rotate_body(state, rotation) -> None:
        """Turn the body by ``rotation`` ((3, 3), world frame, about the origin)."""
        R = np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) \
                or np.linalg.det(R) < 0:
            raise ValueError(f"rotation must be a proper (3, 3) rotation matrix, got {R.tolist()}")
        current = state.body_orientation
        state.body_orientation = R @ (np.eye(3) if current is None else current)

    def set_conditions(self, conditions) -> None:
        """Adopt a :class:`~decaysim.timeline.Conditions`: world gravity and the pressing objects."""
        gravity = unit(conditions.gravity_world)
        pressures = list(conditions.pressures)
        if not np.array_equal(gravity, self.gravity) or pressures != self._pressure_objects:
            self.gravity, self._pressure_objects = gravity, pressures
            self._config += 1

    def add_pressure(self, obj: PressureObject) -> None:
        """Start pressing with ``obj`` (until :meth:`clear_pressure`)."""
        self._pressure_objects.append(obj)
        self._config += 1

    def clear_pressure(self) -> None:
        """Release all pressure objects and the skin mask."""
        self._pressure_objects.clear()
        self._mask = None
        self._mask_nodes = np.zeros(self.body.n_nodes)
        self._config += 1

    def set_pressure_mask(self, mask: np.ndarray | None) -> None:
        """Per-texel skin pressure in [0, 1] ((R, R), 1 = fully pressed; belts, fabric folds).

        The mask blanches the mobile haemoglobin texel by texel (:meth:`textures`); averaged
        over the skin around each boundary node it also lowers that node's available capacity,
        so the blood leaves the pressed nodes inward (F17 7.2.1).
        """
        if mask is None:
            self._mask, self._mask_nodes = None, np.zeros(self.body.n_nodes)
        else:
            mask = np.asarray(mask, dtype=np.float64)
            if mask.ndim != 2 or mask.shape[0] != mask.shape[1] or not np.isfinite(mask).all() \
                    or mask.min() < 0 or mask.max() > 1:
                raise ValueError(f"pressure mask must be a square (R, R) image in [0, 1], got "
                                 f"shape {mask.shape}, range [{np.nanmin(mask)}, {np.nanmax(mask)}]")
            op = self.body.texture_operator(mask.shape[0])
            covered = op.covered.ravel()
            to_nodes = self.body.node_to_skin.T @ op.matrix[covered].T     # (n, texels)
            weight = np.asarray(to_nodes.sum(axis=1)).ravel()
            pressed = to_nodes @ mask.ravel()[covered]
            self._mask = mask
            self._mask_nodes = np.divide(pressed, weight, out=np.zeros_like(weight),
                                         where=weight > 0) * self.is_boundary
        self._config += 1

    # ----------------------------------------------------------------- configuration-derived
    @staticmethod
    def orientation(state) -> np.ndarray:
        R = state.body_orientation
        return np.eye(3) if R is None else np.asarray(R, dtype=np.float64)

    def _update(self, R: np.ndarray) -> None:
        """Gravity edge matrices, available capacity and push directions for orientation R."""
        key = (R.tobytes(), self._config)
        if key == self._cache_key:
            return
        n, e = self.body.n_nodes, self._edges
        g_body = R.T @ self.gravity
        cos = self._edge_unit @ g_body
        down = cos > 0                                        # 5.5: only downhill edges
        rows = np.where(down, e[:, 0], e[:, 1])[cos != 0]
        cols = np.where(down, e[:, 1], e[:, 0])[cos != 0]
        self._grav_W, self._grav_WT = _pair_matrix(rows, cols, (np.abs(cos[cos != 0]) + 1) / 2, n)

        # Available capacity a (5.9-5.10): vessel texture and skin mask, then pressure objects.
        self.texture_capacity = self.capacity * self.vessel * (1.0 - self._mask_nodes)
        factor = np.ones(n)
        push = -self.boundary_normals                         # mask and vessel push inward
        body_points = self.body.tet_nodes
        for obj in self._pressure_objects:
            world = obj.frame == "world"
            pts = body_points @ R.T if world else body_points
            f = obj.capacity_factor(pts, self.is_boundary)
            d = obj.push_direction(pts)
            stronger = f < factor
            push[stronger] = (d @ R)[stronger] if world else d[stronger]
            factor = np.minimum(factor, f)
        self.available = self.texture_capacity * factor
        self._push = push
        self._cache_key = key

    # ----------------------------------------------------------------- stepping
    def mobile_limit(self, f: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Most mobile haemoglobin each node may hold: min(a, c - f) (F17 5.9, see erratum)."""
        limit = np.subtract(self.capacity, f, out=out)
        return np.minimum(self.available, limit, out=limit)

    def step(self, state, dt: float) -> None:
        """Advance ``state`` by ``dt`` [s] (F17 Table 5.1 range: 1e-4 to 1 min)."""
        p = self.params
        check_range("dt", dt, *LivorParams.RANGES["time_step"])
        if state.node_haemoglobin is None:
            raise ValueError("state has no haemoglobin: call LivorMortis.initialise(state) first")
        self._update(self.orientation(state))
        limit, space, out, preference, *flow = self._work_buffers()
        # Both read only: the new h and f are new arrays (the caller may keep the old ones).
        h = np.asarray(state.node_haemoglobin, dtype=np.float64)
        f = np.asarray(state.node_fixed_haemoglobin, dtype=np.float64)
        self.mobile_limit(f, out=limit)   # f changes only in _fix, after its last use
        # 5.3-5.5 with 5.9. Erratum: F17 5.9 reads delta = a - h + min(0, a - c - f), which is
        # negative for any a < c without fixed haemoglobin; fixed haemoglobin may fill the
        # pressed-out capacity c - a, so the mobile space is min(a, c - f) - h.
        np.subtract(limit, h, out=space)
        if (space < self._press_threshold).any():      # some node holds more than it may
            h = self._press_out(h, limit)
            np.subtract(limit, h, out=space)
        np.maximum(space, 0.0, out=space)
        # Rate-limited form of 5.4 (F17 writes dt min(lambda c, h), mixing a rate and an amount).
        np.minimum(self._rate_times_capacity("transport", dt * p.transport_rate), h, out=out)
        inflow, outflow = _transfer(self._grav_W, self._grav_WT, out, space, space, NO_SELF_WEIGHT, flow)
        h = np.add(h, inflow)
        h -= outflow
        np.maximum(h, 0.0, out=h)

        leak_time = min(dt, state.time + dt - p.fixation_onset)
        if leak_time > 0:
            f = self._fix(h, f, leak_time, limit, [out, space, preference, *flow])   # h in place

        # 5.6-5.8: rho falls linearly; the tension follows the fill (5.7) but can only fall:
        # 5.7 alone raises the saturation of pooling nodes, i.e. it creates oxygen post mortem.
        rho = max(p.initial_oxygen_tension - p.oxygen_decline_rate * (state.time + dt), 0.0)
        tension = np.add(h, f)
        tension *= rho
        tension /= self._capacity_safe
        state.node_oxygen_pressure = np.minimum(state.node_oxygen_pressure, tension, out=tension)
        state.node_haemoglobin, state.node_fixed_haemoglobin = h, f

    # ----------------------------------------------------------------- step kernels
    def _work_buffers(self) -> list[np.ndarray]:
        """Reused per-node scratch arrays of a step (no per-step allocations, no page faults)."""
        n = self.body.n_nodes
        if getattr(self, "_work", None) is None or len(self._work[0]) != n:
            self._work = [np.empty(n) for _ in range(9)]
            self._press_threshold = -EXCESS_TOLERANCE * self.capacity
        return self._work

    def _rate_times_capacity(self, name: str, rate: float) -> np.ndarray:
        """``rate * capacity`` (cached per rate: the same dt every step)."""
        cache = self.__dict__.setdefault("_rate_cache", {})
        hit = cache.get(name)
        if hit is None or hit[0] != rate:
            hit = cache[name] = (rate, rate * self.capacity)
        return hit[1]

    def _press_out(self, h: np.ndarray, limit: np.ndarray) -> np.ndarray:
        """Push haemoglobin above the available capacity out of pressed nodes (F17 5.9-5.10).

        The excess moves along edges leaving the node in its push direction q, in proportion to
        q . v_ij (5.10; all edges where none points along q). F17 only moves it into neighbours
        with space, so a press into a full pool does nothing; here blood displaced into full
        nodes is passed on along the incoming direction (the chain of full vessels shifts) until
        it reaches nodes with space, up to ``PRESS_HOPS`` edges per step. Excess that finds no
        space stays in its node and is pushed again next step.
        """
        n, c = self.body.n_nodes, self.capacity
        excess = np.maximum(h - limit, 0.0)
        excess[excess <= EXCESS_TOLERANCE * c] = 0.0
        space = np.maximum(limit - h, 0.0)
        carried, direction, deposit = excess.copy(), self._push.copy(), np.zeros(n)
        for _ in range(PRESS_HOPS):
            senders = np.flatnonzero(carried > EXCESS_TOLERANCE * c)
            if senders.size == 0:
                break
            edge, owner = _row_entries(self._out_start, senders)
            src, dst = senders[owner], self._out_dst[edge]
            along = np.maximum(np.einsum("ij,ij->i", self._out_unit[edge], direction[src]), 0.0)
            weight = np.where((np.bincount(src, along, n) > 0)[src], along, 1.0)
            flow = carried[src] * weight / np.bincount(src, weight, n)[src]
            arriving = np.bincount(dst, flow, n)
            heading = np.stack([np.bincount(dst, flow * direction[src, k], n) for k in range(3)], 1)
            direction = np.where((arriving > 0)[:, None], unit_rows(heading), direction)
            take = np.minimum(arriving, space)
            deposit += take
            space -= take
            carried = arriving - take
        moved = deposit.sum() / excess.sum()
        return np.maximum(h - excess * moved + deposit, 0.0)

    def _fix(self, h: np.ndarray, f: np.ndarray, dt: float, limit: np.ndarray,
             work: list[np.ndarray]) -> np.ndarray:
        """Fixation of hypostasis (F17 5.11-5.14) over ``dt`` [s].

        A node loses L = min(dt lambda_f c, h) of mobile haemoglobin (5.12 erratum: all of it
        leaves h); the share v_ii = 1 is fixed at the node, the neighbours take shares
        v_ij = (delta_j / c_j)(1 - |p_j - p_i| / L_i) (5.14; F17 weighs the absolute space
        delta_j against v_ii = 1, which depends on the mesh resolution, so the relative space
        is used). Leak that does not fit into j is fixed at i.

        ``h`` is updated in place (``work``: the scratch arrays of :meth:`step`); returns the
        new ``f``.
        """
        leak, space, preference, *flow = work
        np.minimum(self._rate_times_capacity("fixation", dt * self.params.fixation_rate), h, out=leak)
        # Space before the leak leaves: the share fixed at i stays in i's capacity.
        np.maximum(np.subtract(limit, h, out=space), 0.0, out=space)
        np.divide(space, self._capacity_safe, out=preference)
        inflow, outflow = _transfer(self._leak_W, self._leak_WT, leak, preference, space, 1.0, flow)
        f = f + leak
        f -= outflow
        f += inflow
        np.maximum(f, 0.0, out=f)   # rounding can leave -1e-323 where all of f leaked on
        h -= leak
        return f

    def advance(self, state, duration: float, dt: float | None = None) -> None:
        """Step ``state`` forward by ``duration`` [s] in steps of ``dt`` (default params.time_step)."""
        dt = self.params.time_step if dt is None else dt
        steps = int(round(duration / dt))
        for _ in range(steps):
            self.step(state, dt)
            state.time += dt

    # ----------------------------------------------------------------- outputs
    def node_fields(self, state) -> dict[str, np.ndarray]:
        """(n,) node outputs [1]: haemoglobin saturation (h + f)/c, oxygen saturation, fixed share."""
        h, f = state.node_haemoglobin, state.node_fixed_haemoglobin
        blood = h + f
        return {
            "haemoglobin_saturation": blood / self._capacity_safe,
            "oxygen_saturation": kelman_saturation(state.node_oxygen_pressure),
            "fixed_fraction": np.divide(f, blood, out=np.zeros_like(f), where=blood > 0),
        }

    def skin_fields(self, state) -> dict[str, np.ndarray]:
        """(n_skin,) the node outputs at the skin's tracking points."""
        to_skin = self.body.node_to_skin
        return {name: to_skin @ value for name, value in self.node_fields(state).items()}

    def textures(self, state, resolution: int) -> dict[str, np.ndarray]:
        """(R, R) UV textures [1]: haemoglobin saturation (F17 5.15), oxygen saturation, fixed share.

        Saturation per F17 5.15: the node values divided by the capacity that the texture
        resolves (``c m (1 - mask)``, not ``c``) are interpolated and multiplied by ``m`` and,
        for the mobile part only (fixed blood does not blanch), by ``1 - mask`` of each texel.
        At a vertex this is (h + f)/c; between vertices the vessel texture and the pressure mask
        act at texel resolution.
        """
        self._update(self.orientation(state))
        op = self.body.texture_operator(resolution)
        to_skin = self.body.node_to_skin
        h, f = state.node_haemoglobin, state.node_fixed_haemoglobin
        resolved = self.texture_capacity
        vessel_capacity = self.capacity * self.vessel
        resolved_ok = resolved > 1e-12 * self.capacity.max()
        mobile = np.clip(np.divide(h, resolved, out=np.zeros_like(h), where=resolved_ok), 0, 1)
        fixed = np.divide(f, vessel_capacity, out=np.zeros_like(f), where=vessel_capacity > 0)
        m = np.ones((resolution, resolution))
        if self.vessel_texture is not None:
            pos = texel_positions(self.body, resolution)
            m = np.where(op.padded, self.vessel_texture(pos.reshape(-1, 3)).reshape(m.shape), 1.0)
        free = 1.0 - self._mask_at(resolution)
        saturation = m * (free * op.apply(to_skin @ mobile) + op.apply(to_skin @ fixed))
        fields = self.skin_fields(state)
        return {
            "haemoglobin_saturation": np.clip(saturation, 0.0, 1.0),
            "oxygen_saturation": op.apply(fields["oxygen_saturation"]),
            "fixed_fraction": op.apply(fields["fixed_fraction"]),
        }

    def _mask_at(self, resolution: int) -> np.ndarray:
        """The pressure mask resampled to ``resolution`` (zeros without a mask)."""
        if self._mask is None:
            return np.zeros((resolution, resolution))
        if self._mask.shape[0] == resolution:
            return self._mask
        from scipy import ndimage

        return np.clip(ndimage.zoom(self._mask, resolution / self._mask.shape[0], order=1,
                                    grid_mode=True, mode="nearest"), 0.0, 1.0)

    def write_textures(self, state, path, resolution: int) -> None:
        """Write :meth:`textures` as one float32 EXR file with a channel per field."""
        write_exr(path, self.textures(state, resolution))
