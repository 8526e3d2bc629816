"""Texel enumeration shared by every UV rasteriser (atlas operators, deposits, chart checks)."""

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
