"""Render cost and convergence of the skin: preview BSDF against the film path (issue 13).

One scene (the body under the studio lights, the default framing, a livor state that pools
blood toward -z, :class:`~decaysim.render.scene.FrameRenderer`) is rendered with the preview
BSDF and with the film path (``skin_subsurface``) at the same resolution and spp, seconds per
frame (``mi.render`` alone: the textures are set once) as medians of ``repeats`` alternating
renders after a compiling one. The film path's error is the relMSE
``mean((x - ref)^2 / (ref^2 + 1e-2))`` over the beauty (RGB) of the pixels that see the skin
(the whole frame, mostly background that converges at once, is reported beside it as
``*_whole_frame``) against a reference film frame at ``reference_spp``, rendered once and
cached (keyed by body, settings and code version) under ``$XDG_CACHE_HOME/decaysim``
(default ``~/.cache/decaysim``). Measured: at equal spp, at equal
time (the spp the preview's time buys) and, rendering doubling spp until it holds, the time to
relMSE <= 0.01 with and without Open Image Denoise (render plus denoise). Monte Carlo error
falls as 1/spp, so where the doubling stops at ``max_spp`` without reaching 0.01 the time is
extrapolated from the last measurement and marked so (``*_extrapolated``). The 1920x1080 frame
is rendered and denoised at the spp the denoised 0.01 needed (``film_1080p_spp``; the same
samples per pixel give the same per-pixel noise) and timed. With the optional extra ``cycles``
(``bpy``) the same run renders the same mesh, camera, lights, resolution, spp and thread count
with Cycles on the CPU, diffuse and with its random-walk skin subsurface
(:mod:`decaysim.analysis.benchmarks.cycles`): ``cycles_diffuse_s_per_frame``,
``cycles_sss_s_per_frame``, their ratio ``cycles_sss_over_diffuse`` and
``film_cost_ratio_within_cycles`` (``film_cost_ratio <= cycles_sss_over_diffuse``); without
``bpy`` those keys are null and ``cycles_skipped`` names the extra.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from decaysim.core.backend import mitsuba

TARGET_RELMSE = 0.01
RELMSE_EPSILON = 1e-2  # the usual offset that keeps dark pixels from dominating


def relmse(image: np.ndarray, reference: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Relative mean squared error [1] of an RGB image against a reference (same shape), over
    the pixels of ``mask`` (default: all)."""
    image, reference = np.asarray(image, float)[..., :3], np.asarray(reference, float)[..., :3]
    error = (image - reference) ** 2 / (reference**2 + RELMSE_EPSILON)
    return float(error.mean() if mask is None else error[mask].mean())


def _textures(body, size: int) -> dict:
    """Livor state: blood pooled toward the body's lowest side (-z), pale elsewhere."""
    z = body.skin.vertices[:, 2]
    height = (z - z.min()) / max(np.ptp(z), 1e-12)
    saturation = 0.45 + 0.5 * np.clip(1.0 - 3.0 * height, 0.0, 1.0)
    operator = body.texture_operator(size)
    return {
        "haemoglobin_saturation": np.clip(operator.apply(saturation), 0.0, 1.0),
        "oxygen_saturation": np.full((size, size), 0.5),
    }


def _cache_path(body, settings: dict) -> Path:
    import decaysim.mitsuba_plugins.skin_bsdf as bsdf
    import decaysim.mitsuba_plugins.subsurface as subsurface
    import decaysim.optics.appearance.medium as medium
    import decaysim.optics.appearance.skin as skin
    from decaysim import __version__

    code = b"".join(Path(m.__file__).read_bytes() for m in (subsurface, bsdf, medium, skin))
    key = hashlib.sha256(
        json.dumps({"settings": settings, "version": __version__}, sort_keys=True).encode()
        + np.ascontiguousarray(body.skin.vertices).tobytes()
        + code  # the reference is the film path's own: a changed integrator renders it anew
    ).hexdigest()[:16]
    root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "decaysim"
    return root / f"bench-render-reference-{key}.npy"


def bench_render(
    body,
    *,
    resolution=(640, 360),
    spp: int = 16,
    reference_spp: int = 1024,
    max_spp: int = 128,
    texture_size: int = 256,
    repeats: int = 3,
) -> dict:
    """Seconds per frame, cost ratio and relMSE of preview and film (module docstring)."""
    import drjit as dr

    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.render.denoise import denoise
    from decaysim.render.scene import Frame, FrameRenderer

    mi = mitsuba("llvm_ad_rgb")
    frame = Frame(_textures(body, texture_size))
    appearance = SkinAppearance()
    renderers = {}
    for quality in ("preview", "film"):  # textures set once, kernels compiled
        renderer = FrameRenderer(body, appearance, texture_size, resolution, spp, quality=quality)
        renderer.render(frame, seed=0)
        renderers[quality] = renderer

    def timed(quality: str, n: int, seed: int = 1):
        """(frame channels of FrameRenderer.render, seconds of mi.render alone)."""
        start = time.perf_counter()
        image = mi.render(renderers[quality].scene, seed=seed, spp=n)
        dr.eval(image)
        dr.sync_thread()
        seconds = time.perf_counter() - start
        return renderers[quality]._frame_channels(np.asarray(image)), seconds

    times = {"preview": [], "film": []}
    for k in range(repeats):  # alternating, so that load from elsewhere hits both alike
        for quality in times:
            image, seconds = timed(quality, spp, seed=1 + k)
            times[quality].append(seconds)
    film_image = image
    preview_s, film_s = (float(np.median(times[q])) for q in ("preview", "film"))
    settings = {"resolution": list(resolution), "spp": reference_spp, "texture": texture_size}
    cache = _cache_path(body, settings)
    if cache.exists():
        reference = np.load(cache)
    else:
        reference = timed("film", reference_spp, seed=12345)[0]
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.save(cache, reference)
    skin = reference[..., -1] > 0  # alpha: pixels that see the skin
    equal_spp = relmse(film_image, reference, skin)
    equal_time_spp = max(1, int(round(spp * preview_s / film_s)))
    equal_time = relmse(timed("film", equal_time_spp)[0], reference, skin)

    def converge(denoised: bool):
        n = 1
        while True:
            timed("film", n, seed=99)  # compile for this spp
            image, seconds = timed("film", n, seed=100 + n)
            if denoised:
                start = time.perf_counter()
                image = denoise(image)
                seconds += time.perf_counter() - start
            error = relmse(image, reference, skin)
            if error <= TARGET_RELMSE:
                return seconds, n, error, False
            if 2 * n > max_spp:  # Monte Carlo: error ~ 1/spp
                return seconds * error / TARGET_RELMSE, n, error, True
            n *= 2

    plain_s, plain_spp, plain_err, plain_extra = converge(False)
    dn_s, dn_spp, dn_err, dn_extra = converge(True)
    hd = FrameRenderer(body, appearance, texture_size, (1920, 1080), dn_spp, quality="film")
    hd.render(frame, seed=0)  # textures set, kernels compiled
    start = time.perf_counter()
    denoise(hd._frame_channels(np.asarray(mi.render(hd.scene, seed=1, spp=dn_spp))))
    hd_s = time.perf_counter() - start
    from decaysim.analysis.benchmarks.cycles import bench_cycles

    cycles = bench_cycles(
        renderers["film"],
        frame.textures,
        spp=spp,
        threads=dr.thread_count(),
        repeats=repeats,
        film_cost_ratio=film_s / preview_s,
        skin_mask=skin,
    )
    return {
        "resolution": list(resolution),
        "spp": spp,
        "reference_spp": reference_spp,
        "skin_pixel_fraction": float(skin.mean()),
        "film_relmse_equal_spp_whole_frame": relmse(film_image, reference),
        "preview_s_per_frame": preview_s,
        "film_s_per_frame": film_s,
        "film_cost_ratio": film_s / preview_s,
        "film_relmse_equal_spp": equal_spp,
        "film_equal_time_spp": equal_time_spp,
        "film_relmse_equal_time": equal_time,
        "film_time_to_relmse_0_01_s": plain_s,
        "film_time_to_relmse_0_01_spp": plain_spp,
        "film_time_to_relmse_0_01_extrapolated": plain_extra,
        "film_relmse_at_that_spp": plain_err,
        "film_time_to_relmse_0_01_denoised_s": dn_s,
        "film_time_to_relmse_0_01_denoised_spp": dn_spp,
        "film_time_to_relmse_0_01_denoised_extrapolated": dn_extra,
        "film_relmse_denoised_at_that_spp": dn_err,
        "film_1080p_frame_s": hd_s,
        "film_1080p_spp": dn_spp,
        "threads": dr.thread_count(),
        **cycles,
        "reference_cache": str(cache),
    }
