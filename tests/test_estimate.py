"""Chromophores from photographs (``decaysim estimate``): round trips from known chromophores
through the skin model, with and without a ColorChecker in the frame, maps, and failures."""

import json

import numpy as np
import pytest
from test_compare import paint_scene, photograph, write_png, write_rgb_exr

from decaysim.analysis.photo.estimate import chromophore_maps, estimate_regions
from decaysim.cli import main
from decaysim.io.files import read_exr
from decaysim.optics.appearance.skin import spectrum_to_rgb
from decaysim.optics.colour import delta_e00, linear_srgb_to_lab
from decaysim.optics.skin_fit import colour_grid, fit_colour, observed_reflectance
from decaysim.optics.skin_optics import SkinState

TRUE = {"melanosome_fraction": 0.06, "blood_fraction": 0.05, "oxygen_saturation": 0.45}
THREE = tuple(TRUE)


def skin_rgb(**fields):
    wl = colour_grid()
    return spectrum_to_rgb(observed_reflectance(SkinState(**fields), wl), wl)


def test_region_fit_recovers_the_state_within_its_interval():
    rgb = skin_rgb(**TRUE)
    noisy = rgb * np.random.default_rng(2).normal(1, 0.005, 3)
    result = fit_colour(noisy, sigma_rgb=0.005 * rgb)
    assert result["converged"]
    for name, value in TRUE.items():
        assert result["estimate"][name] == pytest.approx(value, rel=0.1), name
        low, high = result["interval_95"][name]
        assert low <= value <= high, name
        assert result["sd"][name] > 0
    # the fitted spectrum is the model's spectrum of the true state within its band
    truth = observed_reflectance(SkinState(**TRUE), colour_grid())
    error = np.abs(np.array(result["reflectance"]) - truth)
    assert np.all(error <= 3 * np.array(result["reflectance_sd"]) + 1e-3)


@pytest.fixture(scope="module")
def chart_photo(tmp_path_factory):
    """The painted ColorChecker scene of test_compare with a skin patch of state TRUE, seen
    through the camera's colour cast, noise and 8-bit sRGB; and the patch's mask."""
    folder = tmp_path_factory.mktemp("estimate")
    scene, _ = paint_scene()
    mask = np.zeros(scene.shape[:2], np.uint8)
    mask[20:100, 20:100] = 1
    scene[mask == 1] = skin_rgb(**TRUE)
    write_png(folder / "photo.png", photograph(scene))
    write_png(folder / "mask.png", mask)
    return folder


def test_chart_corrected_photo_round_trip(chart_photo):
    report = estimate_regions(
        chart_photo / "photo.png", chart_photo / "mask.png", out_dir=chart_photo / "region"
    )
    region = report["regions"]["1"]
    assert report["colorchecker"]["charts_found"] == 1
    assert region["converged"]
    for name, value in TRUE.items():
        assert region["estimate"][name] == pytest.approx(value, rel=0.1), name
    truth = linear_srgb_to_lab(skin_rgb(**TRUE))
    assert delta_e00(linear_srgb_to_lab(np.array(region["model_rgb"])), truth) < 1
    assert (chart_photo / "region" / "estimate.png").stat().st_size > 1000
    on_disk = json.loads((chart_photo / "region" / "report.json").read_text())
    assert on_disk["regions"]["1"]["estimate"] == region["estimate"]


def test_maps_recover_two_states_and_write_layers(tmp_path):
    other = {"melanosome_fraction": 0.12, "blood_fraction": 0.1, "oxygen_saturation": 0.7}
    image = np.full((24, 32, 3), 0.2)
    image[:, :16] = skin_rgb(**TRUE)
    image[:, 16:] = skin_rgb(**other)
    image *= np.random.default_rng(9).normal(1, 0.003, image.shape)
    mask = np.ones((24, 32), np.uint8)
    mask[:4] = 0
    write_rgb_exr(tmp_path / "photo.exr", image)
    write_png(tmp_path / "mask.png", mask)
    report = chromophore_maps(
        tmp_path / "photo.exr",
        tmp_path / "mask.png",
        colorchecker="off",
        free=THREE,
        binning=2,
        out_dir=tmp_path / "maps",
    )
    assert report["size"] == [12, 16] and report["n_pixels"] == 10 * 16
    assert report["converged_fraction"] == 1.0
    layers = read_exr(report["files"]["chromophores.exr"])
    assert {"bilirubin", "blood_fraction.sd", "dE00", "converged"} <= set(layers)
    assert np.all(np.isnan(layers["blood_fraction"][:2]))  # outside the mask
    for name in THREE:
        for columns, state in ((slice(0, 8), TRUE), (slice(8, 16), other)):
            median = np.median(layers[name][2:, columns])
            assert median == pytest.approx(state[name], rel=0.1), (name, state)
    assert (tmp_path / "maps" / "chromophores.png").stat().st_size > 1000


def test_failures_say_so_in_the_json_and_the_exit_code(tmp_path, chart_photo, capsys):
    image = np.full((20, 20, 3), [0.05, 0.4, 0.05])  # green: no skin state has this colour
    write_rgb_exr(tmp_path / "green.exr", image)
    base = ["estimate", "--photo", str(tmp_path / "green.exr")]
    assert main([*base, "--colorchecker", "off", "--out", str(tmp_path / "g")]) == 1
    printed = json.loads(capsys.readouterr().out)
    assert printed["1"]["converged"] is False and printed["1"]["estimate"] is None
    assert "no skin state reproduces the colour" in printed["1"]["message"]
    maps = [*base, "--colorchecker", "off", "--maps", "--out", str(tmp_path / "m")]
    assert main(maps) == 1
    printed = json.loads(capsys.readouterr().out)
    assert printed["converged_fraction"] == 0 and printed["summary"]["blood_fraction"] is None
    # a photograph without a chart when the correction is required (the default)
    assert main([*base, "--out", str(tmp_path / "r")]) == 2
    assert "green.exr: no ColorChecker found" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    empty = tmp_path / "empty.png"
    write_png(empty, np.zeros((720, 960), np.uint8))
    photo = ["estimate", "--photo", str(chart_photo / "photo.png"), "--mask", str(empty)]
    assert main([*photo, "--out", str(tmp_path / "e")]) == 2
    assert "empty.png: the region file selects no pixel" in capsys.readouterr().err
    bad = [*base, "--colorchecker", "off", "--free", "melanin", "--out", str(tmp_path / "b")]
    assert main(bad) == 2
    assert "free chromophores ['melanin'] not among" in capsys.readouterr().err


def test_mitsuba_render_of_a_known_state_round_trip():
    """A plate with the ``skin`` BSDF of state TRUE rendered in ``llvm_ad_spectral`` under a
    uniform D65 environment (a white Lambertian plate renders as 1, so the render is a reflectance
    factor); a second plate with a black base measures the rough coat's specular part."""
    from decaysim.analysis.colorchecker import render_plates
    from decaysim.core.backend import mitsuba
    from decaysim.render.scene import albedo_texture

    mi = mitsuba()
    previous = mi.variant()
    mitsuba("llvm_ad_spectral")
    try:
        skin = {"type": "skin", "albedo": albedo_texture(SkinState(**TRUE))}
        black = {"type": "skin", "albedo": {"type": "uniform", "value": 0.0}}
        rgb, coat = render_plates([skin, black], spp=256)
    finally:
        mitsuba(previous)
    assert np.ptp(coat) < 0.02 * coat.mean()  # a neutral coat (spectral sampling noise aside)
    result = fit_colour(rgb, sigma_rgb=0.005 * rgb, specular=float(coat.mean()))
    assert result["converged"]
    for name, value in TRUE.items():
        assert result["estimate"][name] == pytest.approx(value, rel=0.1), name
    truth = linear_srgb_to_lab(rgb)
    assert delta_e00(linear_srgb_to_lab(np.array(result["model_rgb"])), truth) < 1
