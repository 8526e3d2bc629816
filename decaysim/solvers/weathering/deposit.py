"""Recording material deposits in the atlas: depositing squares, seam-safe clipping, splatting.

F17 4.3 (after Guenther et al. 2012 for the one-texel baseline):

* 4.3.1 (eqs. 4.7-4.10): a square of world-space edge length ``d`` (the particle size [m]) is laid
  into the tangent plane of the hit triangle at the hit point ``x``, spanned by a triangle edge
  ``e`` and ``v = n x e``.
* 4.3.2: the square is cut into per-triangle polygons (square clipped against every nearby
  triangle, Sutherland-Hodgman), so no polygon crosses a UV seam. Nearby triangles come from a
  uniform spatial hash (F17 3.3.1); when all four corners lie on the hit triangle the square is
  the only polygon (the thesis' fast path).
* 4.3.3 (eqs. 4.11-4.13): each polygon is rasterised into the atlas (texel centres inside its
  UV triangle and inside the square), with the splat texture looked up at the square
  coordinates of the texel's world point (the scalar projections 4.11-4.12).

Deviation: eq. 4.13 writes the same density ``S * dm`` into every covered texel; here the deposit
is normalised so that its world-space integral ``sum(m_t * A_t)`` equals the amount the particle
gives up, exactly (material is conserved to rounding, whatever the texel density or the seams).
Pick-up removes the fraction ``c * S`` of the material in each texel of the same footprint.

Everything is vectorised over a whole wavefront of deposit events; there is no per-event loop.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from decaysim.core.atlas import MaterialAtlas
from decaysim.geometry.raster import texels_in_boxes
from decaysim.geometry.surface import SurfaceMesh
from decaysim.geometry.tets import barycentric

SPLAT_SIZE = 64
"""Side of the splat textures [texels]; loaded images are resampled to it."""
BUILTIN_SPLATS = ("square", "round", "blurred", "splash")
DEPOSIT_MODES = ("square", "texel")
_MAX_POLY = 8  # a triangle clipped by four half-planes has at most 7 vertices
MIN_FACING = 0.2
"""Triangles whose normal makes a cosine below this with the square's normal get no polygon."""


# --------------------------------------------------------------------------------------------
# splat textures (F17 4.3.3, Fig. 14)


def builtin_splat(name: str, size: int = SPLAT_SIZE) -> np.ndarray:
    """(size, size) greyscale stencil in [0, 1]: "square", "round", "blurred" or "splash"."""
    t = (np.arange(size) + 0.5) / size - 0.5
    x, y = np.meshgrid(t, t)
    r = np.hypot(x, y)
    if name == "square":
        return np.ones((size, size))
    if name == "round":
        return (r <= 0.5).astype(float)
    if name == "blurred":
        return np.where(r <= 0.5, np.exp(-0.5 * (r / 0.2) ** 2), 0.0)
    if name == "splash":
        rng = np.random.default_rng(7)
        theta = np.arctan2(y, x)
        edge = 0.26 + sum(
            a * np.cos(k * theta + p)
            for a, k, p in zip(
                rng.uniform(0.02, 0.06, 4), (3, 5, 7, 11), rng.uniform(0, 2 * np.pi, 4)
            )
        )
        out = (r <= edge).astype(float)
        for c, s in zip(rng.uniform(-0.38, 0.38, (7, 2)), rng.uniform(0.02, 0.05, 7)):
            out = np.maximum(out, (np.hypot(x - c[0], y - c[1]) <= s).astype(float))
        return out
    raise ValueError(
        f"unknown splat {name!r}; built in: {', '.join(BUILTIN_SPLATS)} "
        "(or give the path of a greyscale image)"
    )


def load_splat(name_or_path: str | os.PathLike, size: int = SPLAT_SIZE) -> np.ndarray:
    """A built-in splat by name, or any greyscale (or RGB, averaged) image file resampled to
    size^2."""
    name = os.fspath(name_or_path)
    if name in BUILTIN_SPLATS:
        return builtin_splat(name, size)
    if not os.path.exists(name):
        raise ValueError(
            f"splat {name!r} is neither built in ({', '.join(BUILTIN_SPLATS)}) nor a file"
        )
    from decaysim.core.backend import mitsuba

    mi = mitsuba()
    bitmap = mi.Bitmap(name).convert(
        mi.Bitmap.PixelFormat.Y, mi.Struct.Type.Float32, srgb_gamma=False
    )
    image = np.asarray(bitmap, dtype=np.float64).reshape(bitmap.height(), bitmap.width())
    t = (np.arange(size) + 0.5) / size
    return np.clip(
        _bilinear(
            image[None], np.zeros(size * size, np.int64), *(a.ravel() for a in np.meshgrid(t, t))
        ).reshape(size, size),
        0.0,
        1.0,
    )


def _bilinear(stack: np.ndarray, which: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup in images ``stack[which]`` at (u, v) in [0, 1] (v down, row 0 at v = 0)."""
    h, w = stack.shape[1:]
    x = np.clip(u * w - 0.5, 0.0, w - 1.0)
    y = np.clip(v * h - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(y.astype(np.int64), h - 2 if h > 1 else 0)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    return (stack[which, y0, x0] * (1 - fx) + stack[which, y0, x1] * fx) * (1 - fy) + (
        stack[which, y1, x0] * (1 - fx) + stack[which, y1, x1] * fx
    ) * fy


# --------------------------------------------------------------------------------------------
# spatial hash of triangles (F17 3.3.1)


class TriangleGrid:
    """Uniform grid of cell size ``cell`` [m]; every triangle is listed in each cell its box
    touches."""

    MAX_CELLS = 4_000_000

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell: float):
        tri = vertices[faces]
        self.origin = vertices.min(0) - 1e-9
        extent = vertices.max(0) - self.origin
        cell = max(float(cell), float(np.cbrt(np.prod(extent + cell) / self.MAX_CELLS)))
        self.cell = cell
        self.dims = np.maximum(np.ceil(extent / cell).astype(np.int64), 1)
        self.face_lo = self._cell(tri.min(1))
        face, cells = self._enumerate(self.face_lo, self._cell(tri.max(1)))
        order = np.argsort(cells, kind="stable")
        self.faces = face[order]
        self.start = np.searchsorted(cells[order], np.arange(int(np.prod(self.dims)) + 1))

    def _cell(self, p: np.ndarray) -> np.ndarray:
        return np.clip(np.floor((p - self.origin) / self.cell).astype(np.int64), 0, self.dims - 1)

    def _flat(self, ijk: np.ndarray) -> np.ndarray:
        """Flat index of cells (k, 3) in cell coordinates."""
        return (ijk[:, 2] * self.dims[1] + ijk[:, 1]) * self.dims[0] + ijk[:, 0]

    def _enumerate(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(owner, flat cell) for every cell in the boxes [lo, hi] (inclusive, cell coordinates)."""
        size = hi - lo + 1
        count = size.prod(1)
        owner = np.repeat(np.arange(len(lo)), count)
        local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        sx, sy = size[owner, 0], size[owner, 1]
        ix = lo[owner, 0] + local % sx
        iy = lo[owner, 1] + (local // sx) % sy
        iz = lo[owner, 2] + local // (sx * sy)
        return owner, (iz * self.dims[1] + iy) * self.dims[0] + ix

    def query(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unique (box index, face) pairs of triangles listed in cells touching boxes [lo, hi] [m].

        A triangle listed in several cells of a box is reported once, from the first cell (lowest
        coordinates) that its own box shares with the query box: no sort, no hash.
        """
        box_lo = self._cell(lo)
        owner, cells = self._enumerate(box_lo, self._cell(hi))
        n = self.start[cells + 1] - self.start[cells]
        pair_owner = np.repeat(owner, n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        face = self.faces[np.repeat(self.start[cells], n) + local]
        first = self._flat(np.maximum(self.face_lo[face], box_lo[pair_owner]))
        keep = first == np.repeat(cells, n)
        return pair_owner[keep], face[keep]


# --------------------------------------------------------------------------------------------
# polygon clipping (F17 4.3.2)


def clip_polygons(poly: np.ndarray, count: np.ndarray, normal, offset: np.ndarray):
    """Clip convex polygons (P, M, 2) with ``count`` vertices to the half-plane
    normal . p <= offset.

    One Sutherland-Hodgman pass, vectorised over the polygons that cross the line (the others
    are returned as they are). Returns (polygons (P, M, 2), counts).
    """
    M = poly.shape[1]
    idx = np.arange(M)
    valid = idx[None] < count[:, None]
    di = poly @ np.asarray(normal, float) - offset[:, None]
    cut = np.flatnonzero((valid & (di > 0)).any(1))
    poly, count = poly.copy(), count.copy()
    if len(cut) == 0:
        return poly, count
    p, di, valid = poly[cut], di[cut], valid[cut]
    nxt = np.where(idx[None] + 1 < count[cut, None], idx[None] + 1, 0)
    q = np.take_along_axis(p, nxt[..., None], axis=1)
    dj = np.take_along_axis(di, nxt, axis=1)
    inside_i, inside_j = di <= 0, dj <= 0
    crossing = valid & (inside_i != inside_j)
    t = np.where(crossing, di / np.where(di != dj, di - dj, 1.0), 0.0)
    cand = np.stack([p, p + t[..., None] * (q - p)], axis=2).reshape(len(cut), 2 * M, 2)
    keep = np.stack([valid & inside_i, crossing], axis=2).reshape(len(cut), 2 * M)
    slot = np.cumsum(keep, axis=1) - 1  # kept vertices in order, packed
    row, col = np.nonzero(keep & (slot < M))
    out = np.zeros_like(p)
    out[row, slot[row, col]] = cand[row, col]
    poly[cut], count[cut] = out, np.minimum(keep.sum(1), M)
    return poly, count


def polygon_area(poly: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(P,) area of convex polygons by the shoelace formula (same units as the vertices^2)."""
    idx = np.arange(poly.shape[1])
    nxt = np.where(idx[None] + 1 < count[:, None], idx[None] + 1, 0)
    q = np.take_along_axis(poly, nxt[..., None], axis=1)
    cross = poly[..., 0] * q[..., 1] - poly[..., 1] * q[..., 0]
    return 0.5 * np.abs(np.where(idx[None] < count[:, None], cross, 0.0).sum(1))


def _affine(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(P, 2, 3) affine maps [x, y, 1] -> 2-D taking triangles ``src`` (P, 3, 2) onto ``dst``.

    Degenerate ``src`` triangles (zero area) get NaN maps.
    """
    e1, e2 = src[:, 1] - src[:, 0], src[:, 2] - src[:, 0]
    det = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
    det = np.where(np.abs(det) > 1e-300, det, np.nan)
    inv = (
        np.stack([np.stack([e2[:, 1], -e2[:, 0]], 1), np.stack([-e1[:, 1], e1[:, 0]], 1)], 1)
        / det[:, None, None]
    )
    f = np.stack([dst[:, 1] - dst[:, 0], dst[:, 2] - dst[:, 0]], axis=2)  # columns: edges
    m = np.einsum("pij,pjk->pik", f, inv)
    return np.concatenate(
        [m, (dst[:, 0] - np.einsum("pij,pj->pi", m, src[:, 0]))[..., None]], axis=2
    )


@dataclass
class SquarePolygons:
    """The per-triangle polygons of a batch of depositing squares (F17 4.3.2, Table 4.4).

    Attributes:
        event: (P,) deposit event owning each polygon.
        face: (P,) triangle the polygon lies on.
        square_xy: (P, 8, 2) vertices in the square frame (e, v) relative to the centre [m].
        count: (P,) number of valid vertices.
        texel_xy: (P, 8, 2) atlas texel-centre coordinates (x = u R - 1/2, y = (1 - v) R - 1/2)
            of the vertices, NaN beyond ``count`` and on faces with no UV area.
        world_area: (P,) polygon area on its triangle [m^2].
        to_square: (P, 2, 3) affine map from texel coordinates (x, y, 1) on the polygon's face
            to the square frame [m] (NaN on faces with no UV area).
    """

    event: np.ndarray
    face: np.ndarray
    square_xy: np.ndarray
    count: np.ndarray
    texel_xy: np.ndarray
    world_area: np.ndarray
    to_square: np.ndarray


@dataclass
class Footprint:
    """Texels touched by a batch of deposit events.

    Attributes:
        event: (n,) event index of each (event, texel) pair.
        texel: (n,) flat atlas texel.
        weight: (n,) splat value S in [0, 1] at the texel (eq. 4.13).
        norm: (k,) per event sum of S * texel area [m^2]: the deposit's world-space footprint.
    """

    event: np.ndarray
    texel: np.ndarray
    weight: np.ndarray
    norm: np.ndarray


class Depositor:
    """Turns surface hits into atlas footprints and moves material between particles and atlas.

    Args:
        surface: the UV-mapped surface [m] (simulation vertices and faces as traced).
        atlas: the material atlas over ``surface``.
        mode: "square" (depositing squares, F17 4.3) or "texel" (one texel per deposit, Guenther
            et al. 2012, the baseline).
        splats: splat names or image paths; events refer to them by index.
        max_size: largest depositing square expected [m] (sets the spatial hash cell).
    """

    def __init__(
        self,
        surface: SurfaceMesh,
        atlas: MaterialAtlas,
        mode: str = "square",
        splats=("round",),
        max_size: float = 0.01,
    ):
        if mode not in DEPOSIT_MODES:
            raise ValueError(f"deposit mode {mode!r}; allowed: {', '.join(DEPOSIT_MODES)}")
        self.surface, self.atlas, self.mode = surface, atlas, mode
        self.splats = np.stack([load_splat(s) for s in splats])
        self.uv_tri = surface.uvs[surface.uv_faces]
        self.max_size = float(max_size)
        self.set_vertices(surface.vertices)

    def set_vertices(self, vertices: np.ndarray) -> None:
        """Lay squares out on the surface with ``vertices`` (n, 3) [m] (e.g. the deformed skin)."""
        f = self.surface.faces
        self.tri = vertices[f]
        edge = self.tri[:, 1] - self.tri[:, 0]
        cross = np.cross(edge, self.tri[:, 2] - self.tri[:, 0])
        self.normal = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
        self.edge = edge / np.maximum(np.linalg.norm(edge, axis=1, keepdims=True), 1e-300)
        mean_edge = float(np.linalg.norm(edge, axis=1).mean())
        self.grid = TriangleGrid(vertices, f, max(2.0 * mean_edge, 0.5 * self.max_size))
        self.centroid = self.tri.mean(1)
        self.radius = np.sqrt(
            np.einsum(
                "fjd,fjd->fj", self.tri - self.centroid[:, None], self.tri - self.centroid[:, None]
            ).max(1)
        )

    # ---------------------------------------------------------------- geometry
    def square_polygons(self, x: np.ndarray, face: np.ndarray, size: np.ndarray) -> SquarePolygons:
        """Clip the squares (centre ``x`` (k, 3) on ``face``, edge ``size`` [m]) into triangles."""
        n, e = self.normal[face], self.edge[face]
        v = np.cross(n, e)
        half = 0.5 * size
        event, cand, a, b, facing = self._candidates(x, face, n, e, v, half)
        poly = np.zeros((len(event), _MAX_POLY, 2))
        poly[:, :3] = np.stack([a, b], axis=2)
        count = np.full(len(event), 3)
        for normal in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            poly, count = clip_polygons(poly, count, normal, half[event])
        keep = count >= 3
        event, cand, poly, count, facing = (
            event[keep],
            cand[keep],
            poly[keep],
            count[keep],
            facing[keep],
        )
        tri2 = np.stack([a[keep], b[keep]], axis=2)  # (P, 3, 2) square frame
        # texel-centre coordinates (x = u R - 1/2, y = (1 - v) R - 1/2) of each polygon's face
        R = self.atlas.resolution
        t = self.uv_tri[cand]
        texel_tri = np.stack([t[..., 0] * R - 0.5, (1.0 - t[..., 1]) * R - 0.5], axis=2)
        to_texel = _affine(tri2, texel_tri)
        xy = np.einsum("pij,pmj->pmi", to_texel[..., :2], poly) + to_texel[:, None, :, 2]
        xy[np.arange(_MAX_POLY)[None] >= count[:, None]] = np.nan
        area = polygon_area(poly, count) / facing
        return SquarePolygons(event, cand, poly, count, xy, area, _affine(texel_tri, tri2))

    def _candidates(self, x, face, n, e, v, half):
        """(event, face, a (P, 3), b (P, 3), facing (P,)) of triangles that may meet each square.

        a, b are the triangle corners in the square frame (e, v) [m]; kept are triangles facing
        the square (cosine >= MIN_FACING) whose extent along e, v and n overlaps the square's
        (+-half). When all four corners lie on the hit face it is the only candidate (F17's fast
        path); otherwise candidates come from the spatial hash, after a bounding-sphere test that
        cannot reject a triangle the extent test would keep.
        """
        k = len(x)
        corners = x[:, None] + half[:, None, None] * (
            np.array([-1, 1, -1, 1])[None, :, None] * e[:, None]
            + np.array([1, 1, -1, -1])[None, :, None] * v[:, None]
        )  # ul ur ll lr, 4.7-4.10
        bary = barycentric(
            corners.reshape(-1, 3), *(np.repeat(self.tri[face, j], 4, axis=0) for j in range(3))
        ).reshape(k, 4, 3)
        single = (bary >= -1e-12).all(axis=(1, 2))
        ext = half[:, None] * (np.abs(e) + np.abs(v) + np.abs(n))
        many = np.flatnonzero(~single)
        ev, fc = self.grid.query(x[many] - ext[many], x[many] + ext[many])
        ev = many[ev]
        reach = self.radius[fc] + half[ev]
        near = (
            np.einsum("pd,pd->p", self.centroid[fc] - x[ev], self.centroid[fc] - x[ev])
            <= 3 * reach**2
        )
        near &= np.einsum("pd,pd->p", self.normal[fc], n[ev]) >= MIN_FACING
        event = np.concatenate([np.flatnonzero(single), ev[near]])
        cand = np.concatenate([face[single], fc[near]])
        frame = np.stack([e, v, n], axis=2)[event]  # columns e, v, n
        abh = np.matmul(self.tri[cand] - x[event, None], frame)  # (P, 3 corners, 3)
        facing = np.einsum("pd,pd->p", self.normal[cand], n[event])
        hp = half[event, None]
        keep = (facing >= MIN_FACING) & (abh.min(1) <= hp).all(1) & (abh.max(1) >= -hp).all(1)
        return event[keep], cand[keep], abh[keep, :, 0], abh[keep, :, 1], facing[keep]

    def footprint(
        self, x: np.ndarray, face: np.ndarray, bary: np.ndarray, size: np.ndarray, splat: np.ndarray
    ) -> Footprint:
        """Atlas texels and splat weights of deposit events at ``x`` (k, 3) [m] on ``face``.

        ``bary`` (k, 3) are the barycentrics of ``x`` on its face, ``size`` (k,) the square edge
        [m], ``splat`` (k,) indices into the splat list. Events whose square covers no texel
        centre (squares smaller than a texel) fall back to the one texel holding ``x``.
        """
        atlas = self.atlas
        k = len(x)
        area = atlas.texel_area.ravel()
        hit_texel = atlas.texel_at(np.einsum("kc,kcd->kd", bary, self.uv_tri[face]))
        if self.mode == "texel" or k == 0:
            return Footprint(np.arange(k), hit_texel, np.ones(k), area[hit_texel])
        poly = self.square_polygons(x, face, np.asarray(size, float))
        R = atlas.resolution
        usable = np.flatnonzero(np.isfinite(poly.to_square).all(axis=(1, 2)))
        xy = poly.texel_xy[usable]
        pid, col, row = texels_in_boxes(np.nanmin(xy, 1), np.nanmax(xy, 1), R)
        pid = usable[pid]
        texel = row * R + col
        own = atlas.texel_face.ravel()[texel] == poly.face[pid]
        pid, texel, row, col = pid[own], texel[own], row[own], col[own]
        m = poly.to_square[pid]
        sa = m[:, 0, 0] * col + m[:, 0, 1] * row + m[:, 0, 2]
        sb = m[:, 1, 0] * col + m[:, 1, 1] * row + m[:, 1, 2]
        ev = poly.event[pid]
        half = 0.5 * np.asarray(size, float)[ev]
        inside = (np.abs(sa) <= half) & (np.abs(sb) <= half)
        ev, texel, sa, sb, half = ev[inside], texel[inside], sa[inside], sb[inside], half[inside]
        # splat coordinates by scalar projection onto the square edges (4.11-4.12): ul -> (0, 0)
        weight = _bilinear(
            self.splats, np.asarray(splat)[ev], (sa + half) / (2 * half), (half - sb) / (2 * half)
        )
        norm = np.bincount(ev, weight * area[texel], minlength=k).astype(np.float64)  # int if empty
        empty = np.flatnonzero(norm <= 0)
        if len(empty):
            keep = np.isin(ev, empty, invert=True)
            ev = np.concatenate([ev[keep], empty])
            texel = np.concatenate([texel[keep], hit_texel[empty]])
            weight = np.concatenate([weight[keep], np.ones(len(empty))])
            norm[empty] = area[hit_texel[empty]]
        return Footprint(ev, texel, weight, norm)

    # ---------------------------------------------------------------- material transfer (F17 4.2.2)
    def exchange(self, fp: Footprint, deposit: np.ndarray, pickup: np.ndarray) -> np.ndarray:
        """Deposit ``deposit`` (k, C) [kg] and pick up fractions ``pickup`` (k, C) [1] over ``fp``.

        Pick-up reads the atlas before this batch's deposits: each event takes ``c * S`` of each
        texel's material (scaled down where overlapping events together ask for more than all of
        it). Deposits add ``amount * S / norm`` [kg/m^2] per texel. Returns the picked-up amounts
        (k, C) [kg]. Atlas world totals change by exactly ``deposit.sum(0) - picked.sum(0)``.
        """
        atlas = self.atlas
        RR = atlas.resolution**2
        flat = atlas.flat
        area = atlas.texel_area.ravel()[fp.texel]
        k, C = deposit.shape
        picked = np.zeros((k, C))
        for c in np.flatnonzero((pickup > 0).any(0)):
            ask = pickup[fp.event, c] * fp.weight
            total = np.bincount(fp.texel, ask, minlength=RR)[fp.texel]
            take = ask / np.maximum(total, 1.0) * flat[c, fp.texel]
            picked[:, c] = np.bincount(fp.event, take * area, minlength=k)
            flat[c] -= np.bincount(fp.texel, take, minlength=RR)
            np.maximum(flat[c], 0.0, out=flat[c])
        share = fp.weight / fp.norm[fp.event]
        for c in np.flatnonzero((deposit > 0).any(0)):
            flat[c] += np.bincount(fp.texel, deposit[fp.event, c] * share, minlength=RR)
        return picked
