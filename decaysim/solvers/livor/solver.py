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
from scipy import special

from decaysim.core.config import check_range
from decaysim.core.units import unit_rows
from decaysim.solvers.base import Solver
from decaysim.solvers.livor.dermis import Dermis
from decaysim.solvers.livor.params import LivorParams, kelman_pressure, kelman_saturation
from decaysim.solvers.livor.thermal import CoolingBody
from decaysim.solvers.livor.transfer import (
    NO_SELF_WEIGHT,
    dual_face_vectors,
    matvec,
    pair_matrix,
    row_entries,
    transfer,
)

# Excess over the available capacity below this share of c is rounding, not pressure [1].
EXCESS_TOLERANCE = 1e-12
# Edges pressed-out blood may travel through full nodes within one step.
PRESS_HOPS = 32
# Largest share of its content a node may send in one step of the explicit flux [1].
MAX_COURANT = 0.9
TISSUE_DENSITY = 1060.0
"""Density of soft tissue [kg/m^3] (ICRP 2002, Publication 89), for the body part's mass."""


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

    blood_fields = (
        "node_haemoglobin",
        "node_fixed_haemoglobin",
        "node_dermal_haemoglobin",
        "node_dermal_fixed_haemoglobin",
    )
    """The fields that hold haemoglobin (their sum over nodes is conserved) [ml]."""
    writes = (*blood_fields, "node_oxygen_pressure")
    reads = ("time", *writes)
    dt_range = LivorParams.RANGES["time_step"]

    def __init__(self, body, *, params: LivorParams | None = None, vessel_texture=None):
        self.body = body
        self.params = params if params is not None else LivorParams()
        n = body.n_nodes
        flesh = ~body.node_is_bone
        self.physical = self.params.model == "physical"
        self.is_boundary = np.zeros(n, dtype=bool)
        self.is_boundary[body.boundary_nodes] = True
        self.boundary_normals = self._boundary_normals()
        dermal_volume = np.zeros(n)
        if self.physical:
            # Capacity per tissue volume is uniform: c is proportional to the node's dual
            # volume over the flesh tets less its dermis (mesh-independent blood density).
            weight = np.bincount(
                body.tets[~body.tet_is_bone].ravel(),
                np.repeat(body.tet_volumes[~body.tet_is_bone] / 4.0, 4),
                n,
            )
            areas = self._skin_areas() * (weight > 0)
            dermal_volume = np.minimum(areas * self.params.dermis_thickness, 0.5 * weight)
            weight = weight - dermal_volume
        else:  # 5.1: mean volume of the incident tets, M = 0 on bone.
            mean_volume = 4.0 * body.node_volumes / np.maximum(body.node_tet_count, 1)
            weight = np.where(flesh, mean_volume, 0.0)
        density = self.params.total_blood / (weight.sum() + dermal_volume.sum())
        self.capacity = weight * density
        self._capacity_safe = np.where(self.capacity > 0, self.capacity, 1.0)
        self._has_blood = (self.capacity > 0).astype(np.float64)
        self._flesh_volume = np.where(weight > 0, weight, 1.0)
        self.dermis = Dermis(
            capacity_density=density,
            areas=dermal_volume / self.params.dermis_thickness,
            normals=self.boundary_normals,
            thickness=self.params.dermis_thickness,
        )
        if vessel_texture is None:
            vessel_texture = self.params.vessel()
        self.vessel_texture = vessel_texture
        self.vessel = np.ones(n)
        if vessel_texture is not None:
            b = self.is_boundary
            self.vessel[b] = np.clip(vessel_texture(body.tet_nodes[b]), 0.0, 1.0)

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
        if self.physical:
            p = self.params
            mass = p.body_mass or body.tet_volumes.sum() * TISSUE_DENSITY
            self.cooling = CoolingBody(
                ambient=p.ambient_temperature, at_death=p.body_temperature, mass=mass, q10=p.q10
            )
            # Dual-face area vectors S_ij [m^2] of the flesh tets: the finite-volume flux of a
            # velocity u from node i to j is u . S_ij (times the concentration upwind).
            self._face_src, self._face_dst, self._face_vec = dual_face_vectors(
                body.tet_nodes, body.tets[~body.tet_is_bone]
            )

        self.gravity = np.array([0.0, 0.0, -1.0])  # world direction, set by set_conditions
        self._pressure_objects: list = []
        self._mask = None  # the conditions' (R, R) pressure mask in [0, 1]
        self._mask_nodes = np.zeros(n)  # the mask averaged onto boundary nodes
        self._config = 0  # bumped when gravity or pressure change
        self._cache_key = None
        self.set_conditions(self.conditions)

    # ----------------------------------------------------------------- set-up
    def _skin_areas(self) -> np.ndarray:
        """Skin area of each node [m^2], shape (n,): a third of each incident boundary face."""
        faces, x = self.body.boundary_faces, self.body.tet_nodes
        cross = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
        third = np.linalg.norm(cross, axis=1) / 6.0
        return np.bincount(faces.ravel(), np.repeat(third, 3), self.body.n_nodes)

    def _boundary_normals(self) -> np.ndarray:
        """Outward area-weighted unit normals of boundary nodes [1], shape (n, 3) (0 inside)."""
        faces, x = self.body.boundary_faces, self.body.tet_nodes
        area_normal = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
        normals = np.zeros((self.body.n_nodes, 3))
        for k in range(3):
            np.add.at(normals, faces[:, k], area_normal)
        return unit_rows(normals)

    def initialise(self, state) -> None:
        """Fill what is missing: h = haematocrit c (F17 5.2), f = 0, the same for the dermal
        compartments (physical model; none in F17) and the oxygen tension (physical model:
        Kelman tension of the saturation at death; F17: rho(0) h / c)."""
        c = self.capacity
        if state.node_haemoglobin is None:
            state.node_haemoglobin = self.params.haematocrit * c
        if state.node_fixed_haemoglobin is None:
            state.node_fixed_haemoglobin = np.zeros_like(c)
        if state.node_dermal_haemoglobin is None:
            state.node_dermal_haemoglobin = self.params.haematocrit * self.dermis.capacity
        if state.node_dermal_fixed_haemoglobin is None:
            state.node_dermal_fixed_haemoglobin = np.zeros_like(c)
        if state.node_oxygen_pressure is None:
            p = self.params
            at_death = (
                float(kelman_pressure(p.initial_oxygen_saturation))
                if self.physical
                else p.initial_oxygen_tension * p.haematocrit
            )
            state.node_oxygen_pressure = np.where(c > 0, at_death, 0.0)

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
        if self.physical:
            # Upwind sedimentation flux through the dual faces: v (g . S_ij)+ / V_i per second
            # is the share of i's blood concentration that crosses into j [1/s].
            flux = np.maximum(self._face_vec @ g_body, 0.0)
            flux *= self.params.sedimentation_velocity / self._flesh_volume[self._face_src]
            self._grav_W, self._grav_WT = pair_matrix(self._face_src, self._face_dst, flux, n)
            down = self.boundary_normals @ g_body  # > 0: the skin faces down
            v = self.params.capillary_velocity
            self._dermis_rates = (
                v * np.maximum(down, 0.0) * self.dermis.areas / self._flesh_volume,
                v * np.maximum(-down, 0.0) / self.params.dermis_thickness,
            )
        else:
            cos = self._edge_unit @ g_body
            down = cos > 0  # 5.5: only downhill edges
            rows = np.where(down, e[:, 0], e[:, 1])[cos != 0]
            cols = np.where(down, e[:, 1], e[:, 0])[cos != 0]
            weight = (np.abs(cos[cos != 0]) + 1) / 2
            self._grav_W, self._grav_WT = pair_matrix(rows, cols, weight, n)
        self._scaled = {}

        # Pressure objects lower the available capacity (5.9-5.10) by this factor.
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
        self._pressure_factor = factor
        self._push = push
        self._cache_key = key
        self._capacity_time = None

    def distension(self, time: float) -> float:
        """Share of the capillaries distended by the pooled blood at ``time`` [s] [1].

        Physical model, second stage of hypostasis: under the weight of the settled blood the
        dependent capillaries open, fill and distend over hours: 1 - exp(-t / tau_d). The
        dermal exchange conducts in proportion to it, so livor appears some time after the
        blood has pooled behind the skin, and the vessel texture's blotches merge into
        confluent lividity (Madea 2016; Saukko & Knight 2016: livor appears after 20-30 min
        as patches that become confluent within hours). F17: 0 (the texture stays).
        """
        if not self.physical:
            return 0.0
        return float(-np.expm1(-time / self.params.capillary_distension_time))

    def vessel_at(self, time: float) -> np.ndarray:
        """Node vessel factor m + (1 - m) distension [1], shape (n,) (F17 5.4.2 texture)."""
        d = self.distension(time)
        return self.vessel + (1.0 - self.vessel) * d

    def set_time(self, time: float) -> None:
        """Available capacity at ``time`` [s]: ``texture_capacity`` = c m_eff (1 - mask)
        (vessel texture and skin mask) and ``available`` = that times the pressure factor
        (5.9-5.10); in the physical model the texture factor m_eff applies to the dermis
        (``dermal_capacity``, ``dermal_available``) instead. Call :meth:`update` first."""
        if time == self._capacity_time:
            return
        free = 1.0 - self._mask_nodes
        if self.physical:  # the texture and the skin's pressure act on the dermis
            if self._capacity_time is None:  # time-independent parts, once per configuration
                self.texture_capacity = self.capacity * free
                self.available = self.texture_capacity * self._pressure_factor
                open_part = self.dermis.capacity * free
                self._dermal_closed = open_part * self.vessel
                self._dermal_opening = open_part - self._dermal_closed
            # c_d (m + (1 - m) d) (1 - mask): vessel_at(time) without recomputing m.
            self.dermal_capacity = self._dermal_opening * self.distension(time)
            self.dermal_capacity += self._dermal_closed
            self.dermal_available = self.dermal_capacity * self._pressure_factor
        else:
            self.texture_capacity = self.capacity * self.vessel_at(time) * free
            self.available = self.texture_capacity * self._pressure_factor
        self._capacity_time = time

    # ----------------------------------------------------------------- stepping
    def mobile_limit(self, f: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Most mobile haemoglobin each node may hold: min(a, c - f) (F17 5.9, see erratum)."""
        limit = np.subtract(self.capacity, f, out=out)
        return np.minimum(self.available, limit, out=limit)

    def step(self, state, dt: float) -> None:
        """Advance ``state`` by ``dt`` [s] (F17 Table 5.1 range: 1e-4 to 1 min)."""
        check_range("dt", dt, *self.dt_range)
        self.require(state, *self.writes)
        self.update()
        self.set_time(state.time)
        limit, space, out, preference, *flow = self._work_buffers()
        # Both read only: the new h and f are new arrays (the caller may keep the old ones).
        h = np.asarray(state.node_haemoglobin, dtype=np.float64)
        f = np.asarray(state.node_fixed_haemoglobin, dtype=np.float64)
        h_d = np.asarray(state.node_dermal_haemoglobin, dtype=np.float64)
        f_d = np.asarray(state.node_dermal_fixed_haemoglobin, dtype=np.float64)
        if self.physical:  # the dermal analogue of min(a, c - f)
            dermal_limit = np.minimum(self.dermal_available, self.dermal_capacity - f_d)
            h, h_d = self.dermis.press_out(h, h_d, dermal_limit)
        self.mobile_limit(f, out=limit)  # f changes only in _fix, after its last use
        # 5.3-5.5 with 5.9. Erratum: F17 5.9 reads delta = a - h + min(0, a - c - f), which is
        # negative for any a < c without fixed haemoglobin; fixed haemoglobin may fill the
        # pressed-out capacity c - a, so the mobile space is min(a, c - f) - h.
        np.subtract(limit, h, out=space)
        if (space < self._press_threshold).any():  # some node holds more than it may
            h = self._press_out(h, limit)
            np.subtract(limit, h, out=space)
        np.maximum(space, 0.0, out=space)
        if self.physical:
            h = self._sediment(h, space, dt, out, preference, flow)
            fill_space = 1.0 - (h + f) / self._capacity_safe
            # The capillaries conduct as far as they are distended (recruited).
            opened = dt * self.distension(state.time + 0.5 * dt)
            rates = tuple(opened * r for r in self._dermis_rates)
            h, h_d = self.dermis.exchange(
                h,
                h_d,
                node_fill_space=np.maximum(fill_space, 0.0),
                node_space=np.maximum(limit - h, 0.0),
                available=dermal_limit,
                rates=rates,
            )
            share = self._lysed_share(state.time, dt)
            if share > 0:
                # Lysed haemoglobin stains the tissue where it is: it diffuses less than a
                # millimetre in hours (D ~ 1e-11 m^2/s), far below the tet size.
                f_d = f_d + h_d * share
                h_d = h_d * (1.0 - share)
                leak = np.multiply(h, share, out=out)
                f = f + leak
                h -= leak
        else:
            h = self._f17_transport(h, space, dt, out, flow)
            leak = self._f17_leak(h, state.time, dt, out)
            if leak is not None:
                f = self._fix(h, f, leak, limit, [space, preference, *flow])  # h in place
        state.node_oxygen_pressure = self._oxygen(state, dt, h, f)
        state.node_haemoglobin, state.node_fixed_haemoglobin = h, f
        state.node_dermal_haemoglobin, state.node_dermal_fixed_haemoglobin = h_d, f_d

    def _sediment(self, h, space, dt, out, preference, flow) -> np.ndarray:
        """Finite-volume sedimentation over ``dt`` [s], explicit upwind: node i sends to j
        x_ij h_i with x_ij = dt v (g . S_ij)+ / V_i (1 - fill_j), the upwind flux
        v phi_i (1 - phi_j) through the dual face; receivers take at most their space.

        A node whose Courant number sum_j x_ij exceeds :data:`MAX_COURANT` (small sliver
        cells: 0.1 % of the ``thesis`` arm's nodes at 20 s) sends that share of its content
        instead, a local limiter that keeps h >= 0 without sub-stepping the whole mesh.
        """
        W, WT = self._scaled_gravity(dt)
        np.divide(space, self._capacity_safe, out=preference)
        courant = matvec(W, preference, out)
        # out = h min(x, MAX) (transfer divides it by x again: receiver j gets h_i x_ij).
        np.minimum(courant, MAX_COURANT, out=out)
        out *= h
        inflow, outflow = transfer(W, WT, out, preference, space, NO_SELF_WEIGHT, flow)
        h = np.add(h, inflow)
        h -= outflow
        return np.maximum(h, 0.0, out=h)

    def _scaled_gravity(self, dt: float):
        """The gravity flux matrices times ``dt`` (cached per step length)."""
        hit = self._scaled.get(dt)
        if hit is None:
            W, WT = self._grav_W.copy(), self._grav_WT.copy()
            W.data *= dt
            WT.data *= dt
            hit = self._scaled[dt] = (W, WT)
        return hit

    def _f17_transport(self, h, space, dt, out, flow) -> np.ndarray:
        """F17 5.3-5.5 per-edge pooling; rate-limited form of 5.4 (F17 writes
        dt min(lambda c, h), mixing a rate and an amount)."""
        rate = dt * self.params.transport_rate
        np.minimum(self._rate_times_capacity("transport", rate), h, out=out)
        inflow, outflow = transfer(
            self._grav_W, self._grav_WT, out, space, space, NO_SELF_WEIGHT, flow
        )
        h = np.add(h, inflow)
        h -= outflow
        return np.maximum(h, 0.0, out=h)

    def lysed_fraction(self, time: float) -> float:
        """Physical model: share of the red cells lysed at ``time`` [s] after death [1]
        (glucose depletion, then lysis; see :class:`~decaysim.solvers.livor.LivorParams`)."""
        p = self.params
        tau = self.cooling.equivalent_time(time)
        mu, sigma, k = p.glucose_depletion_time, p.glucose_depletion_spread, p.haemolysis_rate
        z = (tau - mu) / sigma
        # log of the second term, kept finite for large k sigma (erfc form of Phi).
        tail = np.exp(-k * (tau - mu) + 0.5 * (k * sigma) ** 2) * special.ndtr(z - k * sigma)
        if not np.isfinite(tail):
            tail = 0.0
        return float(np.clip(special.ndtr(z) - tail, 0.0, 1.0))

    def _lysed_share(self, time: float, dt: float) -> float:
        """Share of the still unlysed blood that lyses between ``time`` and ``time + dt``."""
        before, after = self.lysed_fraction(time), self.lysed_fraction(time + dt)
        if after <= before or before >= 1.0:
            return 0.0
        return (after - before) / (1.0 - before)

    def _f17_leak(self, h, time: float, dt: float, out) -> np.ndarray | None:
        """F17 5.12-5.13: mobile haemoglobin L = min(dt lambda_f c, h) leaves the vessels per
        node once fixation has begun (None before)."""
        p = self.params
        leak_time = min(dt, time + dt - p.fixation_onset)
        if leak_time <= 0:
            return None
        rate = leak_time * p.fixation_rate
        return np.minimum(self._rate_times_capacity("fixation", rate), h, out=out)

    def _oxygen(self, state, dt: float, h, f) -> np.ndarray:
        """The new oxygen tension [mmHg, 37 degC reference], shape (n,).

        Physical model: the saturation S of each node relaxes over the step as
        dS/dt = -k(T) S + r (S_air(T) - S): consumption by the surviving tissue at
        k(T) = k_37 Q10^((T - 37)/10), and on skin nodes re-oxygenation from the air at rate r
        towards the saturation S_air(T) that the air's tension gives on the temperature-shifted
        dissociation curve (see :class:`~decaysim.solvers.livor.LivorParams`); solved exactly
        for the step's mid temperature. The stored tension is the one that gives S on
        Kelman's 37 degC curve. F17 5.6-5.8: rho falls linearly and the tension follows the
        fill (5.7), but may only fall (5.7 alone creates oxygen in pooling nodes).
        """
        p, t = self.params, state.time + dt
        if self.physical:
            mid = state.time + 0.5 * dt
            temperature = float(self.cooling.temperature(mid))
            k = p.oxygen_consumption_rate * float(self.cooling.rate_factor(mid))
            shifted = p.reoxygenation_tension * 10.0 ** (0.024 * (37.0 - temperature))
            s_air = float(kelman_saturation(shifted))
            r = self._reoxygenation(p.reoxygenation_rate)
            rate = r + k
            target = r * (s_air / rate)
            s = kelman_saturation(state.node_oxygen_pressure)
            s -= target
            s *= np.exp(-rate * dt)
            s += target
            tension = kelman_pressure(s)
            tension *= self._has_blood
            return tension
        rho = max(p.initial_oxygen_tension - p.oxygen_decline_rate * t, 0.0)
        tension = np.add(h, f)
        tension *= rho
        tension /= self._capacity_safe
        return np.minimum(state.node_oxygen_pressure, tension, out=tension)

    def _reoxygenation(self, rate: float) -> np.ndarray:
        """Re-oxygenation rate per node [1/s], shape (n,): ``rate`` on skin nodes, else 0."""
        cache = self.__dict__.setdefault("_reox_cache", {})
        if rate not in cache:
            cache[rate] = np.where(self.is_boundary, rate, 0.0)
        return cache[rate]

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
        self, h: np.ndarray, f: np.ndarray, leak: np.ndarray, limit: np.ndarray, work
    ) -> np.ndarray:
        """Fixation of hypostasis (F17 5.11-5.14): ``leak`` [capacity units], shape (n,), of
        mobile haemoglobin leaves the vessels.

        The node loses all of L (5.12 erratum: all of it leaves h); the share v_ii = 1 is
        fixed at the node, the neighbours take shares v_ij = (delta_j / c_j)(1 - |p_j - p_i| /
        L_i) (5.14; F17 weighs the absolute space delta_j against v_ii = 1, which depends on
        the mesh resolution, so the relative space is used). Leak that does not fit into j is
        fixed at i.

        ``h`` is updated in place (``work``: scratch arrays of :meth:`step`); returns the new
        ``f``.
        """
        space, preference, *flow = work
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
        and the fixed share of the blood. On skin nodes of the physical model the first and
        last are those of the dermal compartment (the blood that shows)."""
        h, f = state.node_haemoglobin, state.node_fixed_haemoglobin
        blood = h + f
        saturation = blood / self._capacity_safe
        fixed = np.divide(f, blood, out=np.zeros_like(f), where=blood > 0)
        if self.physical:
            h_d, f_d = state.node_dermal_haemoglobin, state.node_dermal_fixed_haemoglobin
            skin = self.dermis.on_skin
            dermal = h_d + f_d
            saturation = np.where(skin, self.dermis.saturation(h_d, f_d), saturation)
            fixed_d = np.divide(f_d, dermal, out=np.zeros_like(f_d), where=dermal > 0)
            fixed = np.where(skin, fixed_d, fixed)
        return {
            "haemoglobin_saturation": saturation,
            "oxygen_saturation": kelman_saturation(state.node_oxygen_pressure),
            "fixed_fraction": fixed,
        }

    def texel_blood(self, state) -> tuple[np.ndarray, np.ndarray]:
        """Node inputs of the texel saturation (F17 5.15) [1], shape (n,) each: the mobile
        blood over the capacity the texture resolves, c m (1 - mask) (the physical model: of
        the dermis), and the fixed blood over the vessel capacity c m. Call :meth:`set_time`
        for the state's time first."""
        if self.physical:
            h, f = state.node_dermal_haemoglobin, state.node_dermal_fixed_haemoglobin
            resolved = self.dermal_capacity
            vessel = self.dermis.capacity * self.vessel_at(self._capacity_time)
        else:
            h, f = state.node_haemoglobin, state.node_fixed_haemoglobin
            resolved = self.texture_capacity
            vessel = self.capacity * self.vessel_at(self._capacity_time)
        ok = resolved > 1e-12 * max(resolved.max(), 1e-300)
        mobile = np.clip(np.divide(h, resolved, out=np.zeros_like(h), where=ok), 0.0, 1.0)
        fixed = np.divide(f, vessel, out=np.zeros_like(f), where=vessel > 0)
        return mobile, fixed
