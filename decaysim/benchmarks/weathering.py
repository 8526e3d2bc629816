"""Gamma-ton tracing throughput against plain Embree ray casting (issue 6, F17 4.2).

``gammaton_segments_per_s`` is the whole first pass without material recording (emission,
segments, surface reactions, probability updates, transport bookkeeping) divided into the
segments it traced. ``raw_ray_intersections_per_s`` casts the same number of rays, in the same
wavefront sizes, with a plain ``scene.ray_intersect`` on the same scene in the same run; ``ratio``
is their quotient. ``deposits_per_s`` times depositing squares (footprint + atlas update) on the
contacts of a second, recording pass. The thesis gives no timing for this chapter.
"""

from __future__ import annotations

import time

import numpy as np

from ..solvers.weathering import WeatheringParams, WeatheringSolver


def _rain(count: int, resolution: int, deposit: bool) -> WeatheringParams:
    return WeatheringParams.from_dict({
        "atlas": {"channels": ["metal", "rust", "water"], "resolution": resolution,
                  "initial": {"metal": 1.0}},
        "transport": {"deposit": {"water": 0.02 if deposit else 0.0}},
        "surface": {"delta": [0.0, 0.4, 0.0005]},
        "tracing": {"segment_length": 0.01, "max_steps": 300},
        "source": [{"type": "environment", "count": count, "direction": [0.2, 0.0, -1.0],
                    "speed": 3.0, "motion": [0.3, 0.02, 0.68],
                    "carry": {"water": 1e-5 if deposit else 0.0}, "size": 0.01, "splat": "blurred"}]})


def bench_weathering(surface=None, particles: int = 200_000, deposit_particles: int = 20_000,
                     resolution: int = 512) -> dict:
    """Throughput numbers on ``surface`` (default: the procedural prop, ``test`` preset)."""
    from ..backend import mitsuba

    if surface is None:
        from ..assets import build_asset

        surface = build_asset("prop", "test").skin
    mi = mitsuba()
    import drjit as dr

    solver = WeatheringSolver(surface, params=_rain(particles, resolution, deposit=False))
    solver.trace_pass()                                   # warm-up: kernels compiled and cached
    sizes = []
    original = solver.scene

    class Recorder:                                       # remembers the wavefront sizes
        def ray_intersect_preliminary(self, ray):
            sizes.append(dr.width(ray.o))
            return original.ray_intersect_preliminary(ray)

    solver.scene = Recorder()
    stats = solver.trace_pass()
    solver.scene = original
    # plain ray casting: same scene, same number of rays per call
    rng = np.random.default_rng(1)
    lo, hi = surface.vertices.min(0), surface.vertices.max(0)
    o = rng.uniform(lo, hi, (max(sizes), 3)).astype(np.float32)
    d = rng.normal(size=(max(sizes), 3)).astype(np.float32)
    start = time.perf_counter()
    for n in sizes:
        ray = mi.Ray3f(mi.Point3f(o[:n, 0], o[:n, 1], o[:n, 2]), mi.Vector3f(d[:n, 0], d[:n, 1], d[:n, 2]))
        si = original.ray_intersect(ray)
        dr.eval(si)
        si.t.numpy()
    raw_s = time.perf_counter() - start
    raw = sum(sizes) / raw_s
    segments = stats.segments / stats.seconds_total
    recording = WeatheringSolver(surface, params=_rain(deposit_particles, resolution, deposit=True))
    rec = recording.trace_pass()
    return {
        "triangles": int(len(surface.faces)),
        "particles": int(particles),
        "segments": int(stats.segments),
        "steps": int(stats.steps),
        "gammaton_segments_per_s": float(segments),
        "raw_ray_intersections_per_s": float(raw),
        "ratio": float(segments / raw),
        "deposits": int(rec.deposits),
        "deposits_per_s": float(rec.deposits / max(rec.seconds_deposit, 1e-12)),
        "recording_pass_s": float(rec.seconds_total),
    }
