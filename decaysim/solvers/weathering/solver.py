"""Surface weathering by gamma-ton tracing (F17 ch. 4.2, after Chen et al. 2005,
Guenther et al. 2012).

First pass (:meth:`WeatheringSolver.trace_pass`): gamma-tons leave their sources (point, sphere,
disk, quad or environment; velocity random, fixed or along the source normal), move in one of
the motion states picked by Russian roulette over their motion probabilities (eq. 4.1): straight
(one ray), parabolic (segments of length ``h`` under gravity) or flowing (segments along the
surface, F17 4.2.1). At each surface contact the probabilities are lowered by the surface
reflectance (Delta_s, Delta_p, Delta_f) looked up in a texture (eqs. 4.2-4.4), a reaction
(reflect, bounce, flow, settle) is drawn, and material moves between particle and atlas with
per-channel transfer factors; settling deposits everything (F17 4.2.2). Deposits are recorded by
depositing squares or the one-texel baseline (:mod:`decaysim.solvers.weathering.deposit`, F17
4.3).
Second pass (:meth:`WeatheringSolver.apply_rules`): user-defined ageing rules over the atlas
channels (eqs. 4.5, 4.6, 4.16-4.18), integrated with classical RK4.

The whole wavefront is traced on the Dr.Jit device (:mod:`decaysim.solvers.weathering.gammatons`):
segments, reflectance lookups, roulette and reactions run in one symbolic loop per kernel launch
around ``scene.ray_intersect_preliminary`` (Embree on the CPU through Mitsuba/Dr.Jit); only
contacts that move material come back to numpy, for the depositing squares. The traced surface is
the current (deformed) skin, under the gravity of the conditions (in the body frame). The
parameters are :mod:`decaysim.solvers.weathering.params`.

Deviations from F17, and why:

* Eq. 4.4 as printed, ``k_f = max(k_f + max(k_p - Delta_p, 0) - Delta_f, 0)``, can raise
  ``k_s + k_p + k_f`` above 1 (k = (0, .5, .5), Delta_p = .1 gives 1.3). Here k_f is further
  limited to ``1 - k_s - k_p`` (after 4.2-4.3); wherever the printed value keeps the sum <= 1
  (e.g. the thesis' Tables 4.5/4.6) it is used unchanged.
* In the air (at emission, after leaving a surface) neither flowing nor settling is possible;
  the roulette there picks straight with probability k_s / (k_s + k_p), else parabolic.
* The flow ray starts at ``x + eps n`` and points along ``h t - 2 eps n`` (t: the tangential
  direction of velocity plus gravity), so on a plane it lands about h/2 ahead; the printed
  ``w = v - h n`` lands only ``eps`` ahead. That ray meets a convex surface only where its
  radius of curvature exceeds ``h^2 / (2 eps)`` (5 h at the default eps = h / 10): round a
  tighter bend (a pipe, a rounded edge) the film would be shed. Where the flow ray misses, a
  second ray from the tip of the step ``x + eps n + h t`` looks back across the corner along
  ``-(n + t)`` (length 2 h), so the film runs round convex edges; only if that misses too does
  the particle fall with velocity along gravity (as in F17). A film on a surface that faces
  down (normal . gravity direction > ``DRIP_COSINE`` = 0.2, the underside of an overhang)
  drips: it falls from there without a flow ray.
* The surface reflectance can depend on the material present (F17 4.5: "as the surface gets
  more saturated with water, the flow probability is increased"): Delta = clip(Delta_0 +
  sum_c gain_c m_c, 0, 1).
* Deposit and pick-up have separate transfer factors per channel (F17 uses one c_i for both,
  which would let a rain drop pick up the metal itself).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from decaysim.core.atlas import MaterialAtlas
from decaysim.core.conditions import Conditions
from decaysim.core.units import unit_rows
from decaysim.geometry.surface import SurfaceMesh
from decaysim.solvers.base import Solver
from decaysim.solvers.weathering.deposit import Depositor
from decaysim.solvers.weathering.gammatons import (
    COMPACT_BELOW,
    CURVED,
    DEAD,
    FLOW,
    STRAIGHT,
    Gammatons,
    GammatonTracer,
    Wavefront,
    launch_steps,
)
from decaysim.solvers.weathering.params import SourceParams, WeatheringParams

# ============================================================================================
# particles


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to unit ``n`` (3,) and to each other."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t = unit_rows(np.cross(n, a))
    return t, np.cross(n, t)


def _sphere_directions(rng, n: int) -> np.ndarray:
    return unit_rows(rng.normal(size=(n, 3)))


def emit(
    src: SourceParams, rng: np.random.Generator, centre: np.ndarray, radius: float, splat_index: int
) -> Gammatons:
    """New gamma-tons from one source (F17 4.2.1); the scene bounding sphere is
    (centre, radius) [m]."""
    n = src.count
    normal = None
    if src.kind == "point":
        p = np.repeat(src.position[None], n, axis=0)
    elif src.kind == "sphere":
        d = _sphere_directions(rng, n)
        p = src.position + d * (src.radius * np.cbrt(rng.random(n)))[:, None]
        normal = d
    elif src.kind == "disk":
        t, b = _basis(src.normal)
        r = src.radius * np.sqrt(rng.random(n))
        phi = 2 * np.pi * rng.random(n)
        p = src.position + (r * np.cos(phi))[:, None] * t + (r * np.sin(phi))[:, None] * b
        normal = np.repeat(src.normal[None], n, axis=0)
    elif src.kind == "quad":
        a, b = rng.random(n) - 0.5, rng.random(n) - 0.5
        p = src.position + a[:, None] * src.edge_u + b[:, None] * src.edge_v
        normal = np.repeat(unit_rows(np.cross(src.edge_u, src.edge_v))[None], n, axis=0)
    else:  # environment: parallel rain over the scene's cross-section, or inward from a sphere
        if src.velocity == "fixed":
            t, b = _basis(src.direction)
            r = radius * np.sqrt(rng.random(n))
            phi = 2 * np.pi * rng.random(n)
            p = (
                centre
                - 1.05 * radius * src.direction
                + (r * np.cos(phi))[:, None] * t
                + (r * np.sin(phi))[:, None] * b
            )
        else:
            out = _sphere_directions(rng, n)
            p = centre + 1.05 * radius * out
            normal = -out
    if src.velocity == "fixed":
        d = np.repeat(src.direction[None], n, axis=0)
    elif src.velocity == "normal":
        d = normal
    else:
        d = _sphere_directions(rng, n)
        if src.kind == "environment":  # random but into the scene
            d = np.where((np.einsum("ij,ij->i", d, normal) < 0)[:, None], -d, d)
    size = rng.uniform(src.size[0], src.size[1], n)
    k = np.repeat(src.motion[None], n, axis=0)
    return Gammatons(
        p=p,
        v=d * src.speed,
        k=k,
        s=np.repeat(src.carry[None], n, axis=0),
        size=size,
        splat=np.full(n, splat_index),
        state=_air_state(k, rng),
        normal=np.zeros((n, 3)),
        face=np.full(n, -1),
        bary=np.zeros((n, 3)),
    )


def _contacts(g: Gammatons) -> dict:
    """The contact fields of ``g`` that a deposit needs (see ``WeatheringSolver._deposit``)."""
    return {"face": g.face, "bary": g.bary, "size": g.size, "splat": g.splat}


def _air_state(k: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Motion state in the air by Russian roulette (eq. 4.1) restricted to straight/parabolic."""
    ks, kp = k[:, 0], k[:, 1]
    return np.where(rng.random(len(k)) * (ks + kp) < ks, STRAIGHT, CURVED)


# ============================================================================================
# the solver


@dataclass
class Ledger:
    """Material accounting since the solver was built, per channel [kg].

    ``emitted = carried + deposited + escaped`` holds after every step (F17 4.2.2: material is
    conserved, carried or on a surface); ``deposited`` is the net of deposits minus pick-ups.
    ``rules`` is the net change the ageing rules made (negative: removed, e.g. evaporation);
    the atlas holds ``initial + deposited + rules``.
    """

    emitted: np.ndarray
    deposited: np.ndarray
    escaped: np.ndarray
    rules: np.ndarray
    carried: np.ndarray
    initial: np.ndarray


@dataclass
class PassStats:
    """Counts and timing of one tracing pass."""

    particles: int = 0
    steps: int = 0  # wavefront steps (the most segments any particle cast)
    segments: int = 0  # ray segments cast (one per live particle per step)
    contacts: int = 0  # surface interactions
    deposits: int = 0  # deposit events (contacts with material to move, and settling)
    launches: int = 0  # tracing kernel launches
    seconds_trace: float = 0.0  # tracing kernels [s]
    seconds_deposit: float = 0.0  # footprints and atlas updates [s]
    seconds_total: float = 0.0
    #: (steps,) particles advanced at each wavefront step (sums to ``segments``)
    live_per_step: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def retire(self, done) -> None:
        """Count the segments and contacts of particles that are done (``done.steps`` and
        ``done.contacts``: their ``mi.UInt32`` counters, e.g. a :class:`Wavefront`)."""
        steps = done.steps.numpy().astype(np.int64)
        contacts = done.contacts.numpy().astype(np.int64)
        per_step = np.bincount(steps, minlength=len(self.live_per_step) + 1)[::-1].cumsum()[::-1][
            1:
        ]
        self.live_per_step = np.pad(
            self.live_per_step, (0, len(per_step) - len(self.live_per_step))
        )
        self.live_per_step += per_step
        self.steps = len(self.live_per_step)
        self.segments += int(steps.sum())
        self.contacts += int(contacts.sum())


class WeatheringSolver(Solver):
    """Gamma-ton weathering on a UV-mapped surface (F17 4.2-4.3).

    ``WeatheringSolver(body, params=...)`` where ``body`` is a ``LayeredBody`` (its skin is
    traced; :attr:`body`) or a bare :class:`SurfaceMesh` with UVs (:attr:`body` is None). Reads
    ``state.time`` (the pass's seed), ``state.skin_vertex_position`` (the deformed skin is
    traced, :meth:`set_positions`) and reads and writes ``state.atlas_material`` (channel ->
    (R, R) density [kg/m^2], :class:`decaysim.core.atlas.MaterialAtlas`). Atlas densities stay
    per rest-skin area: a deposit's footprint is laid out on the deformed surface, its amount is
    conserved in the atlas. Gravity is :attr:`Conditions.gravity_body` [m/s^2] of the
    conditions (:meth:`set_conditions`). After each :meth:`step`, :attr:`last_stats` holds the
    :class:`PassStats` fields of its tracing pass.
    """

    reads = ("time", "atlas_material", "skin_vertex_position")
    writes = ("atlas_material",)

    def __init__(self, body, *, params: WeatheringParams):
        self.body = None if isinstance(body, SurfaceMesh) else body
        surface = body if self.body is None else body.skin
        self.surface, self.params = surface, params
        C = len(params.channels)
        self.atlas = MaterialAtlas.for_surface(surface, params.channels, params.resolution)
        for c in range(C):
            if params.initial[c] > 0:
                self.atlas.fill(params.channels[c], params.initial[c])
        splats = list(dict.fromkeys(s.splat for s in params.sources)) or ["round"]
        self._splat_index = {name: i for i, name in enumerate(splats)}
        max_size = max(float(s.size[1]) for s in params.sources) if params.sources else 0.01
        self.depositor = Depositor(surface, self.atlas, params.deposit_mode, splats, max_size)
        self.tracer = GammatonTracer(
            surface.faces, self.depositor.uv_tri, self.atlas.nearest_covered, params
        )
        self.tracer.set_gravity(self.conditions.gravity_body)
        self.positions = None
        self.set_positions(surface.vertices)
        R = params.resolution
        #: (R^2, 3) surface reflectance texture (Delta_s, Delta_p, Delta_f), F17 4.2.1
        self.reflectance = np.repeat(params.delta[None], R * R, axis=0)
        self.rng = np.random.default_rng(params.seed)
        zeros = np.zeros(C)
        self.ledger = Ledger(
            zeros.copy(),
            zeros.copy(),
            zeros.copy(),
            zeros.copy(),
            zeros.copy(),
            self.atlas.totals(),
        )

    def set_positions(self, vertices: np.ndarray) -> None:
        """Trace and deposit on the surface with ``vertices`` (n, 3) [m] (same faces and UVs).

        Moves the vertices of the Mitsuba mesh in place (no scene rebuild) and the depositor's
        triangles; nothing happens when the positions did not change.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        if self.positions is not None and np.array_equal(vertices, self.positions):
            return
        if vertices.shape != self.surface.vertices.shape or not np.isfinite(vertices).all():
            raise ValueError(
                f"skin positions must be finite, shape {self.surface.vertices.shape}; "
                f"got shape {vertices.shape}"
            )
        self.positions = vertices.copy()
        self.depositor.set_vertices(vertices)
        lo, hi = vertices.min(0), vertices.max(0)
        self.centre = 0.5 * (lo + hi)
        self.radius = 0.5 * float(np.linalg.norm(hi - lo))
        self.tracer.set_geometry(vertices, self.depositor.normal, self.centre, self.radius)

    # ---------------------------------------------------------------- solver protocol
    def set_conditions(self, conditions: Conditions) -> None:
        """Adopt ``conditions``: the tracer falls along their gravity in the body frame."""
        super().set_conditions(conditions)
        self.tracer.set_gravity(self.conditions.gravity_body)

    def initialise(self, state) -> None:
        """Put the initial atlas (``[atlas].initial`` densities) into the state unless it has
        one."""
        if not state.atlas_material:
            state.atlas_material = self.atlas.to_dict()

    def step(self, state, dt: float) -> None:
        """One weathering step on the current skin: a tracing pass, then the ageing rules over
        ``dt`` [s].

        The pass's random numbers are seeded by (``seed``, ``state.time``), so a resumed run
        traces the same gamma-tons as an uninterrupted one. The pass's :class:`PassStats` go to
        :attr:`last_stats` (as a dict).
        """
        if state.atlas_material:
            self.atlas.load_dict(state.atlas_material)
        if state.skin_vertex_position is not None:
            self.set_positions(state.skin_vertex_position)
        self.rng = np.random.default_rng([self.params.seed, int(round(state.time * 1e3))])
        stats = self.trace_pass()
        self.apply_rules(dt)
        state.atlas_material = self.atlas.to_dict()
        self.__dict__["_last_stats"] = dataclasses.asdict(stats)

    # ---------------------------------------------------------------- first pass
    def emit(self) -> Gammatons:
        parts = [
            emit(s, self.rng, self.centre, self.radius, self._splat_index[s.splat])
            for s in self.params.sources
        ]
        g = Gammatons.concat(parts)
        self.ledger.emitted += g.s.sum(0)
        self.ledger.carried += g.s.sum(0)
        return g

    def trace_pass(self, particles: Gammatons | None = None, on_step=None) -> PassStats:
        """Trace one pass of gamma-tons (default: a fresh emission from every source) to the end.

        Each kernel launch advances every particle by up to :func:`launch_steps` segments, until
        it is finished, out of steps, or has material to exchange; then the exchanges are done,
        finished particles dropped, and the rest launched again. With ``on_step(solver,
        particles)`` every launch advances one segment instead and the callback gets a numpy
        :class:`Gammatons` snapshot after every wavefront step (finished particles have state
        DEAD and carry nothing).
        """
        import drjit as dr

        t0 = time.perf_counter()
        stats = PassStats()
        g = self.emit() if particles is None else particles
        stats.particles = len(g)
        self._upload_reflectance()
        self.tracer.set_loaded(g.s)
        wf = Wavefront.from_numpy(g, int(self.rng.integers(2**63)))
        # deposits booked by the kernel wait for the end of the pass (one batch): nothing reads
        # the atlas during the pass (no pick-up, reflectance independent of the atlas), except
        # an on_step callback, for which they are recorded after every launch
        booked = [] if on_step is None else None
        while True:
            t1 = time.perf_counter()
            wf = self.tracer.run(wf, 1 if on_step is not None else launch_steps(stats.launches))
            dr.sync_thread()  # LLVM kernels run asynchronously: time the launch itself
            stats.seconds_trace += time.perf_counter() - t1
            stats.launches += 1
            escaped = self.tracer.take_escaped()
            self.ledger.escaped += escaped
            self.ledger.carried -= escaped
            self._deposit_booked(wf, stats, booked)
            self._exchange_pending(wf, stats)
            if on_step is not None:
                on_step(self, wf.numpy())
            going = wf.live() & (wf.steps < self.params.max_steps)
            count = dr.count(going)[0]
            if count == 0:
                break
            if count < COMPACT_BELOW * len(wf):
                wf = self._retire(wf, going, stats)
        wf = self._retire(wf, wf.live(), stats)  # out of steps: flowing ones settle, others escape
        g = wf.numpy()
        on_surface = g.state == FLOW
        settled = g.take(on_surface)
        t1 = time.perf_counter()
        events = [{**_contacts(settled), "give": settled.s}] + (booked or [])
        give = np.concatenate([e.pop("give") for e in events])
        contacts = {key: np.concatenate([e[key] for e in events]) for key in events[0]}
        self._deposit(contacts, give, np.zeros_like(give))
        stats.seconds_deposit += time.perf_counter() - t1
        stats.deposits += len(settled)
        self._escape(g.s[~on_surface])
        stats.retire(wf)
        stats.seconds_total = time.perf_counter() - t0
        return stats

    def _retire(self, wf: Wavefront, keep, stats: PassStats) -> Wavefront:
        """Count the particles outside ``keep`` (``mi.Bool``) as done; return the others."""
        from types import SimpleNamespace

        import drjit as dr

        done = dr.compress(~keep)  # only their counters are needed, not the whole state
        counters = (
            dr.gather(type(wf.steps), wf.steps, done),
            dr.gather(type(wf.contacts), wf.contacts, done),
        )
        dr.eval(counters)
        stats.retire(SimpleNamespace(steps=counters[0], contacts=counters[1]))
        return wf.take(dr.compress(keep))

    def _exchange_pending(self, wf: Wavefront, stats: PassStats) -> None:
        """Material transport at the contacts the kernel left pending (F17 4.2.2), in place.

        Deposit ``c_i s_i`` (everything when settling: those are DEAD already) and pick up
        ``c_i m_i``; the particles' loads are updated on the device.
        """
        from decaysim.core.backend import mitsuba

        mi = mitsuba()
        import drjit as dr

        index = dr.compress(wf.pending)
        if dr.width(index) == 0:
            return
        t0 = time.perf_counter()
        g = wf.take(index).numpy()
        p = self.params
        settle = (g.state == DEAD)[:, None]
        give = np.where(settle, g.s, g.s * p.deposit_factor)
        take = np.where(settle, 0.0, p.pickup_factor)
        s = g.s + self._deposit(_contacts(g), give, take) - give
        for c in range(s.shape[1]):
            dr.scatter(wf.s[c], mi.Float64(s[:, c]), index)
        dr.scatter(wf.pending, False, index)
        stats.deposits += len(g)
        stats.seconds_deposit += time.perf_counter() - t0

    def _deposit_booked(self, wf: Wavefront, stats: PassStats, later: list | None) -> None:
        """Record the deposits the tracing kernel booked in its last launch (no pick-up), or
        append them to ``later`` (a list) to record in one batch."""
        t0 = time.perf_counter()
        events = self.tracer.take_deposits(wf)
        if events is not None:
            stats.deposits += len(events["give"])
            if later is not None:
                later.append(events)
            else:
                give = events.pop("give")
                self._deposit(events, give, np.zeros_like(give))
        stats.seconds_deposit += time.perf_counter() - t0

    def _deposit(self, contacts: dict, give: np.ndarray, take: np.ndarray) -> np.ndarray:
        """Deposit ``give`` (k, C) [kg] and pick up fractions ``take`` (k, C) at ``contacts``
        (``face`` (k,), ``bary`` (k, 3), ``size`` (k,) [m], ``splat`` (k,)).

        Books the ledger, refreshes the reflectance texture where the atlas changed, and
        returns the picked-up amounts (k, C) [kg].
        """
        face, bary = contacts["face"], contacts["bary"]
        if len(face) == 0:
            return np.zeros_like(give)
        x = np.einsum("kc,kcd->kd", bary, self.depositor.tri[face])
        fp = self.depositor.footprint(x, face, bary, contacts["size"], contacts["splat"])
        picked = self.depositor.exchange(fp, give, take)
        net = give.sum(0) - picked.sum(0)
        self.ledger.deposited += net
        self.ledger.carried -= net
        if self.params.delta_gain.any():
            texels = np.unique(fp.texel)
            self.tracer.set_reflectance(self._reflectance(texels), texels)
        return picked

    def _upload_reflectance(self) -> None:
        """Give the tracer the reflectance texture at the start of a pass; without gains (the
        texture does not depend on the atlas) only when :attr:`reflectance` changed since the
        last upload."""
        if self.params.delta_gain.any():
            self.tracer.set_reflectance(self._reflectance())
            return
        last = self.__dict__.get("_uploaded")
        if last is None or not np.array_equal(last, self.reflectance):
            self.tracer.set_reflectance(self._reflectance())
            self.__dict__["_uploaded"] = self.reflectance.copy()

    def _reflectance(self, texels: np.ndarray | None = None) -> np.ndarray:
        """(k, 3) Delta = clip(Delta_0 + sum_c gain_c m_c, 0, 1)
        at ``texels`` (default: all) [1]."""
        texels = slice(None) if texels is None else texels
        delta = self.reflectance[texels]
        if self.params.delta_gain.any():
            delta = delta + (self.params.delta_gain.T @ self.atlas.flat[:, texels]).T
        return np.clip(delta, 0.0, 1.0)

    def _escape(self, carried: np.ndarray) -> None:
        """Book the material (n, C) [kg] of particles that left the scene."""
        self.ledger.escaped += carried.sum(0)
        self.ledger.carried -= carried.sum(0)

    # ---------------------------------------------------------------- second pass
    def apply_rules(self, dt: float) -> None:
        """Integrate the ageing rules over ``dt`` [s] on every chart texel (RK4, clamped at 0)."""
        if not self.params.rules or dt <= 0:
            return
        before = self.atlas.totals()
        covered = self.atlas.texel_face.ravel() >= 0
        m = self.atlas.flat[:, covered]
        h = dt / self.params.rule_substeps

        def rate(x):
            return sum(rule.derivative(x) for rule in self.params.rules)

        for _ in range(self.params.rule_substeps):
            k1 = rate(m)
            k2 = rate(m + 0.5 * h * k1)
            k3 = rate(m + 0.5 * h * k2)
            k4 = rate(m + h * k3)
            m = np.maximum(m + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0)
        self.atlas.flat[:, covered] = m
        self.ledger.rules += self.atlas.totals() - before


# ============================================================================================
# whole runs: the schedule of `decaysim weather` and the validation


def run_schedule(solver: WeatheringSolver, passes: int, dt: float) -> list[PassStats]:
    """``passes`` rounds of (tracing pass, ageing rules over ``dt`` [s]) (F17 4.2: two passes)."""
    stats = []
    for _ in range(int(passes)):
        stats.append(solver.trace_pass())
        solver.apply_rules(dt)
    return stats
