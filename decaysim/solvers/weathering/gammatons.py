"""Gamma-ton particles and their tracing kernel on Dr.Jit/Mitsuba (F17 4.2.1, Table 4.1).

A wavefront of gamma-tons lives on the Dr.Jit device as a :class:`Wavefront` (struct of arrays)
for a whole pass. :meth:`GammatonTracer.run` advances it in one symbolic ``dr.while_loop``: each
iteration casts one segment per particle (``scene.ray_intersect_preliminary``, Embree on the
CPU; a flowing particle that lost the surface casts a second, wrap ray round the edge) and
applies the surface reaction in the same kernel: reflectance lookup (eqs. 4.2-4.4), Russian
roulette (eq. 4.1, per-particle PCG32 streams), new velocity and motion state, and the booking of
escaped material (``dr.scatter_reduce``). A particle leaves the loop when it is finished, runs
out of steps, or has material to exchange with the surface (``pending``): that exchange is done
on the host by :class:`decaysim.solvers.weathering.deposit.Depositor`, for the pending particles
only, and the loop is launched again. Passes with nothing to deposit run as a single kernel.

:class:`Gammatons` is the same state as numpy arrays: emission builds it, ``on_step`` callbacks
and tests read it.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from decaysim.core.backend import mitsuba
from decaysim.solvers.jit_arrays import _aligned

STRAIGHT, CURVED, FLOW, DEAD = 0, 1, 2, 3
REFLECT, BOUNCE, FLOWING, SETTLE = 0, 1, 2, 3
DRIP_COSINE = 0.2
"""A flowing particle drips off (falls) where its surface faces down, the cosine between the
surface normal and gravity above this [1] (about 12 degrees past vertical: vertical walls and
their bumps hold the film, the underside of an overhang does not)."""
COMPACT_BELOW = 0.9
"""Between launches, finished particles are dropped once fewer than this share is still going."""


def launch_steps(launch: int) -> int:
    """Segments per particle in kernel launch ``launch`` (0, 1, ...) of a pass: 2, 4, ... 32.

    A launch lasts as long as the longest path in each SIMD packet, and most gamma-tons finish
    within a few segments: short first launches, each followed by compaction, keep the packets
    full (measured on the prop: 1.5x the throughput of one launch per pass).
    """
    return min(2 << launch, 32)


def _modules():
    """(mitsuba, drjit) with the project's variant active: the active variant once one is set
    (what :func:`decaysim.core.backend.mitsuba` returns then, without its checks: the kernels
    call this hundreds of times per pass)."""
    mi = sys.modules.get("mitsuba")
    if mi is None or mi.variant() is None:
        mi = mitsuba()
    import drjit as dr

    return mi, dr


# ============================================================================================
# particle state


@dataclass
class Gammatons:
    """A wavefront of gamma-tons (F17 Table 4.1) as numpy arrays over n particles.

    Attributes:
        p: (n, 3) position [m]; on the surface for flowing particles.
        v: (n, 3) velocity [m/s].
        k: (n, 3) motion probabilities k_s, k_p, k_f.
        s: (n, C) carried material [kg].
        size: (n,) depositing square edge [m].
        splat: (n,) splat index.
        state: (n,) STRAIGHT | CURVED | FLOW | DEAD (settled or escaped, carries nothing).
        normal: (n, 3) surface normal of the last contact (flowing particles).
        face: (n,) face of the last contact, -1 before the first.
        bary: (n, 3) barycentrics of ``p`` on ``face``.
    """

    p: np.ndarray
    v: np.ndarray
    k: np.ndarray
    s: np.ndarray
    size: np.ndarray
    splat: np.ndarray
    state: np.ndarray
    normal: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    def __len__(self) -> int:
        return len(self.p)

    def take(self, index) -> Gammatons:
        return Gammatons(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    @classmethod
    def concat(cls, parts: list[Gammatons]) -> Gammatons:
        return cls(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__)
        )


@dataclass
class Wavefront:
    """The gamma-tons of :class:`Gammatons` as Dr.Jit arrays, plus the loop bookkeeping.

    Attributes:
        p, v, normal: ``mi.Vector3f`` position [m], velocity [m/s], last contact normal.
        k: ``mi.Vector3d`` motion probabilities.
        s: list of C ``mi.Float64`` carried material [kg].
        size: ``mi.Float64`` depositing square edge [m].
        splat, state, face: ``mi.UInt32``.
        bary: ``mi.Vector2f`` barycentrics (b1, b2) of the last contact.
        steps: ``mi.UInt32`` segments cast so far; contacts: ``mi.UInt32`` surface hits so far.
        rng: ``mi.PCG32`` one random stream per particle.
        pending: ``mi.Bool`` a contact with material to exchange waits for the host.
    """

    p: object
    v: object
    k: object
    s: list
    size: object
    splat: object
    state: object
    normal: object
    face: object
    bary: object
    steps: object
    contacts: object
    rng: object
    pending: object

    @classmethod
    def from_numpy(cls, g: Gammatons, seed: int) -> Wavefront:
        """Upload ``g``; particle i draws from PCG32 stream i of the pass seed ``seed``."""
        mi, dr = _modules()
        n = len(g)

        def vec(a, kind, dtype):
            return kind(*(_aligned(a[:, j], dtype) for j in range(a.shape[1])))

        return cls(
            p=vec(g.p, mi.Vector3f, np.float32),
            v=vec(g.v, mi.Vector3f, np.float32),
            k=vec(g.k, mi.Vector3d, np.float64),
            s=[mi.Float64(_aligned(g.s[:, c], np.float64)) for c in range(g.s.shape[1])],
            size=mi.Float64(_aligned(g.size, np.float64)),
            splat=mi.UInt32(_aligned(g.splat, np.uint32)),
            state=mi.UInt32(_aligned(g.state, np.uint32)),
            normal=vec(g.normal, mi.Vector3f, np.float32),
            face=mi.UInt32(_aligned(np.maximum(g.face, 0), np.uint32)),
            bary=vec(g.bary[:, 1:], mi.Vector2f, np.float32),
            steps=dr.zeros(mi.UInt32, n),
            contacts=dr.zeros(mi.UInt32, n),
            rng=mi.PCG32(n, mi.UInt64(seed), dr.arange(mi.UInt64, n)),
            pending=dr.zeros(mi.Bool, n),
        )

    def __len__(self) -> int:
        import drjit as dr

        return dr.width(self.state)

    def numpy(self) -> Gammatons:
        """A numpy snapshot (faces of particles that never touched the surface read 0)."""
        n = len(self)

        def rows(a, m=3):
            return np.asarray(a.numpy(), dtype=np.float64).reshape(m, n).T

        b = rows(self.bary, 2)
        return Gammatons(
            p=rows(self.p),
            v=rows(self.v),
            k=rows(self.k),
            s=np.asarray([c.numpy() for c in self.s], dtype=np.float64).reshape(len(self.s), n).T,
            size=self.size.numpy(),
            splat=self.splat.numpy().astype(np.int64),
            state=self.state.numpy().astype(np.int64),
            normal=rows(self.normal),
            face=self.face.numpy().astype(np.int64),
            bary=np.concatenate([1.0 - b.sum(1, keepdims=True), b], axis=1),
        )

    def take(self, index) -> Wavefront:
        """The particles at ``index`` (``mi.UInt32``), evaluated."""
        _, dr = _modules()
        out = dr.gather(Wavefront, self, index)
        dr.eval(out)
        return out

    def live(self):
        """``mi.Bool``: not finished (settled or escaped)."""
        return self.state != DEAD


@dataclass
class _DepositEvents:
    """Deposits booked by one kernel launch, at slot ``lane * stride + segment``."""

    valid: object
    face: object
    bary: object
    give: list
    start: object
    stride: object
    lane: object


@dataclass
class _CastSegments:
    """The rays one kernel launch cast (``GammatonTracer.segments``): per segment the first ray
    and the wrap ray (maxt 0 where none was cast), each as (origin, direction, maxt)."""

    first: tuple
    wrap: tuple
    start: object
    stride: object
    lane: object


# ============================================================================================
# surface reactions (eqs. 4.1-4.4), shared by the kernel and the numpy entry point


def updated_probabilities(k, delta):
    """Motion probabilities after a contact (eqs. 4.2-4.4, 4.4 capped so the sum <= 1).

    ``k`` and ``delta`` are ``mi.Vector3d``: (k_s, k_p, k_f) and (Delta_s, Delta_p, Delta_f) in
    [0, 1]. Returns ``mi.Vector3d``.
    """
    _, dr = _modules()
    ks = dr.maximum(k.x - delta.x, 0.0)
    kp = dr.maximum(k.y - delta.y, 0.0)
    kf = dr.minimum(dr.maximum(k.z + kp - delta.z, 0.0), 1.0 - ks - kp)
    return type(k)(ks, kp, kf)


def update_probabilities(k: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """numpy entry to :func:`updated_probabilities`: ``k``, ``delta`` (n, 3) -> (n, 3)."""
    mi, _ = _modules()

    def vec(a):
        return mi.Vector3d(*(np.ascontiguousarray(a[:, j], dtype=np.float64) for j in range(3)))

    return np.asarray(updated_probabilities(vec(k), vec(delta)).numpy()).T.reshape(-1, 3)


def reaction(k, r):
    """REFLECT, BOUNCE, FLOWING or SETTLE by Russian roulette (eq. 4.1) for ``r`` in [0, 1)."""
    mi, dr = _modules()
    c1 = k.x + k.y
    return dr.select(
        r < k.x,
        mi.UInt32(REFLECT),
        dr.select(
            r < c1,
            mi.UInt32(BOUNCE),
            dr.select(r < c1 + k.z, mi.UInt32(FLOWING), mi.UInt32(SETTLE)),
        ),
    )


def _unit(x):
    """``x`` / |x|, and 0 for x = 0 (Dr.Jit 3-vectors)."""
    _, dr = _modules()
    return x * dr.rcp(dr.maximum(dr.norm(x), 1e-30))


# ============================================================================================
# the tracer


def tracing_scene(vertices: np.ndarray, faces: np.ndarray, name: str = "surface"):
    """A Mitsuba scene holding one mesh ``vertices`` (n, 3) [m], ``faces`` (m, 3) for ray
    queries."""
    mi, _ = _modules()
    mesh = mi.Mesh(name, len(vertices), len(faces), props=mi.Properties())
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(vertices.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    params.update()
    return mi.load_dict({"type": "scene", "surface": mesh})


class GammatonTracer:
    """Traces wavefronts of gamma-tons over one UV-mapped mesh (F17 4.2.1).

    Args:
        faces: (m, 3) triangle vertex indices.
        uv_tri: (m, 3, 2) texture coordinates of each triangle's corners.
        nearest_covered: (R^2,) chart texel nearest to each atlas texel
            (:attr:`decaysim.core.atlas.MaterialAtlas.nearest_covered`).
        params: the :class:`decaysim.solvers.weathering.params.WeatheringParams`.

    Geometry is set by :meth:`set_geometry` (the rest or the deformed skin), the reflectance
    texture by :meth:`set_reflectance`, gravity by :meth:`set_gravity`; all three before
    :meth:`run`. ``escaped`` (C,) [kg] accumulates the material of particles that left the scene.
    """

    def __init__(self, faces: np.ndarray, uv_tri: np.ndarray, nearest_covered: np.ndarray, params):
        mi, dr = _modules()
        self.params = params
        self.faces = faces
        self.resolution = int(round(np.sqrt(len(nearest_covered))))
        self.uv = mi.Vector2f(
            *(np.ascontiguousarray(uv_tri.reshape(-1, 2)[:, j], dtype=np.float32) for j in range(2))
        )
        self.nearest_covered = mi.UInt32(nearest_covered.astype(np.uint32))
        self.scene = None
        self.escaped = dr.zeros(mi.Float64, len(params.channels))
        #: contacts deposit in the kernel: nothing is picked up and the reflectance does not
        #: depend on the atlas, so no contact needs the atlas' current state
        #: a list to record the segments of every launch in, as (first, wrap, count, stride),
        #: first and wrap rays each (o, d, maxt) (wrap maxt 0: none cast): segment j of
        #: particle i at slot ``i * stride + j`` (the weathering benchmark's replay)
        self.segments = None
        #: channels the particles of a pass may carry (:meth:`set_loaded`; default all): only
        #: these give material in the kernel's deposits
        self.loaded = set(range(len(params.channels)))
        self.records_deposits = not (
            (np.asarray(params.pickup_factor) > 0).any() or np.asarray(params.delta_gain).any()
        )

    # ---------------------------------------------------------------- inputs
    def set_geometry(
        self, vertices: np.ndarray, face_normal: np.ndarray, centre: np.ndarray, radius: float
    ) -> None:
        """Trace against ``vertices`` (n, 3) [m] from now on; ``face_normal`` (m, 3) unit.

        The first call builds the scene; later ones move its vertices in place
        (``mi.traverse`` + ``update``: Embree refits, no scene rebuild). (centre, radius) [m] is
        the bounding sphere used for the escape test.
        """
        mi, dr = _modules()
        if self.scene is None:
            self.scene = tracing_scene(vertices, self.faces)
            self._scene_params = mi.traverse(self.scene)
        else:
            self._scene_params["surface.vertex_positions"] = mi.Float(
                vertices.astype(np.float32).ravel()
            )
            self._scene_params.update()
        self.face_normal = mi.Vector3f(
            *(np.ascontiguousarray(face_normal[:, j], dtype=np.float32) for j in range(3))
        )
        self.centre = mi.Vector3f(*(dr.opaque(mi.Float, float(c)) for c in centre))
        self.radius2 = dr.opaque(mi.Float, float(radius) ** 2)

    def set_gravity(self, gravity: np.ndarray) -> None:
        """Trace under ``gravity`` [m/s^2], shape (3,), in the frame of the traced vertices.

        Sets the speed floor ``v_floor = sqrt(|g| h)`` [m/s] of the segment time step too.
        """
        self.gravity = np.array(gravity, dtype=np.float64)
        self.v_floor = float(np.sqrt(np.linalg.norm(self.gravity) * self.params.segment_length))

    def set_reflectance(self, delta: np.ndarray, texels: np.ndarray | None = None) -> None:
        """Surface reflectance (Delta_s, Delta_p, Delta_f) in [0, 1]: (R^2, 3), or (k, 3) at
        ``texels``."""
        mi, dr = _modules()
        values = mi.Vector3d(
            *(np.ascontiguousarray(delta[:, j], dtype=np.float64) for j in range(3))
        )
        if texels is None:
            self.delta = values
        else:
            dr.scatter(self.delta, values, mi.UInt32(texels.astype(np.uint32)))
        dr.eval(self.delta)

    def set_loaded(self, loads: np.ndarray) -> None:
        """The particles about to be traced carry ``loads`` (n, C) [kg]: channels none of them
        carries (nothing is picked up where deposits are booked in the kernel) give nothing."""
        self.loaded = set(np.flatnonzero((np.asarray(loads) > 0).any(0)).tolist())

    def take_escaped(self) -> np.ndarray:
        """(C,) material [kg] that escaped since the last call; resets the accumulator."""
        mi, dr = _modules()
        out = self.escaped.numpy().astype(np.float64)
        self.escaped = dr.zeros(mi.Float64, len(out))
        return out

    # ---------------------------------------------------------------- tracing
    def run(self, wf: Wavefront, per_launch: int) -> Wavefront:
        """Advance every live, non-pending particle by up to ``per_launch`` segments (one
        kernel).

        With :attr:`records_deposits` the kernel also books its deposits (see
        :meth:`take_deposits`) instead of leaving them pending.
        """
        mi, dr = _modules()
        stride = dr.opaque(mi.UInt32, per_launch)
        limit = dr.minimum(wf.steps + stride, self.params.max_steps)
        if self.records_deposits:
            cap = len(wf) * per_launch
            self._events = _DepositEvents(
                valid=dr.zeros(mi.UInt32, cap),
                face=dr.empty(mi.UInt32, cap),
                bary=dr.empty(mi.Vector2f, cap),
                give=[
                    dr.empty(mi.Float64, cap) if c in self.loaded else None
                    for c in range(len(self.params.channels))
                ],
                start=wf.steps,
                stride=stride,
                lane=dr.arange(mi.UInt32, len(wf)),
            )

        def cond(w, limit):
            return w.live() & ~w.pending & (w.steps < limit)

        if self.segments is not None:
            cap = len(wf) * per_launch
            self._cast = _CastSegments(
                first=(
                    dr.empty(mi.Vector3f, cap),
                    dr.empty(mi.Vector3f, cap),
                    dr.empty(mi.Float, cap),
                ),
                wrap=(
                    dr.empty(mi.Vector3f, cap),
                    dr.empty(mi.Vector3f, cap),
                    dr.empty(mi.Float, cap),
                ),
                start=wf.steps,
                stride=stride,
                lane=dr.arange(mi.UInt32, len(wf)),
            )
        wf, _ = dr.while_loop((wf, limit), cond, lambda w, limit: (self._segment(w), limit))
        dr.eval(wf, self.escaped)
        if self.segments is not None:
            cast = self.__dict__.pop("_cast")
            dr.eval(cast.first, cast.wrap)
            count = wf.steps - cast.start
            dr.eval(count)
            self.segments.append((cast.first, cast.wrap, count, per_launch))
        return wf

    def take_deposits(self, wf: Wavefront) -> dict | None:
        """The deposits the last :meth:`run` booked, as numpy arrays ordered by particle, then
        segment: ``face`` (k,), ``bary`` (k, 3), ``size`` (k,) [m], ``splat`` (k,) and ``give``
        (k, C) [kg]; None without :attr:`records_deposits` or deposits."""
        mi, dr = _modules()
        ev = self.__dict__.pop("_events", None)
        if ev is None:
            return None
        dr.eval(ev.valid, ev.face, ev.bary, [g for g in ev.give if g is not None])
        index = dr.compress(ev.valid != 0)
        if dr.width(index) == 0:
            return None
        lane = index // ev.stride
        none = np.zeros(dr.width(index))  # a channel the particles do not carry
        b = np.asarray(dr.gather(mi.Vector2f, ev.bary, index).numpy(), np.float64)
        b = b.reshape(2, -1).T
        return {
            "face": dr.gather(mi.UInt32, ev.face, index).numpy().astype(np.int64),
            "bary": np.concatenate([1.0 - b.sum(1, keepdims=True), b], axis=1),
            "size": dr.gather(mi.Float64, wf.size, lane).numpy(),
            "splat": dr.gather(mi.UInt32, wf.splat, lane).numpy().astype(np.int64),
            "give": np.stack(
                [none if g is None else dr.gather(mi.Float64, g, index).numpy() for g in ev.give], 1
            ),
        }

    def _segment(self, w: Wavefront) -> Wavefront:
        """One segment and its contact for every particle of ``w`` (F17 4.2.1)."""
        mi, dr = _modules()
        p = self.params
        h, eps = p.segment_length, p.flow_offset
        gravity = mi.Vector3f(*(float(x) for x in self.gravity))
        gdir = _unit(gravity)
        speed = dr.norm(w.v)
        dt = h / dr.maximum(speed, self.v_floor)
        d = dr.select(speed > 0, w.v / speed, gdir)
        # flowing: velocity plus gravity projected into the tangent plane, the ray along
        # h t - 2 eps n from x + eps n (see the module notes of decaysim.solvers.weathering)
        flow = w.state == FLOW
        # a film on a surface that faces down drips off (no flow ray: it falls below)
        drip = flow & (dr.dot(w.normal, gdir) > DRIP_COSINE)
        vf = w.v + dt * gravity
        vt = vf - dr.dot(vf, w.normal) * w.normal
        v = dr.select(flow, vt, w.v)
        t = _unit(vt)
        ray_w = h * t - 2 * eps * w.normal
        o = dr.select(flow, w.p + eps * w.normal, w.p)
        d = dr.select(flow, _unit(ray_w), d)
        ray = mi.Ray3f(mi.Point3f(o), d)
        ray.maxt = dr.select(
            w.state == STRAIGHT,
            dr.inf,
            dr.select(flow, dr.select(drip, 0.0, 2 * dr.norm(ray_w)), h),
        )
        cast = ray.maxt > 0
        pi = self.scene.ray_intersect_preliminary(ray, active=cast)
        hit = cast & pi.is_valid()  # (the record of a lane not cast is undefined)
        # a flowing film that the flow ray lost (the surface curves away faster than the ray
        # descends, e.g. round an edge) looks back from the tip of the step, across the corner
        wrap = flow & ~drip & ~hit
        o2 = o + h * t
        d2 = _unit(-(w.normal + t))
        ray2 = mi.Ray3f(mi.Point3f(o2), d2)
        ray2.maxt = dr.select(wrap, 2 * h, 0.0)
        if self.segments is not None:
            log = self._cast
            slot = log.lane * log.stride + (w.steps - log.start)
            for (o_rec, d_rec, t_rec), r in ((log.first, ray), (log.wrap, ray2)):
                dr.scatter(o_rec, mi.Vector3f(r.o), slot)
                dr.scatter(d_rec, r.d, slot)
                dr.scatter(t_rec, r.maxt, slot)
        pi2 = self.scene.ray_intersect_preliminary(ray2, active=wrap)
        wrapped = wrap & pi2.is_valid()
        pi = dr.select(wrapped, pi2, pi)
        o, d = dr.select(wrapped, o2, o), dr.select(wrapped, d2, d)
        off_origin = w.p + eps * w.normal
        hit = hit | wrapped
        # misses: parabolic ones move on, flowing ones fall off along gravity, straight ones leave
        curved = (w.state == CURVED) & ~hit
        pos = dr.select(curved, w.p + h * d, w.p)
        v = dr.select(curved, v + dt * gravity, v)
        off = flow & ~hit
        pos = dr.select(off, off_origin, pos)
        v = dr.select(off, gdir * dr.maximum(dr.norm(v), self.v_floor), v)
        state = dr.select(off, mi.UInt32(CURVED), w.state)
        gone = ((w.state == STRAIGHT) & ~hit) | (curved & self._never_returns(pos, v, gravity))
        for c, load in enumerate(w.s):
            dr.scatter_reduce(dr.ReduceOp.Add, self.escaped, load, c, gone)
        s = [dr.select(gone, 0.0, load) for load in w.s]
        state = dr.select(gone, mi.UInt32(DEAD), state)
        # contacts
        x = o + pi.t * d
        n = dr.gather(mi.Vector3f, self.face_normal, pi.prim_index, hit)
        n = dr.select(dr.dot(n, d) > 0, -n, n)
        delta = dr.gather(mi.Vector3d, self.delta, self._texel(pi, hit), hit)
        k = updated_probabilities(w.k, delta)
        react = reaction(k, w.rng.next_float64(hit))
        vn = dr.dot(v, n)
        v_tan = v - vn * n
        v_new = dr.select(
            react == REFLECT,
            v - 2 * vn * n,
            dr.select(react == BOUNCE, v_tan - p.restitution * vn * n, v_tan),
        )
        state_new = dr.select(
            react == REFLECT,
            mi.UInt32(STRAIGHT),
            dr.select(
                react == BOUNCE,
                mi.UInt32(CURVED),
                dr.select(react == FLOWING, mi.UInt32(FLOW), mi.UInt32(DEAD)),
            ),
        )
        moves = hit & self._moves(s, react == SETTLE)
        if self.records_deposits:
            s = self._book_deposits(w, s, moves, react == SETTLE, pi)
        return Wavefront(
            p=dr.select(hit, dr.select(react == FLOWING, x, x + eps * n), pos),
            v=dr.select(hit, v_new, v),
            k=dr.select(hit, k, w.k),
            s=s,
            size=w.size,
            splat=w.splat,
            state=dr.select(hit, state_new, state),
            normal=dr.select(hit, n, w.normal),
            face=dr.select(hit, pi.prim_index, w.face),
            bary=dr.select(hit, mi.Vector2f(pi.prim_uv), w.bary),
            steps=w.steps + 1,
            contacts=w.contacts + dr.select(hit, mi.UInt32(1), mi.UInt32(0)),
            rng=w.rng,
            pending=moves if not self.records_deposits else dr.zeros(mi.Bool, dr.width(moves)),
        )

    def _never_returns(self, pos, v, gravity):
        """Outside the bounding sphere, moving out, on its downhill side and falling."""
        _, dr = _modules()
        rel = pos - self.centre
        return (
            (dr.dot(v, gravity) >= 0)
            & (dr.dot(rel, gravity) >= 0)
            & (dr.dot(rel, v) > 0)
            & (dr.squared_norm(rel) > self.radius2)
        )

    def _texel(self, pi, active):
        """Flat chart texel holding the contact (the atlas' ``texel_at`` on the device)."""
        mi, dr = _modules()
        b1, b2 = pi.prim_uv.x, pi.prim_uv.y
        corner = pi.prim_index * 3
        uv = (
            (1.0 - b1 - b2) * dr.gather(mi.Vector2f, self.uv, corner, active)
            + b1 * dr.gather(mi.Vector2f, self.uv, corner + 1, active)
            + b2 * dr.gather(mi.Vector2f, self.uv, corner + 2, active)
        )
        R = self.resolution
        col = mi.UInt32(dr.clip(dr.floor(uv.x * R), 0, R - 1))
        row = mi.UInt32(dr.clip(dr.floor((1.0 - uv.y) * R), 0, R - 1))
        return dr.gather(mi.UInt32, self.nearest_covered, row * R + col, active)

    def _book_deposits(self, w: Wavefront, s: list, moves, settle, pi) -> list:
        """Deposit in the kernel (F17 4.2.2, no pick-up): give ``c_i s_i`` (everything when
        settling) and book the event at slot (particle, segment of this launch); returns the
        new loads."""
        mi, dr = _modules()
        ev = self._events
        slot = ev.lane * ev.stride + (w.steps - ev.start)
        dr.scatter(ev.valid, mi.UInt32(1), slot, moves)
        dr.scatter(ev.face, pi.prim_index, slot, moves)
        dr.scatter(ev.bary, mi.Vector2f(pi.prim_uv), slot, moves)
        out = []
        for c, load in enumerate(s):
            if ev.give[c] is None:  # carries nothing of this channel: gives nothing
                out.append(load)
                continue
            give = dr.select(settle, load, load * float(self.params.deposit_factor[c]))
            give = dr.select(moves, give, 0.0)
            dr.scatter(ev.give[c], give, slot, moves)
            out.append(load - give)
        return out

    def _moves(self, s, settle):
        """Whether a contact exchanges material: settling with any load, else deposit or pick-up."""
        mi, dr = _modules()
        p = self.params
        loaded = mi.Bool(False)
        deposits = mi.Bool(bool((np.asarray(p.pickup_factor) > 0).any()))
        for c, s_c in enumerate(s):
            loaded |= s_c > 0
            if p.deposit_factor[c] > 0:
                deposits |= s_c > 0
        return dr.select(settle, loaded, deposits)
