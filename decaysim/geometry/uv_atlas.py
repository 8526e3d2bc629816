"""Automatic UV atlas for closed triangle meshes: box-projection charts, shelf packing.

Charting: each face goes to the axis direction (+-x, +-y, +-z) its normal is closest to; a few
rounds of majority voting over edge neighbours remove tiny islands (a face only switches to a
direction it still faces, so no projected triangle flips). Connected components of equal direction
(and equal density multiplier) are the charts. Each chart is projected onto the plane normal to its
direction, scaled to a uniform texel density (times an optional per-face multiplier), and the chart
rectangles are shelf-packed into [0, 1]^2 with a gutter. A chart whose projection overlaps itself
(a fold seen twice along its axis) is split until none does. UVs are split at chart boundaries:
``uv_faces`` index one UV corner per (vertex, chart) pair.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from decaysim.geometry.raster import rasterize_uv

# Direction k is axis k // 2 with sign +1 for even k, -1 for odd k. (u, v) axes with u x v = d,
# so a face facing d projects counter-clockwise.
_DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_UV_AXES = np.array([[1, 2], [2, 1], [2, 0], [0, 2], [0, 1], [1, 0]])

#: smallest cosine between a face normal and its chart direction that smoothing may assign
MIN_FACING = 0.25


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z component of the cross product of 2-D vectors (..., 2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (m, 3) and face areas (m,) [m^2]."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(double_area, 1e-300)[:, None], 0.5 * double_area


def face_neighbours(faces: np.ndarray) -> np.ndarray:
    """(m, 3) face across each edge (corner k -> k+1) of a closed, manifold, oriented mesh."""
    m = len(faces)
    heads = faces.ravel()
    tails = np.roll(faces, -1, axis=1).ravel()
    n = int(faces.max()) + 1
    key = heads * n + tails
    twin_key = tails * n + heads
    order = np.argsort(key)
    pos = np.searchsorted(key[order], twin_key)
    pos = np.minimum(pos, len(key) - 1)
    twin = order[pos]
    if not np.array_equal(key[twin], twin_key):
        raise ValueError("mesh is not closed, manifold and consistently oriented")
    return (twin // 3).reshape(m, 3)


def _components(n_faces: int, neighbours: np.ndarray, same: np.ndarray) -> np.ndarray:
    """Connected components over face edges where ``same`` (m, 3) is True."""
    rows = np.repeat(np.arange(n_faces), 3)[same.ravel()]
    cols = neighbours.ravel()[same.ravel()]
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_faces, n_faces))
    return connected_components(graph, directed=False)[1]


def _smoothed_directions(normals: np.ndarray, neighbours: np.ndarray, rounds: int) -> np.ndarray:
    """Closest-axis direction per face, then ``rounds`` of neighbour majority voting."""
    facing = normals @ _DIRECTIONS.T  # (m, 6) cosines
    label = np.argmax(facing, axis=1)
    rows = np.arange(len(label))
    for _ in range(rounds):
        nb = label[neighbours]
        majority = np.where(nb[:, 1] == nb[:, 2], nb[:, 1], nb[:, 0])
        has_majority = (nb[:, 0] == nb[:, 1]) | (nb[:, 0] == nb[:, 2]) | (nb[:, 1] == nb[:, 2])
        switch = has_majority & (majority != label) & (facing[rows, majority] >= MIN_FACING)
        label = np.where(switch, majority, label)
    return label


def chart_overlaps(uvs, uv_faces, face_chart, resolution: int = 512) -> tuple[int, np.ndarray]:
    """Overlap diagnostics at the centres of a ``resolution``^2 pixel grid.

    Pixels are covered strictly (:func:`~decaysim.geometry.raster.rasterize_uv` with
    ``strict=True``), so a pixel centre on an edge two faces of a chart share is no overlap.
    Returns (n_cross, self_overlapping): the number of pixels covered by two or more different
    charts, and the ids of charts that cover some pixel twice themselves.
    """
    pixel, face, _ = rasterize_uv(uvs, uv_faces, resolution, strict=True, every=True)
    n_charts = int(face_chart.max()) + 1
    key, count = np.unique(pixel * n_charts + face_chart[face], return_counts=True)
    n_cross = int((np.bincount(key // n_charts) > 1).sum())
    return n_cross, np.unique(key[count > 1] % n_charts)


def _shelf_pack(widths: np.ndarray, heights: np.ndarray, gutter: float, scale: float):
    """Place rectangles (world size * scale + gutter) in rows of width 1, tallest first.

    Returns (offsets (k, 2) lower-left corners in [0, 1] units, total height used).
    """
    w = widths * scale + gutter
    h = heights * scale + gutter
    order = np.argsort(-h, kind="stable")
    offsets = np.zeros((len(w), 2))
    start, y = 0, 0.0
    while start < len(order):
        run = np.cumsum(w[order[start:]])
        n_row = max(int(np.searchsorted(run, 1.0, side="right")), 1)
        row = order[start : start + n_row]
        offsets[row, 0] = np.concatenate([[0.0], run[: n_row - 1]]) + 0.5 * gutter
        offsets[row, 1] = y + 0.5 * gutter
        y += h[row[0]]
        start += n_row
    return offsets, y


def _split_chart(chart_faces: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Boolean mask halving a chart at the median of its longest centroid extent."""
    c = centroids[chart_faces]
    axis = int(np.argmax(np.ptp(c, axis=0)))
    return c[:, axis] > np.median(c[:, axis])


def build_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    density_scale: np.ndarray | None = None,
    gutter_texels: float = 4.0,
    resolution: int = 1024,
    smoothing_rounds: int = 4,
    max_split_rounds: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UV atlas of a closed, manifold, outward-oriented triangle mesh.

    Args:
        vertices: (n, 3) positions [m].
        faces: (m, 3) vertex indices, counter-clockwise seen from outside.
        density_scale: optional (m,) per-face texel-density multiplier [-]; faces with different
            multipliers never share a chart. None: uniform density.
        gutter_texels: minimum gap between charts and to the border [texels at ``resolution``].
        resolution: texture side the gutter refers to [texels].
        smoothing_rounds: rounds of majority voting on the projection directions.
        max_split_rounds: rounds of splitting self-overlapping charts.

    Returns:
        uvs (k, 2) in [0, 1]^2, uv_faces (m, 3) indices into uvs, face_chart (m,) chart ids.
        Texel density sqrt(UV area / world area) is the same for every chart up to
        ``density_scale``.
    """
    vertices = np.asarray(vertices, float)
    faces = np.asarray(faces, np.int64)
    m = len(faces)
    scale_face = (
        np.ones(m)
        if density_scale is None
        else np.broadcast_to(np.asarray(density_scale, float), (m,)).copy()
    )
    if np.any(scale_face <= 0):
        raise ValueError("density_scale must be positive")
    normals, areas = face_normals(vertices, faces)
    neighbours = face_neighbours(faces)
    label = _smoothed_directions(normals, neighbours, smoothing_rounds)
    same = (label[neighbours] == label[:, None]) & (scale_face[neighbours] == scale_face[:, None])
    face_chart = _components(m, neighbours, same)
    centroids = vertices[faces].mean(axis=1)
    gutter = gutter_texels / resolution

    for _ in range(max_split_rounds + 1):
        n_charts = int(face_chart.max()) + 1
        # planar projection of every face corner along its chart direction
        d = label[np.unique(face_chart, return_index=True)[1]]  # direction per chart
        axes = _UV_AXES[d[face_chart]]  # (m, 2)
        corner = vertices[faces]  # (m, 3, 3)
        proj = np.stack(
            [
                np.take_along_axis(corner, axes[:, None, k : k + 1].repeat(3, 1), 2)[..., 0]
                for k in range(2)
            ],
            axis=2,
        )  # (m, 3, 2)
        proj_area = 0.5 * np.abs(_cross2(proj[:, 1] - proj[:, 0], proj[:, 2] - proj[:, 0]))
        world = np.bincount(face_chart, areas, n_charts)
        projected = np.bincount(face_chart, proj_area, n_charts)
        chart_scale = np.bincount(face_chart, scale_face, n_charts) / np.bincount(
            face_chart, None, n_charts
        )
        stretch = chart_scale * np.sqrt(world / np.maximum(projected, 1e-300))
        proj = proj * stretch[face_chart][:, None, None]
        lo = np.full((n_charts, 2), np.inf)
        hi = np.full((n_charts, 2), -np.inf)
        np.minimum.at(lo, face_chart, proj.min(axis=1))
        np.maximum.at(hi, face_chart, proj.max(axis=1))
        size = hi - lo
        # largest scale whose shelf packing fits in height 1 (bisection on the scale)
        lo_s, hi_s = 0.0, 1.0 / max(size.max(), 1e-300)
        for _ in range(40):
            mid = 0.5 * (lo_s + hi_s)
            if _shelf_pack(size[:, 0], size[:, 1], gutter, mid)[1] <= 1.0:
                lo_s = mid
            else:
                hi_s = mid
        offsets, _ = _shelf_pack(size[:, 0], size[:, 1], gutter, lo_s)
        uv_corner = (proj - lo[face_chart][:, None]) * lo_s + offsets[face_chart][:, None]
        pairs = np.stack([faces.ravel(), np.repeat(face_chart, 3)], axis=1)
        _, first, inverse = np.unique(pairs, axis=0, return_index=True, return_inverse=True)
        uvs = uv_corner.reshape(-1, 2)[first]
        uv_faces = inverse.reshape(m, 3)
        _, bad = chart_overlaps(uvs, uv_faces, face_chart, resolution)
        if len(bad) == 0:
            break
        for c in bad:
            members = np.flatnonzero(face_chart == c)
            face_chart[members[_split_chart(members, centroids)]] = face_chart.max() + 1
        same = face_chart[neighbours] == face_chart[:, None]
        face_chart = _components(m, neighbours, same)
    else:
        raise RuntimeError(f"charts {bad.tolist()} still overlap themselves after splitting")
    return np.clip(uvs, 0.0, 1.0), uv_faces, face_chart


def chart_density(vertices, faces, uvs, uv_faces, face_chart) -> np.ndarray:
    """Texel density per chart, sqrt(UV area / world area) [1/m in UV units]."""
    _, world = face_normals(np.asarray(vertices, float), faces)
    t = uvs[uv_faces]
    uv_area = 0.5 * np.abs(_cross2(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))
    n = int(face_chart.max()) + 1
    return np.sqrt(np.bincount(face_chart, uv_area, n) / np.bincount(face_chart, world, n))
