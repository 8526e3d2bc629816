"""Numpy data as Dr.Jit LLVM arrays in 128-byte aligned memory (one compiled kernel per trace).

Dr.Jit maps a numpy array's memory instead of copying it and compiles separate kernels for
aligned and unaligned inputs (aligned to its SIMD packet: up to 16 doubles, 128 bytes). numpy
buffers are aligned only by chance, so a solver that converts fresh arrays every step would
recompile a kernel (about 50 ms for the shrinkage's local step) whenever the pattern of aligned
inputs changes. Copying into an aligned buffer first makes every input aligned.
"""

from __future__ import annotations

import numpy as np

from decaysim.core.backend import drjit

ALIGNMENT = 128
"""Byte alignment of the buffers handed to Dr.Jit (its widest SIMD packet, 16 doubles)."""


def _aligned(a, dtype) -> np.ndarray:
    """A 1-D copy of ``a`` as ``dtype`` whose data starts on an :data:`ALIGNMENT` boundary."""
    a = np.asarray(a, dtype=dtype).ravel()
    buffer = np.empty(a.nbytes + ALIGNMENT, dtype=np.uint8)
    start = -buffer.ctypes.data % ALIGNMENT
    out = buffer[start : start + a.nbytes].view(dtype)
    out[...] = a
    return out


def floats(a):
    """``a`` (any shape, flattened) as a Dr.Jit LLVM ``Float64`` array."""
    return drjit().llvm.Float64(_aligned(a, np.float64))


def uints(a):
    """``a`` (any shape, flattened, non-negative) as a Dr.Jit LLVM ``UInt32`` array."""
    return drjit().llvm.UInt32(_aligned(a, np.uint32))
