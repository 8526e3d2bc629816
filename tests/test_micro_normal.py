"""Procedural micro-normal of the skin (issue 13, texture inputs): its statistics against the
set strength and scale, strength 0 against the plain render, and the spread of a coat highlight
on a flat patch against the smooth normal as the control."""

import numpy as np
import pytest

from decaysim.core.backend import mitsuba
from decaysim.optics.appearance.micro_normal import MicroNormal, perturb, slopes


def _frames(count, rng):
    """Random orthonormal frames (n, s, t), (count, 3) each."""
    n = rng.normal(size=(count, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    s = np.cross(n, rng.normal(size=3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    return n, s, np.cross(n, s)


@pytest.mark.parametrize("strength", [0.05, 0.15, 0.4])
def test_micro_normals_are_unit_with_the_set_mean_tilt(strength):
    rng = np.random.default_rng(3)
    micro = MicroNormal(scale=0.4, strength=strength, seed=5)
    u, v = rng.uniform(0.0, 500.0, (2, 100_000))  # [mm]
    n, s, t = _frames(len(u), rng)
    g_u, g_v = slopes(micro, u, v)
    normals = perturb(n, s, t, g_u, g_v)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    tilt = np.arccos(np.clip(np.sum(normals * n, axis=1), -1.0, 1.0))
    assert abs(tilt.mean() - strength) < 0.05 * strength
    # isotropic: both tangent components carry the same slope variance
    assert abs(g_u.std() / g_v.std() - 1.0) < 0.05


def _correlation_length(micro, rng, lines=64, length=4096, step=0.01):
    """Lag [mm] at which the autocorrelation of g_u along u first drops below 1/2."""
    u = np.arange(length) * step
    v = rng.uniform(0, 1000.0, lines)
    g = slopes(micro, u[None, :] + rng.uniform(0, 1000.0, (lines, 1)), v[:, None] + 0 * u)[0]
    g = g - g.mean(axis=1, keepdims=True)
    spectrum = np.fft.rfft(g, n=2 * length, axis=1)
    acf = np.fft.irfft(np.abs(spectrum) ** 2, axis=1)[:, :length].mean(axis=0)
    acf /= acf[0]
    return step * np.argmax(acf < 0.5)


def test_feature_scale_follows_the_mm_parameter():
    rng = np.random.default_rng(0)
    fine = _correlation_length(MicroNormal(scale=0.3, strength=0.15), rng)
    coarse = _correlation_length(MicroNormal(scale=0.9, strength=0.15), rng)
    assert fine > 0.02  # resolved by the 0.01 mm step
    assert coarse / fine == pytest.approx(3.0, rel=0.1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"scale": 0.01}, "scale"),
        ({"scale": 20.0}, "scale"),
        ({"strength": -0.1}, "strength"),
        ({"strength": 1.0}, "strength"),
        ({"strength": "x"}, "strength"),
    ],
)
def test_micro_normal_parameters_are_range_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MicroNormal(**kwargs)


def _patch_scene(mi, film, micro, sky=False):
    """A flat 6 m skin patch with a black base (the coat alone), seen at 45 deg; a small
    rectangular key light in the mirror direction (or a uniform sky)."""
    import decaysim.mitsuba_plugins.skin_bsdf  # noqa: F401
    import decaysim.mitsuba_plugins.subsurface  # noqa: F401

    T = mi.ScalarTransform4f
    black = {"type": "rgb", "value": 0.0}
    if film:
        integrator = {"type": "skin_subsurface", "albedo": black, "max_depth": 4, **micro}
        bsdf = {"type": "skin", "diffuse": False}
    else:
        integrator = {"type": "path", "max_depth": 4}
        bsdf = {"type": "skin", "albedo": black, **micro}
    light = (
        {"type": "constant"}
        if sky
        else {
            "type": "rectangle",
            "to_world": T().look_at(origin=[0, 1, 1], target=[0, 0, 0], up=[0, 0, 1]).scale(0.08),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 50.0}},
        }
    )
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": integrator,
            "sensor": {
                "type": "perspective",
                "fov": 60,
                "to_world": T().look_at(origin=[0, -1, 1], target=[0, 0, 0], up=[0, 0, 1]),
                "film": {"type": "hdrfilm", "width": 64, "height": 48, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": 16},
            },
            "skin": {"type": "rectangle", "to_world": T().scale(3.0), "bsdf": bsdf},
            "light": light,
        }
    )


@pytest.mark.parametrize("film", [False, True], ids=["preview", "film"])
def test_micro_normal_spreads_the_highlight_and_strength_zero_is_the_plain_render(film):
    mi = mitsuba("llvm_ad_rgb")
    uv = 1.0 / 6.0  # the rectangle's UV square spans 6 m

    def render(micro, sky=False, seed=0):
        image = np.asarray(mi.render(_patch_scene(mi, film, micro, sky), seed=seed))
        return image[..., :3].mean(axis=-1)

    plain = render({})
    off = render({"micro_strength": 0.0, "uv_scale": uv})
    assert np.array_equal(plain, off)
    on = {"micro_strength": 0.15, "micro_scale": 0.4, "uv_scale": uv}
    bumpy = render(on)
    peak_plain, peak_bumpy = plain.max() / plain.mean(), bumpy.max() / bumpy.mean()
    # the smooth coat's mirror image of the light is a compact patch; the tilted normals spread it
    assert peak_bumpy < 0.9 * peak_plain
    assert (bumpy > 0.5 * bumpy.max()).sum() > 1.15 * (plain > 0.5 * plain.max()).sum()
    if film:
        return  # the same coat as in preview, where the energy is checked
    # and conserve the coat's reflection of a uniform sky (lower half: the patch)
    sky_plain, sky_bumpy = render({}, sky=True)[24:], render(on, sky=True)[24:]
    assert sky_bumpy.mean() == pytest.approx(sky_plain.mean(), rel=0.05)


def _pixel_means(micro, pitch, pixels=32, sub=6):
    """g_u averaged over each pixel of a square grid of ``pitch`` [mm] (sub x sub samples)."""
    i = np.arange(pixels)[:, None, None, None]
    j = np.arange(pixels)[None, :, None, None]
    a = ((np.arange(sub) + 0.5) / sub)[None, None, :, None]
    b = ((np.arange(sub) + 0.5) / sub)[None, None, None, :]
    return slopes(micro, (i + a) * pitch + 3.1, (j + b) * pitch + 7.7)[0].mean(axis=(2, 3))


def test_footprint_filter_removes_the_aliased_relief_into_the_coat_roughness():
    """At the demo's pixel width (0.8 mm on the arm) the unfiltered 0.2-0.4 mm relief still
    varies from pixel to pixel after averaging each pixel (the crosshatch the frames showed);
    filtered by that footprint nothing of it is left in the normal and all its slope variance
    is in the coat's roughness. At 0.02 mm per pixel the detail stays. The variance the filter
    reports as removed matches the sampled field's loss."""
    import dataclasses

    from decaysim.optics.appearance.micro_normal import slope_sigma

    micro = MicroNormal(scale=0.4, strength=0.15)
    sigma2 = slope_sigma(0.15) ** 2
    assert micro.removed_variance() == 0.0 and micro.coat_alpha(0.3) == 0.3
    aliased = _pixel_means(micro, 0.8).std()
    assert aliased > 0.05 * np.sqrt(sigma2)
    demo = dataclasses.replace(micro, footprint=0.8)
    assert not demo.visible and len(demo.terms()[0]) == 0
    assert demo.removed_variance() == pytest.approx(sigma2, rel=1e-6)
    assert demo.coat_alpha(0.3) == pytest.approx(np.sqrt(0.09 + 2 * sigma2), rel=1e-6)
    assert demo.coat_alpha(0.3) > 0.3 + 0.04
    rng = np.random.default_rng(4)
    u, v = rng.uniform(0.0, 500.0, (2, 50_000))
    for footprint in (0.02, 0.15):
        filtered = dataclasses.replace(micro, footprint=footprint)
        g_u, g_v = slopes(filtered, u, v)
        kept = 0.5 * (g_u.var() + g_v.var())
        assert kept + filtered.removed_variance() == pytest.approx(sigma2, rel=0.05)
    close = dataclasses.replace(micro, footprint=0.02)
    assert close.visible and close.removed_variance() < 0.1 * sigma2
    with pytest.raises(ValueError, match="footprint"):
        MicroNormal(footprint=-1.0)


def test_renderer_filters_the_micro_normal_by_its_pixel_width():
    """pixel_footprint is the pixel width at the body's distance: 2 d tan(fov/2) / width."""
    from decaysim.render.camera import framing_camera
    from decaysim.render.scene import pixel_footprint

    mitsuba("llvm_ad_rgb")
    lo, hi = np.array([-0.3, -0.05, -0.05]), np.array([0.3, 0.05, 0.05])
    sensor = framing_camera(lo, hi, resolution=(640, 240), spp=1)
    origin = np.array(sensor["to_world"].matrix)[:3, 3]  # float32
    distance = np.linalg.norm(origin)  # to the box centre, the only point given
    expected = 1000.0 * distance * 2.0 * np.tan(np.radians(30.0) / 2.0) / 640
    assert pixel_footprint(sensor, np.zeros((1, 3))) == pytest.approx(expected, rel=1e-6)
    half = framing_camera(lo, hi, resolution=(1280, 480), spp=1)
    assert pixel_footprint(half, np.zeros((1, 3))) == pytest.approx(expected / 2, rel=1e-6)
