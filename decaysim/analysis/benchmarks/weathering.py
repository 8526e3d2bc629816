"""Gamma-ton tracing throughput against plain Embree ray casting (issue 6, F17 4.2).

``gammaton_segments_per_s`` is the whole first pass without material recording (emission,
segments, surface reactions, probability updates, transport bookkeeping) divided into the
segments it traced. ``raw_ray_intersections_per_s`` casts the same number of rays, in the same
wavefront sizes (the particles alive at each step of that pass), with a plain
``scene.ray_intersect`` on the same scene in the same run; ``ratio`` is their quotient. Both are
the best of ``repeats`` alternating runs after a warm-up (compiled kernels), so load from other
processes on the machine hits them alike. Those rays are unbounded and ask for full surface
interactions, while most gamma-ton segments are short preliminary queries, so the ratio can
exceed 1; ``raw_segment_casts_per_s`` is the stricter floor (the same rays cut to the segment
length, ``ray_intersect_preliminary``) and ``segment_ratio`` the quotient against it.
``deposits_per_s`` times depositing squares (footprint + atlas update) on the contacts of a second,
recording pass. The numbers are given for the procedural prop and for the prop subdivided to over
100k triangles (``fine_mesh``). The thesis gives no timing for this chapter.
"""

from __future__ import annotations

import time

import numpy as np

from decaysim.geometry.surface import SurfaceMesh
from decaysim.solvers.weathering import WeatheringParams, WeatheringSolver


def _rain(count: int, resolution: int, deposit: bool) -> WeatheringParams:
    return WeatheringParams.from_dict(
        {
            "atlas": {
                "channels": ["metal", "rust", "water"],
                "resolution": resolution,
                "initial": {"metal": 1.0},
            },
            "transport": {"deposit": {"water": 0.02 if deposit else 0.0}},
            "surface": {"delta": [0.0, 0.4, 0.0005]},
            "tracing": {"segment_length": 0.01, "max_steps": 300},
            "source": [
                {
                    "type": "environment",
                    "count": count,
                    "direction": [0.2, 0.0, -1.0],
                    "speed": 3.0,
                    "motion": [0.3, 0.02, 0.68],
                    "carry": {"water": 1e-5 if deposit else 0.0},
                    "size": 0.01,
                    "splat": "blurred",
                }
            ],
        }
    )


def _split(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision: every triangle into four; shared edges get one new point."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    ab, bc, ca = (len(points) + inverse.reshape(-1, 3)).T
    a, b, c = faces.T
    points = np.concatenate([points, 0.5 * (points[unique[:, 0]] + points[unique[:, 1]])])
    return points, np.concatenate(
        [np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
    )


def subdivide(surface: SurfaceMesh, levels: int = 1) -> SurfaceMesh:
    """``surface`` with every triangle split into 4^levels (same shape and UV layout)."""
    v, f, uv, uf = surface.vertices, surface.faces, surface.uvs, surface.uv_faces
    for _ in range(levels):
        v, f = _split(v, f)
        uv, uf = _split(uv, uf)
    return SurfaceMesh(v, f, uv, uf, name=surface.name)


def _raw_rays(
    scene, sizes: np.ndarray, lo: np.ndarray, hi: np.ndarray, segment_length: float | None = None
) -> float:
    """Seconds for plain ``scene.ray_intersect`` on random rays in wavefronts of ``sizes``
    (``segment_length`` [m]: ``ray_intersect_preliminary`` on rays of that length instead)."""
    from decaysim.core.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    rng = np.random.default_rng(1)
    o = rng.uniform(lo, hi, (int(max(sizes)), 3)).astype(np.float32)
    d = rng.normal(size=(int(max(sizes)), 3)).astype(np.float32)
    start = time.perf_counter()
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for n in sizes:
        ray = mi.Ray3f(
            mi.Point3f(o[:n, 0], o[:n, 1], o[:n, 2]), mi.Vector3f(d[:n, 0], d[:n, 1], d[:n, 2])
        )
        if segment_length is None:
            si = scene.ray_intersect(ray)
        else:
            ray.maxt = mi.Float(segment_length)
            si = scene.ray_intersect_preliminary(ray)
        dr.eval(si)
        si.t.numpy()
    return time.perf_counter() - start


def _throughput(
    surface: SurfaceMesh, particles: int, deposit_particles: int, resolution: int, repeats: int
) -> dict:
    """The benchmark numbers on one surface."""
    solver = WeatheringSolver(surface, params=_rain(particles, resolution, deposit=False))
    lo, hi = surface.vertices.min(0), surface.vertices.max(0)
    stats = solver.trace_pass()  # warm-up: kernels compiled and cached
    length = solver.params.segment_length
    _raw_rays(solver.tracer.scene, stats.live_per_step[:2], lo, hi)
    _raw_rays(solver.tracer.scene, stats.live_per_step[:2], lo, hi, length)
    trace_s, raw_s, short_s = [], [], []
    for _ in range(repeats):
        stats = solver.trace_pass()
        trace_s.append(stats.seconds_total)
        raw_s.append(_raw_rays(solver.tracer.scene, stats.live_per_step, lo, hi))
        short_s.append(_raw_rays(solver.tracer.scene, stats.live_per_step, lo, hi, length))
    segments = stats.segments / min(trace_s)
    raw = stats.live_per_step.sum() / min(raw_s)
    short = stats.live_per_step.sum() / min(short_s)
    recording = WeatheringSolver(surface, params=_rain(deposit_particles, resolution, deposit=True))
    recording.trace_pass()  # warm-up
    rec = recording.trace_pass()
    return {
        "triangles": int(len(surface.faces)),
        "particles": int(particles),
        "segments": int(stats.segments),
        "steps": int(stats.steps),
        "launches": int(stats.launches),
        "gammaton_segments_per_s": float(segments),
        "raw_ray_intersections_per_s": float(raw),
        "ratio": float(segments / raw),
        "raw_segment_casts_per_s": float(short),
        "segment_ratio": float(segments / short),
        "deposits": int(rec.deposits),
        "deposits_per_s": float(rec.deposits / max(rec.seconds_deposit, 1e-12)),
        "recording_pass_s": float(rec.seconds_total),
    }


def bench_weathering(
    surface=None,
    *,
    particles: int = 200_000,
    deposit_particles: int = 20_000,
    resolution: int = 512,
    repeats: int = 3,
    fine_levels: int = 2,
) -> dict:
    """Throughput on ``surface`` (default: the procedural prop, ``test`` preset), and on it
    subdivided ``fine_levels`` times under ``fine_mesh`` (the prop: 118k triangles)."""
    if surface is None:
        from decaysim.assets.build import build_asset

        surface = build_asset("prop", "test").skin
    result = _throughput(surface, particles, deposit_particles, resolution, repeats)
    if fine_levels > 0:
        result["fine_mesh"] = _throughput(
            subdivide(surface, fine_levels), particles, deposit_particles, resolution, repeats
        )
    return result
