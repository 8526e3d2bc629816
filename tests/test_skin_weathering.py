"""Weathering channels through the skin material (issue 13, texture inputs): moss and dirt cover
the skin's albedo by their coverage, water darkens it and smooths the coat; the same step with
the channels off is the control."""

import numpy as np
import pytest

from decaysim.optics.appearance.weathering import (
    DEFAULT_COLOURS,
    SKIN_COVER_DENSITY,
    WET_DARKENING,
    WET_ROUGHNESS,
    skin_weathering,
)

SKIN = (0.62, 0.42, 0.33)  # a light skin's albedo, linear sRGB [1]


def _green_share(rgb):
    rgb = np.asarray(rgb, float)
    return rgb[..., 1] / rgb.sum(axis=-1)


def test_moss_covers_the_skin_where_it_lies_and_water_darkens_and_smooths():
    R = 8
    albedo = np.broadcast_to(SKIN, (R, R, 3))
    moss = np.zeros((R, R))
    moss[:, : R // 2] = SKIN_COVER_DENSITY  # half cover where it lies
    water = np.zeros((R, R))
    water[: R // 2] = 0.05  # fully wet (wet_density)
    out = skin_weathering({"water": water, "moss": moss}, albedo, 0.3)
    covered, bare = out["albedo"][R // 2 :, : R // 2], out["albedo"][R // 2 :, R // 2 :]
    # eq. 4.15 with w_base = 1/2: halfway between the skin and the moss colour
    assert np.allclose(covered, 0.5 * np.array(SKIN) + 0.5 * np.array(DEFAULT_COLOURS["moss"]))
    assert np.allclose(bare, SKIN)  # untouched where nothing lies (no water there either)
    assert np.allclose(out["coverage"][:, : R // 2], 0.5)
    wet_bare = out["albedo"][: R // 2, R // 2 :]
    assert np.allclose(wet_bare, WET_DARKENING * np.array(SKIN))
    assert np.allclose(out["roughness"][: R // 2], WET_ROUGHNESS)
    assert np.allclose(out["roughness"][R // 2 :], 0.3)
    with pytest.raises(ValueError, match="resample"):
        skin_weathering({"moss": np.zeros((4, 4))}, albedo, 0.3)


def _lightness(rgb):
    """CIE L* of linear sRGB (D65) [0, 100]."""
    y = np.asarray(rgb, float) @ np.array([0.2126, 0.7152, 0.0722])
    return np.where(y > 216 / 24389, 116 * np.cbrt(y) - 16, 24389 / 27 * y)


def test_a_body_step_renders_its_moss_green_and_its_water_dark(arm_body):
    from decaysim.core.backend import mitsuba
    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.render.scene import Frame, FrameRenderer

    mitsuba("llvm_ad_rgb")
    R = 16
    appearance = SkinAppearance(wavelengths=np.arange(380.0, 781.0, 20.0))  # a coarse, cheap table
    renderer = FrameRenderer(arm_body, appearance, R, (48, 36), 8, "overcast")
    textures = {"haemoglobin_saturation": np.full((R, R), 0.45)}
    zero = np.zeros((32, 32))  # the run's atlas at another resolution than the textures
    control = renderer.render(Frame(textures, weathering={"water": zero, "moss": zero}), seed=1)
    skin = control[..., -1] > 0.99
    assert skin.sum() > 100
    moss = np.full((32, 32), 3 * SKIN_COVER_DENSITY)  # coverage 3/4
    mossy = renderer.render(Frame(textures, weathering={"moss": moss}), seed=1)
    wet = renderer.render(Frame(textures, weathering={"water": np.full((32, 32), 0.05)}), seed=1)
    plain = renderer.render(Frame(textures), seed=1)
    assert np.array_equal(plain, control)  # empty channels change nothing
    g_control = _green_share(control[skin, :3].mean(axis=0))
    g_moss = _green_share(mossy[skin, :3].mean(axis=0))
    assert g_moss > g_control + 0.1
    l_control = _lightness(control[skin, :3].mean(axis=0))
    l_wet = _lightness(wet[skin, :3].mean(axis=0))
    assert l_wet < l_control - 5.0
