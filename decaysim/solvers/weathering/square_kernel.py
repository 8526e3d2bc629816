"""Depositing squares rasterised into the atlas by Dr.Jit kernels (F17 4.3.1-4.3.3).

One lane per deposit event. For each event the kernel lays the square of edge ``d`` into the
tangent plane of the hit triangle (spanned by its first edge ``e`` and ``v = n x e``, eqs.
4.7-4.10), collects the triangles it can meet, and for each of them walks the atlas texels of
the polygon (square clipped to the triangle, 4.3.2), keeping the texels whose centre lies in that
triangle's UV chart (``texel_face``) and whose world point lies inside the square. The splat
value there comes from the scalar projections of 4.11-4.12 (bilinear lookup).

Candidate triangles: when all four corners lie on the hit triangle it is the only one (the
thesis' fast path); otherwise the cells of a uniform triangle grid (F17 3.3.1) touching the
square's box, each triangle once (from the first cell its own box shares with the query box),
kept if it faces the square (cosine >= ``MIN_FACING``), its bounding sphere is near, and its
extent along e, v and n overlaps the square's.

Texels are walked over the bounding box of (UV triangle) intersected with (square mapped into
that triangle's texel plane): it contains the clipped polygon, and the per-texel tests (chart
ownership, inside the square) decide membership, so no polygon is built. The launches are
staged so that each loop runs over one kind of item (events over grid listings, candidates over
texels), with outputs written at prefix-summed slots and compacted. Everything is in double
precision, like the numpy atlas; the texel sets equal those of polygon clipping.
"""

from __future__ import annotations

import numpy as np

from decaysim.core.backend import mitsuba
from decaysim.solvers.jit_arrays import _aligned

MIN_FACING = 0.2
"""Triangles whose normal makes a cosine below this with the square's normal get no texels."""
_EDGE_TOL = 1e-9  # texel-centre inclusion tolerance of the box walk (as texels_in_boxes)
_CORNER_TOL = 1e-12  # barycentric tolerance of the fast path
_SLACK = 1e-12  # [m] rounding allowance of the bounding-sphere prefilter


def _modules():
    mi = mitsuba()
    import drjit as dr

    return mi, dr


class TriangleGrid:
    """Uniform grid of cell size ``cell`` [m]; every triangle is listed in each cell its box
    touches (F17 3.3.1), as flat arrays: ``faces`` by cell, cell ``c`` at
    ``faces[start[c]:start[c + 1]]``; ``face_lo`` (m, 3) the first cell of each triangle's box.
    """

    MAX_CELLS = 4_000_000

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell: float):
        tri = vertices[faces]
        self.origin = vertices.min(0) - 1e-9
        extent = vertices.max(0) - self.origin
        cell = max(float(cell), float(np.cbrt(np.prod(extent + cell) / self.MAX_CELLS)))
        self.cell = cell
        self.dims = np.maximum(np.ceil(extent / cell).astype(np.int64), 1)
        self.face_lo = self._cell(tri.min(1))
        hi = self._cell(tri.max(1))
        size = hi - self.face_lo + 1
        count = size.prod(1)
        owner = np.repeat(np.arange(len(faces)), count)
        local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        sx, sy = size[owner, 0], size[owner, 1]
        ijk = self.face_lo[owner] + np.stack(
            [local % sx, (local // sx) % sy, local // (sx * sy)], 1
        )
        cells = (ijk[:, 2] * self.dims[1] + ijk[:, 1]) * self.dims[0] + ijk[:, 0]
        order = np.argsort(cells, kind="stable")
        self.faces = owner[order]
        self.start = np.searchsorted(cells[order], np.arange(int(np.prod(self.dims)) + 1))

    def _cell(self, p: np.ndarray) -> np.ndarray:
        return np.clip(np.floor((p - self.origin) / self.cell).astype(np.int64), 0, self.dims - 1)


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


def _offsets(n: int, count: np.ndarray) -> tuple[np.ndarray, int]:
    """Exclusive prefix sums of ``count`` (n,) and their total."""
    count = np.asarray(count, np.int64).reshape(n)
    return np.cumsum(count) - count, int(count.sum())


def _vec3(mi, a: np.ndarray):
    return mi.Vector3d(*(_device(mi.Float64, a[:, j], np.float64) for j in range(3)))


def _affine(s, d):
    """Coefficients (m00, m01, m02, m10, m11, m12) of the affine map taking the 2-D triangle
    ``s`` onto ``d`` (each three (x, y) pairs of Dr.Jit arrays), and whether ``s`` has area."""
    _, dr = _modules()
    (s0x, s0y), (s1x, s1y), (s2x, s2y) = s
    (d0x, d0y), (d1x, d1y), (d2x, d2y) = d
    e1x, e1y, e2x, e2y = s1x - s0x, s1y - s0y, s2x - s0x, s2y - s0y
    det = e1x * e2y - e2x * e1y
    ok = dr.abs(det) > 1e-300
    det = dr.select(ok, det, 1.0)
    i00, i01, i10, i11 = e2y / det, -e2x / det, -e1y / det, e1x / det
    f00, f01, f10, f11 = d1x - d0x, d2x - d0x, d1y - d0y, d2y - d0y
    m00, m01 = f00 * i00 + f01 * i10, f00 * i01 + f01 * i11
    m10, m11 = f10 * i00 + f11 * i10, f10 * i01 + f11 * i11
    return (m00, m01, d0x - (m00 * s0x + m01 * s0y), m10, m11, d0y - (m10 * s0x + m11 * s0y)), ok


def _inside_triangle(p, a, b, c):
    """Barycentrics of ``p`` projected into triangle (a, b, c) all >= -tolerance (Vector3d)."""
    _, dr = _modules()
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = dr.dot(v0, v0), dr.dot(v0, v1), dr.dot(v1, v1)
    d20, d21 = dr.dot(v2, v0), dr.dot(v2, v1)
    den = d00 * d11 - d01 * d01
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return (w1 >= -_CORNER_TOL) & (w2 >= -_CORNER_TOL) & (1.0 - w1 - w2 >= -_CORNER_TOL)


class SquareRasteriser:
    """The device side of :class:`decaysim.solvers.weathering.deposit.Depositor` (square mode).

    Args:
        texel_face: (R, R) atlas face of each texel centre, -1 in the gutters.
        uv_tri: (m, 3, 2) texture coordinates of each triangle's corners.
        splats: (S, N, N) splat stencils in [0, 1].

    :meth:`set_geometry` uploads the triangles and their grid before :meth:`pairs`.
    """

    def __init__(self, texel_face: np.ndarray, uv_tri: np.ndarray, splats: np.ndarray):
        mi, _ = _modules()
        self.R = int(texel_face.shape[0])
        R = self.R
        self.texel_face = _device(mi.Int32, texel_face, np.int32)
        # texel-centre coordinates x = u R - 1/2, y = (1 - v) R - 1/2 of each corner
        t = np.stack([uv_tri[..., 0] * R - 0.5, (1.0 - uv_tri[..., 1]) * R - 0.5], axis=2)
        self.texel_tri = [
            [_device(mi.Float64, t[:, c, j], np.float64) for j in range(2)] for c in range(3)
        ]
        self.splat_n = int(splats.shape[1])
        self.splats = _device(mi.Float64, splats, np.float64)

    def set_geometry(self, tri, normal, edge, centroid, radius, grid: TriangleGrid) -> None:
        """Triangles ``tri`` (m, 3, 3) [m], unit ``normal`` and first-edge direction ``edge``
        (m, 3), bounding spheres (``centroid`` (m, 3) [m], ``radius`` (m,) [m]) and their grid."""
        mi, dr = _modules()
        self.tri = [_vec3(mi, tri[:, c]) for c in range(3)]
        self.normal, self.edge = _vec3(mi, normal), _vec3(mi, edge)
        self.centroid, self.radius = _vec3(mi, centroid), _device(mi.Float64, radius, np.float64)
        self.cell_faces = _device(mi.UInt32, grid.faces, np.uint32)
        self.cell_start = _device(mi.UInt32, grid.start, np.uint32)
        self.face_lo = [_device(mi.Int32, grid.face_lo[:, j], np.int32) for j in range(3)]
        self.origin = [dr.opaque(mi.Float64, float(o)) for o in grid.origin]
        self.cell = dr.opaque(mi.Float64, float(grid.cell))
        self.dims = [dr.opaque(mi.Int32, int(n)) for n in grid.dims]

    def pairs(self, x: np.ndarray, face: np.ndarray, size: np.ndarray, splat: np.ndarray):
        """(event, texel, weight) numpy arrays of the deposits at ``x`` (k, 3) [m] on ``face``
        with square edge ``size`` (k,) [m] and splat index ``splat`` (k,), event-major.

        Five launches, each followed by compaction: (1) per event an upper bound of its
        candidates (the grid listings of the cells its box touches), (2) the grid walk, writing
        the (event, triangle) pairs listed first in their cell and near, (3) per pair the
        facing and extent tests, (4) per kept pair its texel box, (5) the texel tests, writing
        the footprint.
        """
        mi, dr = _modules()
        ev = _Events(
            _vec3(mi, np.asarray(x, np.float64)),
            _device(mi.UInt32, face, np.uint32),
            _device(mi.Float64, size, np.float64),
            _device(mi.UInt32, splat, np.uint32),
        )
        self._frame(ev)
        bound = self._listings(ev)
        dr.eval(bound)
        offset, total = _offsets(dr.width(ev.face), bound.numpy())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        slots = (dr.zeros(mi.UInt32, total), dr.empty(mi.UInt32, total), dr.empty(mi.UInt32, total))
        self._candidates(ev, _device(mi.UInt32, offset, np.uint32), *slots)
        dr.eval(slots)
        kept = dr.compress(slots[0] != 0)
        if dr.width(kept) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        event, g = dr.gather(mi.UInt32, slots[1], kept), dr.gather(mi.UInt32, slots[2], kept)
        kept = dr.compress(self._kept(ev, event, g))
        if dr.width(kept) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        event, g = dr.gather(mi.UInt32, event, kept), dr.gather(mi.UInt32, g, kept)
        box = self._texel_box(ev, event, g)
        dr.eval(box)
        offset, total = _offsets(dr.width(g), box[-1].numpy())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        out = (
            dr.zeros(mi.UInt32, total),
            dr.empty(mi.UInt32, total),
            dr.empty(mi.UInt32, total),
            dr.empty(mi.Float64, total),
        )
        self._texels(ev, event, g, box, _device(mi.UInt32, offset, np.uint32), *out)
        dr.eval(out)
        hit = dr.compress(out[0] != 0)
        event, texel, weight = (dr.gather(type(a), a, hit).numpy() for a in out[1:])
        return event.astype(np.int64), texel.astype(np.int64), weight.astype(np.float64)

    # ---------------------------------------------------------------- the kernels
    def _frame(self, ev) -> None:
        """The square frame (e, v, n), half edge, fast-path flag and grid box of each event."""
        mi, dr = _modules()
        ev.n = dr.gather(mi.Vector3d, self.normal, ev.face)
        ev.e = dr.gather(mi.Vector3d, self.edge, ev.face)
        ev.v = dr.cross(ev.n, ev.e)
        ev.half = 0.5 * ev.size
        t0, t1, t2 = (dr.gather(mi.Vector3d, t, ev.face) for t in self.tri)
        single = mi.Bool(True)
        for su, sv in ((-1, 1), (1, 1), (-1, -1), (1, -1)):  # ul ur ll lr, 4.7-4.10
            single &= _inside_triangle(ev.x + ev.half * (su * ev.e + sv * ev.v), t0, t1, t2)
        ev.single = single
        ext = ev.half * (dr.abs(ev.e) + dr.abs(ev.v) + dr.abs(ev.n))
        ev.lo = [self._cell(ev.x[j] - ext[j], j) for j in range(3)]
        ev.hi = [self._cell(ev.x[j] + ext[j], j) for j in range(3)]
        box = [mi.UInt32(ev.hi[j] - ev.lo[j] + 1) for j in range(3)]
        ev.n_cells = dr.select(single, mi.UInt32(1), box[0] * box[1] * box[2])
        dr.eval(ev.n, ev.e, ev.v, ev.half, ev.single, ev.lo, ev.hi, ev.n_cells)

    def _start(self, ev):
        """Cursor (index, ix, iy, iz) on the first cell of each event's box."""
        mi, dr = _modules()
        return (dr.zeros(mi.UInt32, dr.width(ev.face)), *ev.lo)

    def _advance(self, ev, cursor):
        """The cursor on the next cell of the box, x fastest (adds and selects only)."""
        _, dr = _modules()
        ci, ix, iy, iz = cursor
        ix = ix + 1
        wrap = ix > ev.hi[0]
        ix, iy = dr.select(wrap, ev.lo[0], ix), dr.select(wrap, iy + 1, iy)
        wrap = iy > ev.hi[1]
        iy, iz = dr.select(wrap, ev.lo[1], iy), dr.select(wrap, iz + 1, iz)
        return ci + 1, ix, iy, iz

    def _listing(self, ev, cursor):
        """Range [start, end) of the cursor cell's triangle listing (the hit face alone:
        [0, 1); past the last cell: empty)."""
        mi, dr = _modules()
        ci, ix, iy, iz = cursor
        c = mi.UInt32(self._flat([ix, iy, iz]))
        listed = ~ev.single & (ci < ev.n_cells)
        j0 = dr.gather(mi.UInt32, self.cell_start, c, listed)
        j1 = dr.gather(mi.UInt32, self.cell_start, c + 1, listed)
        return dr.select(ev.single, 0, j0), dr.select(ev.single, 1, j1)

    def _listings(self, ev):
        """Per event the number of grid listings in its cells (1 on the fast path)."""
        mi, dr = _modules()

        def step(ci, ix, iy, iz, total):
            j0, j1 = self._listing(ev, (ci, ix, iy, iz))
            return (*self._advance(ev, (ci, ix, iy, iz)), total + (j1 - j0))

        state = (*self._start(ev), dr.zeros(mi.UInt32, dr.width(ev.face)))
        return dr.while_loop(state, lambda ci, *rest: ci < ev.n_cells, step)[-1]

    def _candidates(self, ev, offset, valid, event_out, face_out) -> None:
        """Walk every listing of each event's cells (one loop over cells and listings) and mark
        the (event, triangle) pairs listed first in this cell whose bounding sphere is near, at
        slots ``offset + listing`` (the facing and extent tests follow in :meth:`_kept`)."""
        mi, dr = _modules()
        index = dr.arange(mi.UInt32, dr.width(ev.face))

        def test(cursor, j, k):
            g = dr.select(ev.single, ev.face, dr.gather(mi.UInt32, self.cell_faces, j, ~ev.single))
            lo_g = [dr.maximum(dr.gather(mi.Int32, self.face_lo[a], g), ev.lo[a]) for a in range(3)]
            first = self._flat(lo_g) == self._flat(cursor[1:])
            d = dr.gather(mi.Vector3d, self.centroid, g) - ev.x
            reach = dr.gather(mi.Float64, self.radius, g) + ev.half
            near = first & (dr.squared_norm(d) <= 3 * reach * reach)
            # implied by the extent test of _kept (corners lie within the radius of the
            # centroid), so it drops no triangle that test keeps: compacts before the gathers
            for axis in (ev.e, ev.v, ev.n):
                near &= dr.abs(dr.dot(d, axis)) <= reach + _SLACK
            keep = ev.single | near
            slot = offset + k
            dr.scatter(valid, mi.UInt32(1), slot, keep)
            dr.scatter(event_out, index, slot, keep)
            dr.scatter(face_out, g, slot, keep)

        def settle(ci, ix, iy, iz, j, j1, k):
            """Move the cursor past exhausted cells (listing range used up)."""

            def adv(ci, ix, iy, iz, j, j1):
                cursor = self._advance(ev, (ci, ix, iy, iz))
                return (*cursor, *self._listing(ev, cursor))

            state = dr.while_loop(
                (ci, ix, iy, iz, j, j1), lambda ci, *r: (ci < ev.n_cells) & (r[3] >= r[4]), adv
            )
            return (*state, k)

        def step(ci, ix, iy, iz, j, j1, k):
            test((ci, ix, iy, iz), j, k)
            return settle(ci, ix, iy, iz, j + 1, j1, k + 1)

        cursor = self._start(ev)
        state = settle(*cursor, *self._listing(ev, cursor), dr.zeros(mi.UInt32, dr.width(ev.face)))
        dr.while_loop(state, lambda ci, *rest: ci < ev.n_cells, step)

    def _kept(self, ev, event, g):
        """Whether triangle ``g`` faces event ``event``'s square (cosine >= MIN_FACING) and its
        extent along e, v and n overlaps the square's."""
        mi, dr = _modules()
        x = dr.gather(mi.Vector3d, ev.x, event)
        half = dr.gather(mi.Float64, ev.half, event)
        n = dr.gather(mi.Vector3d, ev.n, event)
        keep = dr.dot(dr.gather(mi.Vector3d, self.normal, g), n) >= MIN_FACING
        corners = [dr.gather(mi.Vector3d, t, g) - x for t in self.tri]
        for axis in (dr.gather(mi.Vector3d, ev.e, event), dr.gather(mi.Vector3d, ev.v, event), n):
            h = [dr.dot(c, axis) for c in corners]
            keep &= (dr.minimum(dr.minimum(h[0], h[1]), h[2]) <= half) & (
                dr.maximum(dr.maximum(h[0], h[1]), h[2]) >= -half
            )
        return keep

    def _texel_box(self, ev, event, g):
        """Per candidate (event, triangle): the map from texel coordinates to the square frame
        and the texel box of its polygon (col0, row0, width, count)."""
        mi, dr = _modules()
        R = self.R
        x = dr.gather(mi.Vector3d, ev.x, event)
        e, v = dr.gather(mi.Vector3d, ev.e, event), dr.gather(mi.Vector3d, ev.v, event)
        half = dr.gather(mi.Float64, ev.half, event)
        corners = [dr.gather(mi.Vector3d, t, g) - x for t in self.tri]
        sq = [(dr.dot(c, e), dr.dot(c, v)) for c in corners]  # corners in the square frame
        tt = [(dr.gather(mi.Float64, a, g), dr.gather(mi.Float64, b, g)) for a, b in self.texel_tri]
        to_square, usable = _affine(tt, sq)
        to_texel, projects = _affine(sq, tt)
        lo_xy, hi_xy = [], []
        for j in range(2):
            c = [p[j] for p in tt]
            t_lo = dr.minimum(dr.minimum(c[0], c[1]), c[2])
            t_hi = dr.maximum(dr.maximum(c[0], c[1]), c[2])
            m0, m1, m2 = to_texel[3 * j : 3 * j + 3]
            reach = half * (dr.abs(m0) + dr.abs(m1))  # the square's image: m2 +- reach
            lo_xy.append(dr.select(projects, dr.maximum(t_lo, m2 - reach), t_lo))
            hi_xy.append(dr.select(projects, dr.minimum(t_hi, m2 + reach), t_hi))
        col0, row0 = (mi.Int32(dr.clip(dr.ceil(a - _EDGE_TOL), 0, R - 1)) for a in lo_xy)
        col1, row1 = (mi.Int32(dr.clip(dr.floor(a + _EDGE_TOL), 0, R - 1)) for a in hi_xy)
        width = dr.maximum(col1 - col0 + 1, 0)
        count = mi.UInt32(dr.select(usable, width * dr.maximum(row1 - row0 + 1, 0), 0))
        return (
            *to_square,
            mi.UInt32(col0),
            mi.UInt32(row0),
            mi.UInt32(dr.maximum(width, 1)),
            count,
        )

    def _texels(self, ev, event, g, box, offset, valid, ev_out, tex_out, w_out) -> None:
        """Walk each candidate's texel box: chart ownership and inside-the-square tests, splat
        weights (4.11-4.13), written at slots ``offset + t``."""
        mi, dr = _modules()
        R = self.R
        m00, m01, m02, m10, m11, m12, col0, row0, width, count = box
        half = dr.gather(mi.Float64, ev.half, event)
        splat = dr.gather(mi.UInt32, ev.splat, event)
        gi = mi.Int32(g)

        def step(t):
            col = col0 + t % width
            row = row0 + t // width
            texel = row * R + col
            cf, rf = mi.Float64(col), mi.Float64(row)
            sa = m00 * cf + m01 * rf + m02
            sb = m10 * cf + m11 * rf + m12
            hit = (dr.gather(mi.Int32, self.texel_face, texel) == gi) & (
                (dr.abs(sa) <= half) & (dr.abs(sb) <= half)
            )
            slot = offset + t
            weight = self._splat(splat, (sa + half) / (2 * half), (half - sb) / (2 * half))
            dr.scatter(valid, mi.UInt32(1), slot, hit)
            dr.scatter(ev_out, event, slot, hit)
            dr.scatter(tex_out, texel, slot, hit)
            dr.scatter(w_out, weight, slot, hit)
            return (t + 1,)

        dr.while_loop((dr.zeros(mi.UInt32, dr.width(g)),), lambda t: t < count, step)

    def _cell(self, p, axis):
        mi, dr = _modules()
        c = mi.Int32(dr.floor((p - self.origin[axis]) / self.cell))
        return dr.clip(c, 0, self.dims[axis] - 1)

    def _flat(self, ijk):
        return (ijk[2] * self.dims[1] + ijk[1]) * self.dims[0] + ijk[0]

    def _splat(self, which, u, v):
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
            return dr.gather(mi.Float64, self.splats, base + r * N + c)

        return (at(y0, x0) * (1 - fx) + at(y0, x1) * fx) * (1 - fy) + (
            at(y1, x0) * (1 - fx) + at(y1, x1) * fx
        ) * fy
