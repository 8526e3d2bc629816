"""Render cost of the ``skin`` BSDF against Mitsuba's built-in ``principled`` (issue 4).

One scene (a sphere in a uniform environment plus a point light, path tracer, depth 6) is
rendered with the same film, spp and sampler seed once with the ``skin`` BSDF (albedo from the
default :class:`~decaysim.optics.skin_optics.SkinState`) and once with ``principled`` (same RGB base
colour, roughness and index). Both scenes are first rendered once to exclude kernel compilation;
then each is rendered ``repeats`` times, alternating, and the median wall time is reported.

The sphere leaves about half the pixels to the environment, which dilutes the ratio; two
measurements isolate the BSDF (issue 17): the same render of a plane that fills the frame
(``plane_*``: every camera ray hits the BSDF), and direct ``eval`` and ``sample`` calls of the
two BSDFs on one batch of random surface interactions (``eval_*``, ``sample_*``: one kernel
each, no ray tracing), both timed as medians over ``repeats`` after a compiling run.
"""

from __future__ import annotations

import time

import numpy as np

from decaysim.core.backend import mitsuba


def _scene(mi, bsdf: dict, resolution: int, spp: int, *, plane: bool = False) -> object:
    shape = (
        {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(2.0), "bsdf": bsdf}
        if plane  # fills the 30 degree view from 5 units away (half width 1.34)
        else {"type": "sphere", "bsdf": bsdf}
    )
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 6},
            "sensor": {
                "type": "perspective",
                "fov": 30,
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]
                ),
                "film": {"type": "hdrfilm", "width": resolution, "height": resolution},
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "shape": shape,
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.3, 0.3, 0.3]}},
            "light": {
                "type": "point",
                "position": [2.0, 3.0, 4.0],
                "intensity": {"type": "rgb", "value": [20.0, 20.0, 20.0]},
            },
        }
    )


def bench_skin_bsdf(
    *,
    resolution: int = 256,
    spp: int = 64,
    repeats: int = 5,
    variant: str = "llvm_ad_rgb",
    samples: int = 1 << 20,
) -> dict:
    """Median times [s] with ``skin`` (``ours``) and ``principled`` (``builtin``).

    Returns ``ours_s, builtin_s, ratio`` (ours/builtin) of the sphere render, the same for the
    frame-filling plane (``plane_*``) and for direct ``eval_*`` / ``sample_*`` calls on
    ``samples`` interactions, and the settings (``variant``, ``resolution`` [px], ``spp``,
    ``direct_samples``, ``repeats``).
    """
    from decaysim.optics.appearance.skin import albedo_rgb
    from decaysim.optics.skin_optics import TISSUE_INDEX, SkinState

    mi = mitsuba(variant)
    from decaysim.render.scene import albedo_texture

    alpha, state = 0.3, SkinState()
    colour = [float(v) for v in np.clip(albedo_rgb(state), 0.0, 1.0)]
    bsdfs = {
        "ours": {
            "type": "skin",
            "albedo": albedo_texture(state),
            "alpha": alpha,
            "eta": TISSUE_INDEX,
        },
        "builtin": {
            "type": "principled",
            "base_color": {"type": "rgb", "value": colour},
            "roughness": float(np.sqrt(alpha)),
            "eta": TISSUE_INDEX,
        },
    }
    out = {}
    for label, plane in (("", False), ("plane_", True)):
        shown = {name: _scene(mi, d, resolution, spp, plane=plane) for name, d in bsdfs.items()}
        times = _median_times(
            {n: (lambda sc=sc: mi.render(sc, seed=0)) for n, sc in shown.items()}, repeats
        )
        out.update(
            {
                f"{label}ours_s": times["ours"],
                f"{label}builtin_s": times["builtin"],
                f"{label}ratio": times["ours"] / times["builtin"],
            }
        )
    loaded = {name: mi.load_dict(d) for name, d in bsdfs.items()}
    for call in ("eval", "sample"):
        times = _median_times(
            {n: (lambda b=b, c=call: _direct_call(mi, b, c, samples)) for n, b in loaded.items()},
            repeats,
        )
        out[f"{call}_ours_s"] = times["ours"]
        out[f"{call}_builtin_s"] = times["builtin"]
        out[f"{call}_ratio"] = times["ours"] / times["builtin"]
    return {
        **out,
        "variant": variant,
        "resolution": resolution,
        "spp": spp,
        "direct_samples": samples,
        "repeats": repeats,
    }


def _median_times(jobs: dict, repeats: int) -> dict:
    """Median wall time [s] of each job over ``repeats`` alternating runs after a first run that
    compiles the kernels (Dr.Jit evaluated and synchronised)."""
    import drjit as dr

    times = {name: [] for name in jobs}
    for run in range(repeats + 1):
        for name, job in jobs.items():
            start = time.perf_counter()
            dr.eval(job())
            dr.sync_thread()
            if run:
                times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) for name, t in times.items()}


def _direct_call(mi, bsdf, call: str, n: int):
    """``bsdf.eval`` or ``bsdf.sample`` on ``n`` random interactions (upper hemisphere)."""
    import drjit as dr

    rng = mi.PCG32(size=n)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.warp.square_to_uniform_hemisphere(mi.Point2f(rng.next_float32(), rng.next_float32()))
    si.uv = mi.Point2f(rng.next_float32(), rng.next_float32())
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.n = mi.Normal3f(0, 0, 1)
    ctx = mi.BSDFContext()
    if call == "eval":
        wo = mi.warp.square_to_cosine_hemisphere(mi.Point2f(rng.next_float32(), rng.next_float32()))
        return bsdf.eval(ctx, si, wo)
    sample2 = mi.Point2f(rng.next_float32(), rng.next_float32())
    bs, weight = bsdf.sample(ctx, si, rng.next_float32(), sample2)
    return weight, bs.wo
