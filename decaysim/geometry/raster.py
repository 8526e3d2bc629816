"""UV rasterisation: the texels whose centres lie in UV triangles.

Texel enumeration (:func:`texels_in_boxes`) is shared by every rasteriser (atlas operators,
deposits, chart checks); :func:`rasterize_uv` is the one triangle rasteriser, with an inclusive
test for textures and a strict one for the atlas overlap diagnostics.
"""

from __future__ import annotations

import numpy as np


def texels_in_boxes(lo: np.ndarray, hi: np.ndarray, resolution: int):
    """Every texel centre inside each axis-aligned box, vectorised over the boxes.

    ``lo``, ``hi`` (k, 2) are box corners in texel-centre coordinates (texel (row i, column j)
    has its centre at (j, i)); boxes are clipped to the ``resolution`` x ``resolution`` grid.
    Returns (box, column, row) int arrays, one entry per (box, texel) candidate.
    """
    lo = np.clip(np.ceil(lo - 1e-9), 0, resolution - 1).astype(np.int64)
    hi = np.clip(np.floor(hi + 1e-9), 0, resolution - 1).astype(np.int64)
    size = np.maximum(hi - lo + 1, 0)
    count = size[:, 0] * size[:, 1]
    box = np.repeat(np.arange(len(count)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    width = np.maximum(size[box, 0], 1)
    return box, lo[box, 0] + local % width, lo[box, 1] + local // width


def rasterize_uv(
    uv: np.ndarray, faces: np.ndarray, resolution: int, *, strict: bool = False, every: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texels of a ``resolution`` x ``resolution`` texture whose centre lies in a UV triangle.

    Texel (row i, column j) has the flat index ``i * resolution + j`` and its centre at
    ``u = (j + 1/2) / resolution``, ``v = 1 - (i + 1/2) / resolution``: row 0 is the top of the
    texture (``v = 1``), as in image files. Vectorised: every (face, texel in its bounding box)
    candidate is tested at once.

    Args:
        uv: texture coordinates [1], shape (n, 2), in [0, 1]^2 with v up.
        faces: UV corner indices of the triangles, shape (m, 3), either orientation.
        resolution: texture width = height [texels].
        strict: False: inclusive test, every barycentric coordinate >= -1e-9 (a centre on a
            shared edge belongs to both triangles). True: strictly inside, the three edge
            functions of one sign, evaluated in v-up texel coordinates (a centre exactly on an
            edge belongs to neither triangle, so triangles that only share edges never cover a
            texel twice; this is the test the atlas overlap diagnostics count with).
        every: False: each covered texel once, with the lowest-numbered face covering it, in
            increasing texel order. True: one entry per covering (texel, face) pair.

    Returns:
        (texel, face, bary): flat texel indices, shape (k,); the covering face, shape (k,);
        barycentric coordinates [1] of the texel centre in that face, clipped to [0, 1],
        shape (k, 3).
    """
    if strict:
        # v-up texel coordinates: x = u R - 1/2, y = v R - 1/2 (y counts rows from v = 0).
        tri = uv[faces] * resolution - 0.5
        face, x, y = texels_in_boxes(tri.min(axis=1), tri.max(axis=1), resolution)
        p = np.stack([x, y], axis=1).astype(float)
        a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]

        def edge(s, t):
            return (t[:, 0] - s[:, 0]) * (p[:, 1] - s[:, 1]) - (t[:, 1] - s[:, 1]) * (
                p[:, 0] - s[:, 0]
            )

        e0, e1, e2 = edge(a, b), edge(b, c), edge(c, a)
        inside = ((e0 > 0) & (e1 > 0) & (e2 > 0)) | ((e0 < 0) & (e1 < 0) & (e2 < 0))
        face, x, row = face[inside], x[inside], resolution - 1 - y[inside]
        bary = barycentric_2d(p[inside], tri[face])
    else:
        # Texel space: x = u R - 1/2, y = (1 - v) R - 1/2, so texel (i, j) has centre (j, i).
        pts = np.stack([uv[:, 0] * resolution - 0.5, (1.0 - uv[:, 1]) * resolution - 0.5], axis=1)
        tri = pts[faces]
        face, x, row = texels_in_boxes(tri.min(axis=1), tri.max(axis=1), resolution)
        bary = barycentric_2d(np.stack([x, row], axis=1).astype(np.float64), tri[face])
        inside = (bary >= -1e-9).all(axis=1)
        face, x, row, bary = face[inside], x[inside], row[inside], bary[inside]
    texel = row * resolution + x
    if not every:
        texel, first = np.unique(texel, return_index=True)
        face, bary = face[first], bary[first]
    return texel, face, np.clip(bary, 0.0, 1.0)


def barycentric_2d(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates [1], shape (k, 3), of 2-D points in triangles.

    ``p`` points, shape (k, 2); ``tri`` triangle corners in the same frame, shape (k, 3, 2).
    Degenerate triangles give (1, 0, 0).
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) > 1e-300, den, np.inf)
    w1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    w2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1.0 - w1 - w2, w1, w2], axis=1)
