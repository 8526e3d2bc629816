"""Time units [s] and small vector helpers shared by every stage."""

from __future__ import annotations

import numpy as np

MINUTE = 60.0
"""One minute [s]."""
HOUR = 3600.0
"""One hour [s]."""
DAY = 86400.0
"""One day [s]."""


def unit(v) -> np.ndarray:
    """``v`` normalised, shape (3,) [1]; ValueError for a zero or non-finite vector."""
    v = np.asarray(v, dtype=np.float64)
    norm = np.linalg.norm(v)
    if not (np.isfinite(norm) and norm > 0):
        raise ValueError(f"direction {v.tolist()} has no length")
    return v / norm


def unit_rows(v: np.ndarray) -> np.ndarray:
    """``v`` normalised along its last axis [1], shape (..., 3); zero vectors stay zero."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)
