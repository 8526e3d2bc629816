"""The cache folder of derived data (``$DECAYSIM_CACHE_DIR`` or ``~/.cache/decaysim``): tet
meshes, asset meshes, skin-model tables. Every entry is named by a hash of everything it is
computed from, is written atomically (:mod:`decaysim.io.atomic`) and is loaded bitwise equal to
a fresh computation; an unreadable entry is computed again, never trusted. Serves every stage.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from decaysim.io.atomic import atomic_savez, open_npz


def cache_root() -> Path:
    """The cache folder: ``$DECAYSIM_CACHE_DIR`` or ``~/.cache/decaysim``."""
    root = os.environ.get("DECAYSIM_CACHE_DIR") or os.path.join(Path.home(), ".cache", "decaysim")
    return Path(root)


def content_hash(key, *, sources: Iterable[str | os.PathLike] = (), arrays=()) -> str:
    """A 24-hex-digit SHA-256 of ``repr(key)``, numpy's version, the bytes of the files
    ``sources`` (the code and data the entry is computed by) and of ``arrays``."""
    h = hashlib.sha256(repr((key, np.__version__)).encode())
    for source in sources:
        h.update(Path(source).read_bytes())
    for array in arrays:
        h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()[:24]


def cached_arrays(
    folder: str, name: str, build: Callable[[], dict[str, np.ndarray]]
) -> dict[str, np.ndarray]:
    """The arrays stored as ``<cache>/<folder>/<name>.npz``, or ``build()`` stored there first
    (when the entry is missing or unreadable)."""
    path = cache_root() / folder / f"{name}.npz"
    if path.exists():
        try:
            with open_npz(path) as data:
                return {key: data[key] for key in data.files}
        except (ValueError, OSError):
            pass
    arrays = build()
    atomic_savez(path, arrays, compressed=False)
    return arrays
