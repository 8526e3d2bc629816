"""Livor mortis on the layered body: blood pooling, oxygen loss, blanching, fixation (F17 5.3).

The tet edges between flesh nodes act as the vascular network. Each flesh node has a blood
capacity ``c`` (F17 5.1), mobile haemoglobin ``h`` that sinks along the edges under gravity
(5.3-5.5) and is pressed out of loaded nodes (5.9-5.10), fixed haemoglobin ``f`` that leaks into
the tissue once the vessels break down (5.11-5.14) and an oxygen tension that falls with time
(Kelman 1966 dissociation curve, 5.6-5.8). Skin colour inputs follow F17 5.15.

Every transfer uses one vectorised kernel (:func:`.transfer.transfer`): sparse matrix-vector
products over the edge network, limited per receiver by its free space, so haemoglobin is conserved
to rounding and ``0 <= h``, ``h + f <= c`` hold after every step.

Deviations from F17 (each one where it is implemented): the free space of 5.9 (sign of its min
term), the leak of 5.12 (DESIGN 3.1 erratum), a rate-limited ``min(dt lambda c, h)`` instead of
``dt min(lambda c, h)`` in 5.4/5.13, dimensionless leak weights in 5.14, an oxygen tension that
can only fall (5.7 alone creates oxygen in pooling nodes), per-receiver capacity limits (F17 lets
several senders overfill a node), and a per-texel pressure mask (F17 7.2.1 future work).
"""

from __future__ import annotations

import numpy as np

from decaysim.core.config import check_range
from decaysim.core.units import unit_rows
from decaysim.solvers.base import Solver
from decaysim.solvers.livor.params import LivorParams, kelman_saturation
from decaysim.solvers.livor.transfer import NO_SELF_WEIGHT, pair_matrix, row_entries, transfer

# Excess over the available capacity below this share of c is rounding, not pressure [1].
EXCESS_TOLERANCE = 1e-12
# Edges pressed-out blood may travel through full nodes within one step.
PRESS_HOPS = 32


class LivorSolver(Solver):
    """Livor mortis blood dynamics on a :class:`~decaysim.core.body.LayeredBody` (F17 5.3).

    Reads ``state.time`` [s], ``state.node_haemoglobin`` h and ``state.node_fixed_haemoglobin``
    f [ml of blood-capacity units, F17 5.1], shape (n,), and ``state.node_oxygen_pressure``
    [mmHg], shape (n,); writes the same three fields.

    Static (not in the state): node capacity c (5.1) and the vessel texture. External control
    comes from the :class:`~decaysim.core.conditions.Conditions`: the body's rotation, the
    gravity direction, the pressing objects and the per-texel pressure mask.

    Args:
        body: the layered body.
        params: :class:`~decaysim.solvers.livor.params.LivorParams`.
        vessel_texture: callable (k, 3) world points [m] -> (k,) values in [0, 1], e.g.
            :class:`~decaysim.solvers.livor.params.VesselTexture`; scales boundary capacity
            (and, in :mod:`decaysim.optics.appearance.livor`, the texel saturation; F17 5.4.2).
    """

    reads = ("time", "node_haemoglobin", "node_fixed_haemoglobin", "node_oxygen_pressure")
    writes = ("node_haemoglobin", "node_fixed_haemoglobin", "node_oxygen_pressure")
    dt_range = LivorParams.RANGES["time_step"]

    def __init__(self, body, *, params: LivorParams | None = None, vessel_texture=None):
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
        closeness = 1.0 - np.concatenate([length, length]) / longest[src]  # 5.14
        self._leak_W, self._leak_WT = pair_matrix(src, dst, closeness, n)
        order = np.argsort(src, kind="stable")
        self._out_dst = dst[order]  # out-edges grouped by sender, CSR-style
        self._out_unit = np.concatenate([self._edge_unit, -self._edge_unit])[order]
        self._out_start = np.searchsorted(src[order], np.arange(n + 1))

        self.gravity = np.array([0.0, 0.0, -1.0])  # world direction, set by set_conditions
        self._pressure_objects: list = []
        self._mask = None  # the conditions' (R, R) pressure mask in [0, 1]
        self._mask_nodes = np.zeros(n)  # the mask averaged onto boundary nodes
        self._config = 0  # bumped when gravity or pressure change
        self._cache_key = None
        self.set_conditions(self.conditions)

    # ----------------------------------------------------------------- set-up
    def _boundary_normals(self) -> np.ndarray:
        """Outward area-weighted unit normals of boundary nodes [1], shape (n, 3) (0 inside)."""
        faces, x = self.body.boundary_faces, self.body.tet_nodes
        area_normal = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
        normals = np.zeros((self.body.n_nodes, 3))
        for k in range(3):
            np.add.at(normals, faces[:, k], area_normal)
        return unit_rows(normals)

    def initialise(self, state) -> None:
        """Fill what is missing: h = haematocrit c (F17 5.2), f = 0 and the oxygen tension."""
        c = self.capacity
        if state.node_haemoglobin is None:
            state.node_haemoglobin = self.params.haematocrit * c
        if state.node_fixed_haemoglobin is None:
            state.node_fixed_haemoglobin = np.zeros_like(c)
        if state.node_oxygen_pressure is None:
            state.node_oxygen_pressure = np.where(
                c > 0, self.params.initial_oxygen_tension * self.params.haematocrit, 0.0
            )

    # ----------------------------------------------------------------- conditions
    def set_conditions(self, conditions) -> None:
        """Adopt the world gravity direction, the rotation, the pressing objects and the mask."""
        super().set_conditions(conditions)
        gravity = conditions.gravity_direction_world
        pressures = list(conditions.pressures)
        mask = conditions.pressure_mask
        if mask is not self._mask:
            self._set_mask(mask)
        if not np.array_equal(gravity, self.gravity) or pressures != self._pressure_objects:
            self.gravity, self._pressure_objects = gravity, pressures
            self._config += 1

    def _set_mask(self, mask: np.ndarray | None) -> None:
        """Average the per-texel skin pressure (R, R) [1] onto the boundary nodes.

        The mask blanches the mobile haemoglobin texel by texel (in the appearance); averaged
        over the skin around each boundary node it also lowers that node's available capacity,
        so the blood leaves the pressed nodes inward (F17 7.2.1).
        """
        if mask is None:
            self._mask_nodes = np.zeros(self.body.n_nodes)
        else:
            op = self.body.texture_operator(mask.shape[0])
            covered = op.covered.ravel()
            to_nodes = self.body.node_to_skin.T @ op.matrix[covered].T  # (n, texels)
            weight = np.asarray(to_nodes.sum(axis=1)).ravel()
            pressed = to_nodes @ mask.ravel()[covered]
            self._mask_nodes = (
                np.divide(pressed, weight, out=np.zeros_like(weight), where=weight > 0)
                * self.is_boundary
            )
        self._mask = mask
        self._config += 1

    @property
    def pressure_mask(self) -> np.ndarray | None:
        """The per-texel pressure mask of the current conditions [1], shape (R, R), or None."""
        return self._mask

    # ----------------------------------------------------------------- configuration-derived
    def update(self) -> None:
        """Gravity edge matrices, available capacity and push directions for the conditions."""
        R = self.conditions.rotation
        key = (R.tobytes(), self._config)
        if key == self._cache_key:
            return
        n, e = self.body.n_nodes, self._edges
        g_body = R.T @ self.gravity
        cos = self._edge_unit @ g_body
        down = cos > 0  # 5.5: only downhill edges
        rows = np.where(down, e[:, 0], e[:, 1])[cos != 0]
        cols = np.where(down, e[:, 1], e[:, 0])[cos != 0]
        self._grav_W, self._grav_WT = pair_matrix(rows, cols, (np.abs(cos[cos != 0]) + 1) / 2, n)

        # Available capacity a (5.9-5.10): vessel texture and skin mask, then pressure objects.
        self.texture_capacity = self.capacity * self.vessel * (1.0 - self._mask_nodes)
        factor = np.ones(n)
        push = -self.boundary_normals  # mask and vessel push inward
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
        check_range("dt", dt, *self.dt_range)
        self.require(state, *self.writes)
        self.update()
        limit, space, out, preference, *flow = self._work_buffers()
        # Both read only: the new h and f are new arrays (the caller may keep the old ones).
        h = np.asarray(state.node_haemoglobin, dtype=np.float64)
        f = np.asarray(state.node_fixed_haemoglobin, dtype=np.float64)
        self.mobile_limit(f, out=limit)  # f changes only in _fix, after its last use
        # 5.3-5.5 with 5.9. Erratum: F17 5.9 reads delta = a - h + min(0, a - c - f), which is
        # negative for any a < c without fixed haemoglobin; fixed haemoglobin may fill the
        # pressed-out capacity c - a, so the mobile space is min(a, c - f) - h.
        np.subtract(limit, h, out=space)
        if (space < self._press_threshold).any():  # some node holds more than it may
            h = self._press_out(h, limit)
            np.subtract(limit, h, out=space)
        np.maximum(space, 0.0, out=space)
        # Rate-limited form of 5.4 (F17 writes dt min(lambda c, h), mixing a rate and an amount).
        np.minimum(self._rate_times_capacity("transport", dt * p.transport_rate), h, out=out)
        inflow, outflow = transfer(
            self._grav_W, self._grav_WT, out, space, space, NO_SELF_WEIGHT, flow
        )
        h = np.add(h, inflow)
        h -= outflow
        np.maximum(h, 0.0, out=h)

        leak_time = min(dt, state.time + dt - p.fixation_onset)
        if leak_time > 0:
            f = self._fix(h, f, leak_time, limit, [out, space, preference, *flow])  # h in place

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
            edge, owner = row_entries(self._out_start, senders)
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

    def _fix(
        self, h: np.ndarray, f: np.ndarray, dt: float, limit: np.ndarray, work: list[np.ndarray]
    ) -> np.ndarray:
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
        np.minimum(
            self._rate_times_capacity("fixation", dt * self.params.fixation_rate), h, out=leak
        )
        # Space before the leak leaves: the share fixed at i stays in i's capacity.
        np.maximum(np.subtract(limit, h, out=space), 0.0, out=space)
        np.divide(space, self._capacity_safe, out=preference)
        inflow, outflow = transfer(self._leak_W, self._leak_WT, leak, preference, space, 1.0, flow)
        f = f + leak
        f -= outflow
        f += inflow
        np.maximum(f, 0.0, out=f)  # rounding can leave -1e-323 where all of f leaked on
        h -= leak
        return f

    # ----------------------------------------------------------------- outputs
    def diagnostics(self, state) -> dict[str, np.ndarray]:
        """Node outputs [1], shape (n,): haemoglobin saturation (h + f)/c, oxygen saturation
        and the fixed share of the blood."""
        h, f = state.node_haemoglobin, state.node_fixed_haemoglobin
        blood = h + f
        return {
            "haemoglobin_saturation": blood / self._capacity_safe,
            "oxygen_saturation": kelman_saturation(state.node_oxygen_pressure),
            "fixed_fraction": np.divide(f, blood, out=np.zeros_like(f), where=blood > 0),
        }
