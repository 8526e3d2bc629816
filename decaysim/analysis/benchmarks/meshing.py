"""Input-surface validation time and memory on a large mixed-size mesh (issue 19 targets).

The test mesh stands for a third-party scan: a fine UV sphere of about ``faces`` triangles
(slivers at the poles, broad quads' halves at the equator) beside a coarse icosahedron whose
20 large triangles have bounding boxes over much of the fine sphere. A search radius set by the
largest triangle made the old check quadratic on such a mesh (33 s and 6.5 GB on a 100k-face
bust); :func:`~decaysim.geometry.meshing.validate_surface` must take <= 5 s and <= 1 GB.
"""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import numpy as np

from decaysim.geometry.meshing import concatenate, validate_surface
from decaysim.geometry.surface import SurfaceMesh

TARGET_S = 5.0
TARGET_PEAK_MB = 1000.0


def _outward(points, faces, name: str) -> SurfaceMesh:
    mesh = SurfaceMesh(np.asarray(points, float), faces, name=name)
    if mesh.enclosed_volume() < 0:
        mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1].copy(), name=name)
    return mesh


def mixed_size_mesh(faces: int = 100_000) -> SurfaceMesh:
    """A closed outward surface of about ``faces`` triangles over four decades of sizes: a fine
    UV sphere of radius 0.1 m and a coarse icosahedron of radius 0.3 m beside it [m]."""
    import pyvista as pv

    theta = max(8, int(np.ceil(1.0 + np.sqrt(1.0 + faces))))  # theta^2 - 2 theta faces
    sphere = pv.Sphere(radius=0.1, theta_resolution=theta, phi_resolution=theta // 2 + 1)
    sphere = sphere.triangulate().clean()
    ico = pv.Icosahedron(radius=0.3, center=(0.42, 0.0, 0.0)).triangulate().clean()
    parts = [
        _outward(m.points, m.faces.reshape(-1, 4)[:, 1:], name)
        for m, name in ((sphere, "fine"), (ico, "coarse"))
    ]
    return concatenate(parts, name="mixed-size scan")


def _memory_mb(field: str) -> float | None:
    """A ``/proc/self/status`` memory figure [MB] (VmRSS, VmHWM), None where there is none."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1e3
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset the process's peak RSS (VmHWM) to its current RSS (Linux ``clear_refs``)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def bench_meshing(faces: int = 100_000, repeats: int = 3) -> dict:
    """Time [s] and memory [MB] of validating :func:`mixed_size_mesh` (``faces`` triangles).

    ``validate_s``: median wall time of :func:`validate_surface` over ``repeats`` runs.
    ``peak_rss_increase_mb``: the process's peak resident memory during one validation above
    its resident memory before (Linux; None elsewhere). ``peak_alloc_mb``: the peak of the
    Python and numpy allocations during one validation (tracemalloc; timed separately, since
    tracing slows allocation).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    mesh = mixed_size_mesh(faces)
    sizes = np.sqrt(mesh.face_areas())
    times = []
    rss_before = _memory_mb("VmRSS")
    has_peak = _reset_peak_rss()
    for _ in range(repeats):
        start = time.perf_counter()
        validate_surface(mesh)
        times.append(time.perf_counter() - start)
    peak = _memory_mb("VmHWM") if has_peak else None
    tracemalloc.start()
    validate_surface(mesh)
    alloc_peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    validate_s = float(np.median(times))
    increase = None if peak is None or rss_before is None else peak - rss_before
    return {
        "faces": len(mesh.faces),
        "triangle_size_ratio": float(sizes.max() / sizes.min()),
        "validate_s": validate_s,
        "validate_s_runs": times,
        "peak_rss_increase_mb": increase,
        "peak_alloc_mb": alloc_peak,
        "target_s": TARGET_S,
        "target_peak_mb": TARGET_PEAK_MB,
        "meets_targets": validate_s <= TARGET_S
        and max(alloc_peak, increase or 0.0) <= TARGET_PEAK_MB,
    }
