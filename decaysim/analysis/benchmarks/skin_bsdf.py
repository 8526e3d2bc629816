"""Render cost of the ``skin`` BSDF against Mitsuba's built-in ``principled`` (issue 4).

One scene (a sphere in a uniform environment plus a point light, path tracer, depth 6) is
rendered with the same film, spp and sampler seed once with the ``skin`` BSDF (albedo from the
default :class:`~decaysim.optics.skin_optics.SkinState`) and once with ``principled`` (same RGB base
colour, roughness and index). Both scenes are first rendered once to exclude kernel compilation;
then each is rendered ``repeats`` times, alternating, and the median wall time is reported.
"""

from __future__ import annotations

import time

import numpy as np

from decaysim.core.backend import mitsuba


def _scene(mi, bsdf: dict, resolution: int, spp: int) -> object:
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
            "sphere": {"type": "sphere", "bsdf": bsdf},
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.3, 0.3, 0.3]}},
            "light": {
                "type": "point",
                "position": [2.0, 3.0, 4.0],
                "intensity": {"type": "rgb", "value": [20.0, 20.0, 20.0]},
            },
        }
    )


def bench_skin_bsdf(
    *, resolution: int = 256, spp: int = 64, repeats: int = 5, variant: str = "llvm_ad_rgb"
) -> dict:
    """Median render time [s] with ``skin`` (``ours_s``) and ``principled`` (``builtin_s``).

    Returns ``ours_s, builtin_s, ratio`` (ours/builtin) and the settings (``variant``,
    ``resolution`` [px], ``spp``, ``repeats``).
    """
    import drjit as dr

    from decaysim.optics.appearance.skin import albedo_rgb
    from decaysim.optics.skin_optics import TISSUE_INDEX, SkinState

    mi = mitsuba(variant)
    from decaysim.render.scene import albedo_texture

    alpha, state = 0.3, SkinState()
    colour = [float(v) for v in np.clip(albedo_rgb(state), 0.0, 1.0)]
    scenes = {
        "ours": _scene(
            mi,
            {"type": "skin", "albedo": albedo_texture(state), "alpha": alpha, "eta": TISSUE_INDEX},
            resolution,
            spp,
        ),
        "builtin": _scene(
            mi,
            {
                "type": "principled",
                "base_color": {"type": "rgb", "value": colour},
                "roughness": float(np.sqrt(alpha)),
                "eta": TISSUE_INDEX,
            },
            resolution,
            spp,
        ),
    }
    times = {name: [] for name in scenes}
    for run in range(repeats + 1):
        for name, scene in scenes.items():
            start = time.perf_counter()
            image = mi.render(scene, seed=run)
            dr.eval(image)
            dr.sync_thread()
            if run:  # run 0 compiles the kernels
                times[name].append(time.perf_counter() - start)
    ours, builtin = (float(np.median(times[n])) for n in ("ours", "builtin"))
    return {
        "ours_s": ours,
        "builtin_s": builtin,
        "ratio": ours / builtin,
        "variant": variant,
        "resolution": resolution,
        "spp": spp,
        "repeats": repeats,
    }
