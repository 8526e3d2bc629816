"""Depositing squares rasterised into the atlas by Dr.Jit kernels (F17 4.3.1-4.3.3).

One lane per deposit event. The square of edge ``d`` lies in the tangent plane of the hit
triangle at the hit point ``x``, spanned by the triangle's first edge ``e`` and ``v = n x e``
(eqs. 4.7-4.10). Its footprint is every chart texel whose world point (the texel centre on its
triangle, on the current surface) lies inside the square's box ``|a|, |b|, |h| <= d/2`` in the
(e, v, n) frame and whose triangle faces the square (cosine >= ``MIN_FACING``). Texels on other
charts are found the same way, so the footprint is split over the charts the square meets and
never crosses a UV seam (4.3.2). The splat value comes from the scalar projections a, b of
4.11-4.12 (bilinear lookup).

The chart texels are listed in a uniform world grid (F17 3.3.1, here over texels instead of
triangles, so the work per deposit depends on the texel size and not on the mesh resolution):
each event walks the cells its square's box touches and tests the texels listed there. Three
launches per batch: a loop over the rows of cells of each box keeps the listing range of every
row that can meet the box and lists texels (one after the other per event); one flat loop per
event over the texels of those ranges (the next range a lookup) writes those inside, with
their splat weights, at prefix-summed slots; and the compaction of what was found. Everything
in double precision like the numpy atlas.
"""

from __future__ import annotations

import numpy as np

from decaysim.solvers.jit_arrays import _aligned
from decaysim.solvers.weathering.gammatons import _modules as _gammaton_modules

MIN_FACING = 0.2
"""Triangles whose normal makes a cosine below this with the square's normal get no texels."""


def _modules():
    """(mitsuba, drjit) as :func:`decaysim.solvers.weathering.gammatons._modules`."""
    return _gammaton_modules()


class TexelGrid:
    """Uniform grid of cell size ``cell`` [m] over points ``position`` (k, 3) [m] (the chart
    texel centres); each point is listed in the cell holding it, as flat arrays: ``order``
    (points by cell), cell ``c`` at ``order[start[c]:start[c + 1]]``."""

    MAX_CELLS = 4_000_000

    def __init__(self, position: np.ndarray, cell: float):
        self.origin = position.min(0) - 1e-9
        extent = position.max(0) - self.origin
        cell = max(float(cell), float(np.cbrt(np.prod(extent + cell) / self.MAX_CELLS)))
        self.cell = cell
        # floor + 1: no point lies on the far side of the last cell (none is clipped into it)
        self.dims = np.floor(extent / cell).astype(np.int64) + 1
        cells = self.flat_cell(position)
        self.order = np.argsort(cells, kind="stable")
        self.start = np.searchsorted(cells[self.order], np.arange(int(np.prod(self.dims)) + 1))

    def flat_cell(self, p: np.ndarray) -> np.ndarray:
        """(k,) flat index of the cell holding each point ``p`` (k, 3) [m] (clipped to the
        grid)."""
        ijk = np.clip(np.floor((p - self.origin) / self.cell).astype(np.int64), 0, self.dims - 1)
        return (ijk[:, 2] * self.dims[1] + ijk[:, 1]) * self.dims[0] + ijk[:, 0]


def _device(kind, a, dtype):
    """``a`` as a Dr.Jit array of ``kind`` over a 128-byte aligned copy: Dr.Jit maps numpy
    memory and compiles separate kernels for aligned and unaligned inputs
    (:mod:`decaysim.solvers.jit_arrays`), so aligned inputs let every call reuse one kernel."""
    return kind(_aligned(a, dtype))


class _Events:
    """A batch of deposit events on the device: centre ``x``, ``face``, square ``size``,
    ``splat``, and the frame :meth:`SquareRasteriser._frame` adds."""

    def __init__(self, x, face, size, splat):
        self.x, self.face, self.size, self.splat = x, face, size, splat


def _vec3(mi, a: np.ndarray):
    return mi.Vector3d(*(_device(mi.Float64, a[:, j], np.float64) for j in range(3)))


class SquareRasteriser:
    """The device side of :class:`decaysim.solvers.weathering.deposit.Depositor` (square mode).

    Args:
        texel: (k,) flat atlas index of each chart texel (``rasterize_uv``).
        texel_face: (k,) the face holding its centre.
        texel_bary: (k, 3) barycentrics of its centre in that face [1].
        splats: (S, N, N) splat stencils in [0, 1].

    :meth:`set_geometry` lays the texels out on the current surface before :meth:`pairs`.
    """

    def __init__(self, texel: np.ndarray, texel_face: np.ndarray, texel_bary: np.ndarray, splats):
        mi, _ = _modules()
        self.texel, self.texel_face, self.texel_bary = texel, texel_face, texel_bary
        self.splat_n = int(splats.shape[1])
        self.splats = _device(mi.Float64, splats, np.float64)

    def set_geometry(self, tri: np.ndarray, normal: np.ndarray, edge: np.ndarray, cell: float):
        """Triangles ``tri`` (m, 3, 3) [m] with unit ``normal`` and first-edge direction
        ``edge`` (m, 3); the texel grid gets cells of ``cell`` [m]."""
        mi, dr = _modules()
        position = np.einsum("kc,kcd->kd", self.texel_bary, tri[self.texel_face])
        grid = self._grid = TexelGrid(position, cell)
        order = grid.order
        self.normal, self.edge = _vec3(mi, normal), _vec3(mi, edge)
        self.position = _vec3(mi, position[order])
        self.texel_normal = _vec3(mi, normal[self.texel_face[order]])
        self.texel_index = _device(mi.UInt32, self.texel[order], np.uint32)
        self.cell_start = _device(mi.UInt32, grid.start, np.uint32)
        self.origin = [dr.opaque(mi.Float64, float(o)) for o in grid.origin]
        self.cell = dr.opaque(mi.Float64, float(grid.cell))
        self.dims = [dr.opaque(mi.Int32, int(n)) for n in grid.dims]

    def pairs(self, x: np.ndarray, face: np.ndarray, size: np.ndarray, splat: np.ndarray):
        """(event, texel, weight) numpy arrays of the deposits at ``x`` (k, 3) [m] on ``face``
        with square edge ``size`` (k,) [m] and splat index ``splat`` (k,), grouped by event
        (the events in the order of their grid cells); texels of the square where the splat is
        0 are left out (they get and lose nothing)."""
        mi, dr = _modules()
        none = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        # events in grid-cell order: the lanes of a packet walk nearby cells (cache locality)
        x = np.asarray(x, np.float64)
        order = np.argsort(self._grid.flat_cell(x), kind="stable")
        ev = _Events(
            _vec3(mi, x[order]),
            _device(mi.UInt32, face[order], np.uint32),
            _device(mi.Float64, size[order], np.float64),
            _device(mi.UInt32, splat[order], np.uint32),
        )
        self._frame(ev)
        rows = self._rows(ev)
        count = rows[-1].numpy().astype(np.int64)
        total = int(count.sum())
        if total == 0:
            return none
        # (event + 1) << 32 | position in the grid listing of a texel inside, 0 else
        found = dr.zeros(mi.UInt64, total)
        weight = dr.empty(mi.Float64, total)  # its splat value
        offset = _device(mi.UInt32, np.cumsum(count) - count, np.uint32)
        self._walk(ev, rows, offset, found, weight)
        dr.eval(found, weight)
        hit = dr.compress((found != 0) & (weight > 0))  # a texel of splat value 0 gets nothing
        if dr.width(hit) == 0:
            return none
        found = dr.gather(mi.UInt64, found, hit)
        event = mi.UInt32(found >> 32) - 1
        texel = dr.gather(mi.UInt32, self.texel_index, mi.UInt32(found & 0xFFFFFFFF))
        weight = dr.gather(mi.Float64, weight, hit)
        dr.eval(event, texel, weight)
        return (
            order[event.numpy()],
            texel.numpy().astype(np.int64),
            weight.numpy().astype(np.float64),
        )

    # ---------------------------------------------------------------- the kernels
    def _frame(self, ev) -> None:
        """The square frame (e, v, n), half edge and grid box of each event."""
        mi, dr = _modules()
        ev.n = dr.gather(mi.Vector3d, self.normal, ev.face)
        ev.e = dr.gather(mi.Vector3d, self.edge, ev.face)
        ev.v = dr.cross(ev.n, ev.e)
        ev.half = 0.5 * ev.size
        ext = ev.half * (dr.abs(ev.e) + dr.abs(ev.v) + dr.abs(ev.n))
        ev.lo = [self._cell(ev.x[j] - ext[j], j) for j in range(3)]
        ev.hi = [self._cell(ev.x[j] + ext[j], j) for j in range(3)]
        ev.width = mi.UInt32(ev.hi[1] - ev.lo[1] + 1)
        ev.rows = ev.width * mi.UInt32(ev.hi[2] - ev.lo[2] + 1)
        dr.eval(ev.n, ev.e, ev.v, ev.half, ev.lo, ev.hi, ev.rows)

    def _start(self, ev):
        """Cursor (row index, iy, iz) on the first row of cells (along x) of each event's box."""
        mi, dr = _modules()
        return dr.zeros(mi.UInt32, dr.width(ev.face)), ev.lo[1], ev.lo[2]

    def _advance(self, ev, cursor):
        """The cursor on the next row of the box, y fastest (adds and selects only)."""
        _, dr = _modules()
        ri, iy, iz = cursor
        iy = iy + 1
        wrap = iy > ev.hi[1]
        return ri + 1, dr.select(wrap, ev.lo[1], iy), dr.select(wrap, iz + 1, iz)

    def _listing(self, ev, cursor):
        """Range [start, end) of the texels listed in the cursor row's cells that can meet the
        square's box: cells along x are consecutive in the grid, so their listings are one
        range; the cells kept are those whose centre X has ``|(X - x).a| <= d/2 + (cell/2)
        |a|_1`` for a = e, v, n (a point of the cell inside the box needs it). Past the last
        row: empty."""
        mi, dr = _modules()
        ri, iy, iz = cursor
        cell = self.cell
        y = self.origin[1] + (mi.Float64(iy) + 0.5) * cell - ev.x.y
        z = self.origin[2] + (mi.Float64(iz) + 0.5) * cell - ev.x.z
        x0 = self.origin[0] + 0.5 * cell - ev.x.x
        lo, hi = mi.Float64(ev.lo[0]), mi.Float64(ev.hi[0])
        for a in (ev.e, ev.v, ev.n):
            reach = ev.half + 0.5 * cell * (dr.abs(a.x) + dr.abs(a.y) + dr.abs(a.z))
            reach = reach * (1.0 + 1e-9) + 1e-12
            c0 = x0 * a.x + y * a.y + z * a.z  # (X - x).a of the row's cell ix = 0
            slope = a.x * cell
            level = dr.abs(slope) < 1e-12 * cell
            safe = dr.select(level, 1.0, slope)
            t0, t1 = (-reach - c0) / safe, (reach - c0) / safe
            lo = dr.select(level, lo, dr.maximum(lo, dr.minimum(t0, t1)))
            hi = dr.select(
                level, dr.select(dr.abs(c0) <= reach, hi, -1.0), dr.minimum(hi, dr.maximum(t0, t1))
            )
        ix0 = mi.Int32(dr.ceil(lo - 1e-6))
        ix1 = mi.Int32(dr.floor(hi + 1e-6))
        valid = (ri < ev.rows) & (ix0 <= ix1)
        c0 = mi.UInt32(self._flat([ix0, iy, iz]))
        j0 = dr.gather(mi.UInt32, self.cell_start, c0, valid)
        j1 = dr.gather(mi.UInt32, self.cell_start, c0 + mi.UInt32(ix1 - ix0) + 1, valid)
        return j0, dr.select(valid, j1, j0)

    def _rows(self, ev):
        """One loop over the rows of each event's box: the listing ranges of the rows that
        list texels, one after the other at slots ``event * stride + m``: (begin, end,
        stride, rows listing texels per event, texels listed per event), evaluated."""
        mi, dr = _modules()
        n = dr.width(ev.face)
        most = max(int(dr.max(ev.rows).numpy()[0]), 1)  # rows of the largest box
        stride = dr.opaque(mi.UInt32, most)  # (opaque: one kernel whatever the boxes)
        begin, end = dr.zeros(mi.UInt32, n * most), dr.zeros(mi.UInt32, n * most)
        base = dr.arange(mi.UInt32, n) * stride

        def step(ri, iy, iz, m, total):
            j0, j1 = self._listing(ev, (ri, iy, iz))
            some = j1 > j0
            dr.scatter(begin, j0, base + m, some)
            dr.scatter(end, j1, base + m, some)
            m = m + dr.select(some, mi.UInt32(1), mi.UInt32(0))
            return (*self._advance(ev, (ri, iy, iz)), m, total + (j1 - j0))

        zero = dr.zeros(mi.UInt32, n)
        state = (*self._start(ev), zero, zero)
        *_, used, total = dr.while_loop(state, lambda ri, *rest: ri < ev.rows, step)
        dr.eval(begin, end, used, total)
        return begin, end, stride, used, total

    def _walk(self, ev, rows, offset, found, weight) -> None:
        """Walk every texel listed in each event's rows (:meth:`_rows`; one flat loop, the next
        row's range a lookup) and mark those inside the square's box whose triangle faces it,
        at slots ``offset + listing``."""
        mi, dr = _modules()
        begin, end, stride, used, _ = rows
        lane = dr.arange(mi.UInt32, dr.width(ev.face))
        base = lane * stride
        tag = mi.UInt64(lane + 1) << 32

        def test(j, k):
            d = dr.gather(mi.Vector3d, self.position, j) - ev.x
            inside = dr.dot(dr.gather(mi.Vector3d, self.texel_normal, j), ev.n) >= MIN_FACING
            a, b, h = dr.dot(d, ev.e), dr.dot(d, ev.v), dr.dot(d, ev.n)
            inside &= (dr.abs(a) <= ev.half) & (dr.abs(b) <= ev.half) & (dr.abs(h) <= ev.half)
            slot = offset + k
            dr.scatter(found, tag | mi.UInt64(j), slot, inside)
            u, w = (a + ev.half) / (2 * ev.half), (ev.half - b) / (2 * ev.half)
            dr.scatter(weight, self._splat(ev.splat, u, w, inside), slot, inside)

        def step(r, j, j1, k):
            test(j, k)
            j, k = j + 1, k + 1
            next_row = j >= j1
            r = dr.select(next_row, r + 1, r)
            more = next_row & (r < used)
            j = dr.select(next_row, dr.gather(mi.UInt32, begin, base + r, more), j)
            j1 = dr.select(next_row, dr.gather(mi.UInt32, end, base + r, more), j1)
            return r, j, j1, k

        some = used > 0
        zero = dr.zeros(mi.UInt32, dr.width(ev.face))
        state = (
            zero,
            dr.gather(mi.UInt32, begin, base, some),
            dr.gather(mi.UInt32, end, base, some),
            zero,
        )
        dr.while_loop(state, lambda r, *rest: r < used, step)

    def _cell(self, p, axis):
        mi, dr = _modules()
        c = mi.Int32(dr.floor((p - self.origin[axis]) / self.cell))
        return dr.clip(c, 0, self.dims[axis] - 1)

    def _flat(self, ijk):
        return (ijk[2] * self.dims[1] + ijk[1]) * self.dims[0] + ijk[0]

    def _splat(self, which, u, v, active=True):
        """Bilinear lookup in splat ``which`` at (u, v) in [0, 1] (v down, row 0 at v = 0)."""
        mi, dr = _modules()
        N = self.splat_n
        x = dr.clip(u * N - 0.5, 0.0, N - 1.0)
        y = dr.clip(v * N - 0.5, 0.0, N - 1.0)
        x0 = dr.minimum(mi.UInt32(x), max(N - 2, 0))
        y0 = dr.minimum(mi.UInt32(y), max(N - 2, 0))
        fx, fy = x - mi.Float64(x0), y - mi.Float64(y0)
        x1, y1 = dr.minimum(x0 + 1, N - 1), dr.minimum(y0 + 1, N - 1)
        base = which * (N * N)

        def at(r, c):
            return dr.gather(mi.Float64, self.splats, base + r * N + c, active)

        return (at(y0, x0) * (1 - fx) + at(y0, x1) * fx) * (1 - fy) + (
            at(y1, x0) * (1 - fx) + at(y1, x1) * fx
        ) * fy
