"""Gamma-ton tracing throughput against a replay of its own ray casts (issues 6, 17; F17 4.2).

One rain pass with deposits on (water is deposited at every contact and settles at the end) is
traced three ways on the same surface, in one run:

* recorded once: every segment the tracing kernels cast (origin, direction, length of its
  first ray, and of the wrap ray where a flowing particle lost the surface) is stored per kernel
  launch, with the number each particle cast in that launch;
* ``gammaton_segments_per_s``: the same pass (same seed, so the same particles, segments and
  launches) run as the solver runs it, deposits on: emission, segments, surface reactions,
  probability updates, transport bookkeeping and the depositing squares (rasterised into the
  atlas), over the segments it traced;
* ``replayed_segment_casts_per_s``: the recorded segments cast again with
  ``scene.ray_intersect_preliminary`` on the Dr.Jit device, one kernel per recorded launch of
  the same width, each particle casting its own recorded segments in order (both rays, masked
  as the tracer masks them). This is the floor:
  the ray casts alone, in the tracer's launch pattern.

``replay_ratio`` is gamma-ton segments/s over replayed casts/s (the share of the floor the
tracer reaches, 1 at best). ``deposits_per_s`` is the deposit events of the timed pass over the
time spent recording them (footprint and atlas update). Timings are the best of ``repeats``
alternating runs after a warm-up (compiled kernels), so load from other processes hits both
sides alike. The numbers are given for the procedural prop and for the prop subdivided to over
100k triangles (``fine_mesh``). The thesis gives no timing for this chapter.
"""

from __future__ import annotations

import time

import numpy as np

from decaysim.geometry.surface import SurfaceMesh
from decaysim.solvers.weathering import WeatheringParams, WeatheringSolver


def _rain(count: int, resolution: int, deposit: bool) -> WeatheringParams:
    """The benchmark's rain: environment gamma-tons that mostly flow (``deposit``: carrying
    water and depositing 2 % of it per contact)."""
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


def _replay(scene, launches: list) -> float:
    """Seconds to cast the recorded ``launches`` (``GammatonTracer.segments``) again."""
    import drjit as dr

    dr.sync_thread()
    start = time.perf_counter()
    for launch in launches:
        _replay_launch(scene, *launch)
    dr.sync_thread()  # LLVM kernels run asynchronously: wait for the last one
    return time.perf_counter() - start


def replayed_hits(scene, launches: list) -> int:
    """Surface hits of the recorded ``launches`` cast again (equals the pass's contacts)."""
    return sum(int(_replay_launch(scene, *launch).numpy().sum()) for launch in launches)


def _replay_launch(scene, first, wrap, count, stride: int):
    """One kernel: particle i casts its ``count[i]`` segments at slots ``i * stride + j``, each
    its first ray and, where one was cast (maxt > 0), its wrap ray; returns the segments with a
    hit per particle (evaluated)."""
    from decaysim.core.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    n = dr.width(count)
    lane, stride = dr.arange(mi.UInt32, n), dr.opaque(mi.UInt32, stride)

    def ray(rays, slot):
        o, d, maxt = rays
        r = mi.Ray3f(mi.Point3f(dr.gather(mi.Vector3f, o, slot)), dr.gather(mi.Vector3f, d, slot))
        r.maxt = dr.gather(mi.Float, maxt, slot)
        return r

    def cast(j, hits):
        slot = lane * stride + j
        r1, r2 = ray(first, slot), ray(wrap, slot)
        c1, c2 = r1.maxt > 0, r2.maxt > 0
        hit = c1 & scene.ray_intersect_preliminary(r1, active=c1).is_valid()
        hit |= c2 & scene.ray_intersect_preliminary(r2, active=c2).is_valid()
        return j + 1, hits + dr.select(hit, mi.UInt32(1), mi.UInt32(0))

    _, hits = dr.while_loop(
        (dr.zeros(mi.UInt32, n), dr.zeros(mi.UInt32, n)), lambda j, hits: j < count, cast
    )
    dr.eval(hits)
    return hits


def _throughput(surface: SurfaceMesh, particles: int, resolution: int, repeats: int) -> dict:
    """The benchmark numbers on one surface."""
    params = _rain(particles, resolution, deposit=True)
    solver = WeatheringSolver(surface, params=params)

    def same_pass():
        solver.rng = np.random.default_rng(params.seed)
        return solver.trace_pass()

    same_pass()  # warm-up: kernels compiled and cached
    solver.tracer.segments = []
    recorded = same_pass()
    launches, solver.tracer.segments = solver.tracer.segments, None
    replayed = sum(int(count.numpy().astype(np.int64).sum()) for *_, count, _ in launches)
    hits = replayed_hits(solver.tracer.scene, launches)  # also the warm-up
    if (replayed, len(launches), hits) != (
        recorded.segments,
        recorded.launches,
        recorded.contacts,
    ):
        raise RuntimeError(
            f"weathering benchmark: the replay cast {replayed} segments in {len(launches)} "
            f"launches with {hits} hits; the pass cast {recorded.segments} in "
            f"{recorded.launches} with {recorded.contacts} contacts"
        )
    passes, replay_s = [], []
    for _ in range(repeats):
        passes.append(same_pass())
        replay_s.append(_replay(solver.tracer.scene, launches))
    best = min(passes, key=lambda st: st.seconds_total)
    if best.segments != recorded.segments or best.deposits != recorded.deposits:
        raise RuntimeError("weathering benchmark: the timed pass differs from the recorded one")
    segments = best.segments / best.seconds_total
    floor = replayed / min(replay_s)
    return {
        "triangles": int(len(surface.faces)),
        "particles": int(particles),
        "segments": int(best.segments),
        "steps": int(best.steps),
        "launches": int(best.launches),
        "contacts": int(best.contacts),
        "replayed_hits": int(hits),
        "deposits": int(best.deposits),
        "gammaton_segments_per_s": float(segments),
        "replayed_segment_casts_per_s": float(floor),
        "replay_ratio": float(segments / floor),
        "deposits_per_s": float(best.deposits / max(best.seconds_deposit, 1e-12)),
        "pass_s": float(best.seconds_total),
        "trace_s": float(best.seconds_trace),
        "deposit_s": float(best.seconds_deposit),
        "replay_s": float(min(replay_s)),
    }


def bench_weathering(
    surface=None,
    *,
    particles: int = 50_000,
    resolution: int = 512,
    repeats: int = 3,
    fine_levels: int = 2,
) -> dict:
    """Throughput on ``surface`` (default: the procedural prop, ``test`` preset), and on it
    subdivided ``fine_levels`` times under ``fine_mesh`` (the prop: 118k triangles)."""
    if surface is None:
        from decaysim.assets.build import build_asset

        surface = build_asset("prop", "test").skin
    result = _throughput(surface, particles, resolution, repeats)
    if fine_levels > 0:
        result["fine_mesh"] = _throughput(
            subdivide(surface, fine_levels), particles, resolution, repeats
        )
    return result
