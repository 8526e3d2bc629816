"""Region-to-region comparison (``decaysim measure``): statistics against colour-science,
identical regions, two cameras of one skin state, polygon files and bad input."""

import json

import numpy as np
import pytest
from test_compare import write_png, write_rgb_exr

from decaysim.analysis.photo.regions import (
    colour_statistics,
    compare_region_pixels,
    compare_regions,
    read_polygons,
)
from decaysim.cli import main
from decaysim.optics.appearance.skin import spectrum_to_rgb
from decaysim.optics.skin_fit import colour_grid, observed_reflectance
from decaysim.optics.skin_optics import SkinState


def reference_lab(rgb):
    """CIE Lab (D65) of linear sRGB through colour-science's own sRGB pipeline."""
    import colour

    xyz = colour.RGB_to_XYZ(rgb, "sRGB", apply_cctf_decoding=False)
    return colour.XYZ_to_Lab(
        xyz, colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    )


def skin_rgb(**fields):
    wl = colour_grid()
    return spectrum_to_rgb(observed_reflectance(SkinState(**fields), wl), wl)


def test_statistics_agree_with_colour_science_ciede2000():
    import colour

    rng = np.random.default_rng(3)
    a = np.clip(rng.normal([0.4, 0.2, 0.15], 0.02, (500, 3)), 0.01, 1)
    b = np.clip(rng.normal([0.35, 0.22, 0.1], 0.03, (300, 3)), 0.01, 1)
    result = compare_region_pixels(a, b)
    lab_a, lab_b = reference_lab(a).mean(0), reference_lab(b).mean(0)
    np.testing.assert_allclose(result["photo"]["Lab_mean"], lab_a, atol=1e-3)
    np.testing.assert_allclose(result["render"]["Lab_std"], reference_lab(b).std(0), atol=1e-3)
    assert result["dE00_of_means"] == pytest.approx(
        float(colour.delta_E(lab_a, lab_b, method="CIE 2000")), abs=1e-3
    )
    assert result["dE00_of_means"] > 3 and not result["match"]
    assert 0 < result["hellinger"] <= 1


def test_identical_regions_give_zero():
    rng = np.random.default_rng(4)
    pixels = np.clip(rng.normal([0.4, 0.2, 0.15], 0.02, (400, 3)), 0.01, 1)
    result = compare_region_pixels(pixels, pixels[::-1])  # order does not matter
    assert result["dE00_of_means"] == pytest.approx(0.0, abs=1e-9)
    assert result["hellinger"] == pytest.approx(0.0, abs=1e-6)
    assert np.allclose(result["wasserstein_Lab"], 0.0, atol=1e-9)
    assert result["match"]
    assert colour_statistics(pixels)["spread_dE00"] > 0.5  # the noise is seen as spread


def camera_image(shape, centre, radius, rgb, shading, seed):
    """A disc of colour ``rgb`` (+ noise, times a shading gradient) on grey, and its mask."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] + 0.5
    inside = (x - centre[0]) ** 2 + (y - centre[1]) ** 2 < radius**2
    image = np.full((h, w, 3), 0.18)
    gradient = 1 + shading * (x - centre[0]) / radius
    noise = np.random.default_rng(seed).normal(1, 0.01, (h, w, 3))
    image[inside] = (rgb * gradient[..., None] * noise)[inside]
    return image, inside.astype(np.uint8)


def test_two_cameras_of_one_state_match_and_more_blood_differs_as_the_model_says(tmp_path):
    state = {"melanosome_fraction": 0.02, "blood_fraction": 0.04, "oxygen_saturation": 0.5}
    same, more = skin_rgb(**state), skin_rgb(**{**state, "blood_fraction": 0.048})
    photo, photo_mask = camera_image((120, 160), (60, 70), 40, same, 0.02, 1)
    render, render_mask = camera_image((300, 200), (120, 170), 70, same, -0.03, 2)
    pooled, _ = camera_image((300, 200), (120, 170), 70, more, -0.03, 2)
    write_rgb_exr(tmp_path / "photo.exr", photo)
    write_rgb_exr(tmp_path / "render.exr", render)
    write_rgb_exr(tmp_path / "pooled.exr", pooled)
    write_png(tmp_path / "photo_mask.png", photo_mask)
    write_png(tmp_path / "render_mask.png", render_mask)
    common = {
        "photo_regions": tmp_path / "photo_mask.png",
        "render_regions": tmp_path / "render_mask.png",
        "colorchecker": "off",
    }
    report = compare_regions(
        tmp_path / "photo.exr", tmp_path / "render.exr", out_dir=tmp_path / "a", **common
    )
    assert report["regions"]["1"]["dE00_of_means"] < 1 and report["regions"]["1"]["match"]
    other = compare_regions(
        tmp_path / "photo.exr", tmp_path / "pooled.exr", out_dir=tmp_path / "b", **common
    )
    import colour

    truth = colour.delta_E(reference_lab(same), reference_lab(more), method="CIE 2000")
    assert other["regions"]["1"]["dE00_of_means"] == pytest.approx(truth, abs=0.2)
    assert not other["regions"]["1"]["match"]
    assert (tmp_path / "b" / "regions.png").stat().st_size > 1000
    assert json.loads((tmp_path / "b" / "report.json").read_text()) == json.loads(json.dumps(other))


def test_polygon_file_selects_pixel_centres(tmp_path):
    path = tmp_path / "poly.json"
    path.write_text(json.dumps({"2": [[10, 10], [30, 10], [30, 20], [10, 20]]}))
    labels = read_polygons(path, (40, 50))
    assert set(np.unique(labels)) == {0, 2}
    assert (labels == 2).sum() == 20 * 10
    assert labels[10, 10] == 2 and labels[9, 10] == 0 and labels[20, 10] == 0
    path.write_text(json.dumps([[0, 0], [50, 0], [0, 40]]))  # one polygon: label 1
    assert (read_polygons(path, (40, 50)) == 1).sum() == pytest.approx(50 * 40 / 2, rel=0.05)


def test_bad_input_is_a_usage_error_naming_the_file(tmp_path, capsys):
    rgb = np.full((20, 30, 3), 0.3)
    write_rgb_exr(tmp_path / "photo.exr", rgb)
    write_png(tmp_path / "empty.png", np.zeros((20, 30), np.uint8))
    write_png(tmp_path / "small.png", np.ones((10, 30), np.uint8))
    write_png(tmp_path / "mask.png", np.ones((20, 30), np.uint8))
    write_png(tmp_path / "mask2.png", np.full((20, 30), 2, np.uint8))
    (tmp_path / "text.png").write_text("not an image")
    (tmp_path / "bad.json").write_text("{")
    base = ["measure", "--photo", str(tmp_path / "photo.exr"), "--colorchecker", "off"]
    cases = {
        "empty.png: the region file selects no pixel": ["--mask", str(tmp_path / "empty.png")],
        "small.png: mask size 30x10 does not match its image's 30x20": [
            "--mask",
            str(tmp_path / "small.png"),
        ],
        "text.png: unreadable image": ["--mask", str(tmp_path / "text.png")],
        "bad.json: not a polygon file": ["--mask", str(tmp_path / "bad.json")],
        "both region files must hold the same labels": [
            "--mask",
            str(tmp_path / "mask.png"),
            "--render",
            str(tmp_path / "photo.exr"),
            "--render-mask",
            str(tmp_path / "mask2.png"),
        ],
    }
    for message, extra in cases.items():
        assert main([*base, *extra, "--out", str(tmp_path / "out")]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "report.json").exists()
    assert main([*base, "--mask", str(tmp_path / "mask.png"), "--out", str(tmp_path / "ok")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["regions"]["1"]["photo"]["n_pixels"] == 600


def test_renders_of_one_livid_state_from_two_cameras_match_and_more_blood_shows_fully(
    arm_body, tmp_path
):
    """Region mode on renders: the dependent forearm (named region, label pass) of the arm
    rendered by ``FrameRenderer`` (film quality, the ``render`` default) under a uniform white
    environment (light like a chart's: a chart-corrected photograph is a reflectance factor)
    from two cameras, and the same with 20 % more dermal blood.

    State: fully pooled, deoxygenated livor (haemoglobin saturation 1 -> the mapping's
    ``full_blood_fraction`` 0.15, oxygen saturation 0.2): the dependent skin where forensic users
    compare livor, not a state picked for its contrast. 20 % more blood everywhere is the base
    state's blood and ``full_blood_fraction`` both times 1.2 (the mapping is linear in them).

    The same state must compare at < 1 dE00 (the acceptance). The +20 % difference must be what
    the skin model itself gives for the two states (adding-doubling reflectance with the smooth
    surface's specular, :func:`observed_reflectance`) within 15 %: neither the render (coat,
    subsurface profile, occlusion) nor the region statistics compress it. That difference is
    1.1 dE00 here; no state of the model reaches the acceptance's 2 dE00 for +20 % blood (0.8-1.7
    over melanosome 0.01-0.06, blood 0.01-0.25, oxygen 0.2-0.75; 0.75-1.4 on the NIST forearms'
    fitted states): the colour answers the logarithm of the blood, and CIEDE2000 discounts
    chroma differences at skin chroma by about 1.8.
    """
    import copy

    import colour

    from decaysim.analysis.photo.regions import compare_regions
    from decaysim.core.backend import mitsuba
    from decaysim.optics.appearance.skin import BloodMapping, SkinAppearance
    from decaysim.render.labels import face_region, region_mask
    from decaysim.render.scene import Frame, FrameRenderer

    mi = mitsuba()
    white = tmp_path / "white.exr"
    mi.Bitmap(np.ones((8, 16, 3), np.float32)).write(str(white))
    textures = {
        "haemoglobin_saturation": np.ones((16, 16)),
        "oxygen_saturation": np.full((16, 16), 0.2),
    }
    base = SkinAppearance()
    # The table depends on the base state's dermal fields only through mu_a,d, its axis (see
    # optics.appearance.skin), so the +20 % appearance shares it instead of rebuilding it (4 s).
    more = copy.copy(base)
    more.base = SkinState(blood_fraction=0.024)
    more.mapping = BloodMapping(full_blood_fraction=0.18)
    region = face_region(arm_body, "dependent forearm", asset="arm", gravity=(0, 0, -9.81))
    cameras = {"a": ((0.0, -0.3, -1.0), (200, 150)), "b": ((0.5, 0.4, -1.0), (160, 160))}
    for name, (view, size) in cameras.items():
        mask = region_mask(arm_body, region, resolution=size, view=view)
        write_png(tmp_path / f"mask_{name}.png", mask.astype(np.uint8))
        for state, appearance in (("base", base), ("more", more)):
            if (name, state) == ("a", "more"):
                continue
            renderer = FrameRenderer(
                arm_body, appearance, 16, size, 32, view=view, quality="film", envmap=white
            )
            image = renderer.render(Frame(textures=textures), seed=len(name + state))
            write_rgb_exr(tmp_path / f"{name}_{state}.exr", image[..., :3])
    common = {"photo_regions": tmp_path / "mask_a.png", "render_regions": tmp_path / "mask_b.png"}
    same = compare_regions(
        tmp_path / "a_base.exr",
        tmp_path / "b_base.exr",
        out_dir=tmp_path / "same",
        colorchecker="off",
        **common,
    )["regions"]["1"]
    other = compare_regions(
        tmp_path / "a_base.exr",
        tmp_path / "b_more.exr",
        out_dir=tmp_path / "more",
        colorchecker="off",
        **common,
    )["regions"]["1"]
    assert same["photo"]["n_pixels"] > 500 and same["render"]["n_pixels"] > 300
    assert same["dE00_of_means"] < 1 and same["match"]
    livid = {"blood_fraction": 0.15, "oxygen_saturation": 0.2}
    model = colour.delta_E(
        reference_lab(skin_rgb(**livid)),
        reference_lab(skin_rgb(**{**livid, "blood_fraction": 0.18})),
        method="CIE 2000",
    )
    assert other["dE00_of_means"] == pytest.approx(model, rel=0.15)
