"""``decaysim.compare``: ColorChecker correction of a synthetic photograph, match / mismatch,
errors.

The synthetic photograph is a painted ColorChecker Classic (colour-science reference values in
linear sRGB, D65) on a grey background, rotated by a few degrees, seen through a known camera
matrix (a warm colour cast with cross-talk), with vignetting, shot + read noise and 8-bit sRGB
quantisation. The cast-free painting, without vignetting or noise, is the "render".
"""

import json

import numpy as np
import pytest

from decaysim.analysis.compare import (
    HELD_OUT,
    compare_images,
    read_linear_rgb,
    reference_colorchecker,
)
from decaysim.io.files import write_exr

HEIGHT, WIDTH = 720, 960
CHART_CENTRE = (480.0, 360.0)  # x, y [px]
PATCH, GAP = 100.0, 20.0  # patch side and black gap [px]
ANGLE = np.radians(4.0)
BACKGROUND, FRAME = 0.20, 0.05  # [linear sRGB] grey background and black chart frame
CAST = np.array(
    [
        [0.86, 0.11, 0.03],  # camera RGB = CAST @ scene [linear sRGB]
        [0.04, 0.72, 0.07],
        [0.02, 0.09, 0.56],
    ]
)
VIGNETTING = 0.04  # relative loss in the image corners


def chart_corners() -> np.ndarray:
    """The chart's (4, 2) outer corners [px], clockwise from the top left."""
    half = np.array([6 * PATCH + 7 * GAP, 4 * PATCH + 5 * GAP]) / 2
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    c, s = np.cos(ANGLE), np.sin(ANGLE)
    return local @ np.array([[c, s], [-s, c]]) + CHART_CENTRE


def paint_scene() -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) scene [linear sRGB] and (H, W) labels (1 background, 2 frame, 3 + patch index)."""
    _, reference = reference_colorchecker()
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH] + 0.5
    c, s = np.cos(ANGLE), np.sin(ANGLE)
    u = c * (x - CHART_CENTRE[0]) + s * (y - CHART_CENTRE[1]) + (6 * PATCH + 7 * GAP) / 2
    v = -s * (x - CHART_CENTRE[0]) + c * (y - CHART_CENTRE[1]) + (4 * PATCH + 5 * GAP) / 2
    labels = np.ones((HEIGHT, WIDTH), np.int64)
    on_chart = (u >= 0) & (u < 6 * PATCH + 7 * GAP) & (v >= 0) & (v < 4 * PATCH + 5 * GAP)
    labels[on_chart] = 2
    column, row = np.floor((u - GAP) / (PATCH + GAP)), np.floor((v - GAP) / (PATCH + GAP))
    on_patch = (
        on_chart
        & ((u - GAP) % (PATCH + GAP) < PATCH)
        & ((v - GAP) % (PATCH + GAP) < PATCH)
        & (column >= 0)
        & (column < 6)
        & (row >= 0)
        & (row < 4)
    )
    labels[on_patch] = 3 + (row * 6 + column)[on_patch].astype(np.int64)
    scene = np.empty((HEIGHT, WIDTH, 3))
    scene[labels == 1], scene[labels == 2] = BACKGROUND, FRAME
    scene[on_patch] = reference[labels[on_patch] - 3]
    return scene, labels


def photograph(scene: np.ndarray, seed: int = 8) -> np.ndarray:
    """8-bit sRGB code values of the scene seen through CAST, vignetting and noise."""
    import colour

    y, x = np.mgrid[0:HEIGHT, 0:WIDTH] + 0.5
    r2 = ((x - WIDTH / 2) ** 2 + (y - HEIGHT / 2) ** 2) / ((WIDTH / 2) ** 2 + (HEIGHT / 2) ** 2)
    camera = scene @ CAST.T * (1 - VIGNETTING * r2)[..., None]
    rng = np.random.default_rng(seed)
    camera += rng.normal(size=camera.shape) * np.sqrt((0.005 * camera) ** 2 + 0.0005**2)
    assert camera.max() < 1, "the synthetic photograph must not clip"
    return np.rint(colour.models.eotf_inverse_sRGB(np.clip(camera, 0, 1)) * 255).astype(np.uint8)


def write_png(path, pixels: np.ndarray) -> None:
    import OpenImageIO as oiio

    pixels = pixels if pixels.ndim == 3 else pixels[..., None]
    output = oiio.ImageOutput.create(str(path))
    output.open(
        str(path),
        oiio.ImageSpec(
            pixels.shape[1],
            pixels.shape[0],
            pixels.shape[2],
            "uint16" if pixels.dtype == np.uint16 else "uint8",
        ),
    )
    output.write_image(pixels)
    output.close()


def write_rgb_exr(path, rgb: np.ndarray) -> None:
    write_exr(path, {c: rgb[..., i] for i, c in enumerate("RGB")})


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """Paths of the photograph (PNG), the cast-free render (EXR), the label mask (PNG: 1 background,
    2 chart frame, 3 patches) and the scene [linear sRGB]."""
    folder = tmp_path_factory.mktemp("compare")
    scene, labels = paint_scene()
    paths = {
        "photo": folder / "photo.png",
        "render": folder / "render.exr",
        "mask": folder / "mask.png",
        "folder": folder,
    }
    write_png(paths["photo"], photograph(scene))
    write_rgb_exr(paths["render"], scene)
    write_png(paths["mask"], np.minimum(labels, 3).astype(np.uint8))  # background, frame, patches
    paths["scene"] = scene
    return paths


@pytest.fixture(scope="module")
def matched(synthetic):
    return compare_images(
        synthetic["photo"],
        synthetic["render"],
        mask_path=synthetic["mask"],
        out_dir=synthetic["folder"] / "match",
    )


def test_colorchecker_is_found_and_corrects_the_cast_on_held_out_patches(matched):
    checker = matched["colorchecker"]
    assert checker is not None and checker["charts_found"] == 1
    found = np.array(checker["quadrilateral_px"])
    nearest = np.linalg.norm(found[:, None] - chart_corners()[None], axis=2).min(axis=0)
    assert nearest.max() < 10, nearest  # [px], the chart is 740 px wide
    names, _ = reference_colorchecker()
    assert checker["held_out_patches"] == names[HELD_OUT]
    assert checker["held_out_dE00_uncorrected_mean"] > 5  # the cast is real
    for method, scores in checker["methods"].items():
        assert scores["held_out_dE00_mean"] <= 1, method
        assert scores["held_out_dE00_max"] <= 1.5, method


def test_cast_free_render_is_a_match(matched):
    assert matched["notes"] == []
    assert matched["overall"]["match"] and matched["overall"]["dE00_mean"] <= 1
    assert set(matched["regions"]) == {"1", "2", "3"}
    for region in matched["regions"].values():
        assert region["dE00_mean"] <= 1
        assert np.allclose(region["photo_Lab_mean"], region["render_Lab_mean"], atol=0.5)
        assert np.allclose(region["photo_xy"], region["render_xy"], atol=0.002)
    assert matched["overall"]["n_pixels"] == HEIGHT * WIDTH


@pytest.mark.parametrize(
    "name, shift, changed",
    [
        ("darkened", np.diag([0.8, 0.8, 0.8]), ("1", "3")),  # the dark frame: dE00 2.5
        # a hue rotation that keeps neutrals: only the patches (region 3) change
        ("hue-shifted", np.array([[0.9, 0.1, 0.0], [0.0, 0.9, 0.1], [0.1, 0.0, 0.9]]), ("3",)),
    ],
)
def test_shifted_render_is_a_mismatch(synthetic, name, shift, changed):
    render = synthetic["folder"] / f"render_{name}.exr"
    write_rgb_exr(render, synthetic["scene"] @ shift.T)
    report = compare_images(
        synthetic["photo"], render, mask_path=synthetic["mask"], out_dir=synthetic["folder"] / name
    )
    assert report["colorchecker"]["methods"]["Finlayson 2015"]["held_out_dE00_mean"] <= 1
    assert not report["overall"]["match"] and report["overall"]["dE00_mean"] > 1.5
    for label in changed:
        assert not report["regions"][label]["match"] and report["regions"][label]["dE00_mean"] > 3


def test_uncorrected_photograph_is_a_mismatch(synthetic):
    report = compare_images(
        synthetic["photo"],
        synthetic["render"],
        colorchecker="off",
        out_dir=synthetic["folder"] / "off",
    )
    assert report["colorchecker"] is None
    assert not report["overall"]["match"] and report["overall"]["dE00_mean"] > 3
    assert set(report["regions"]) == {"1"}


def test_outputs_and_report_keys(matched, synthetic):
    assert set(matched) == {
        "photo",
        "render",
        "mask",
        "size",
        "notes",
        "colorchecker",
        "overall",
        "match_threshold_dE00",
        "regions",
        "files",
    }
    assert set(matched["overall"]) == {"n_pixels", "dE00_mean", "dE00_median", "dE00_p95", "match"}
    assert set(matched["colorchecker"]) == {
        "reference",
        "method",
        "charts_found",
        "quadrilateral_px",
        "held_out_patches",
        "held_out_dE00_uncorrected_mean",
        "methods",
    }
    assert set(matched["regions"]["1"]) == {
        "n_pixels",
        "dE00_mean",
        "dE00_median",
        "dE00_p95",
        "match",
        "photo_Lab_mean",
        "render_Lab_mean",
        "photo_xy",
        "render_xy",
    }
    for name, path in matched["files"].items():
        assert (synthetic["folder"] / "match" / name).stat().st_size > 1000, path
    on_disk = json.loads((synthetic["folder"] / "match" / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(matched))
    corrected = read_linear_rgb(matched["files"]["photo_linear.exr"])
    assert corrected.shape == (HEIGHT, WIDTH, 3)
    dE = read_linear_rgb(matched["files"]["dE00.exr"])[..., 0]
    assert dE.mean() == pytest.approx(matched["overall"]["dE00_mean"], rel=1e-4)


def test_smaller_srgb_render_is_resampled_with_a_note(synthetic):
    import colour

    half = synthetic["scene"].reshape(HEIGHT // 2, 2, WIDTH // 2, 2, 3).mean(axis=(1, 3))
    render = synthetic["folder"] / "render_half.png"
    write_png(render, np.rint(colour.models.eotf_inverse_sRGB(half) * 65535).astype(np.uint16))
    report = compare_images(
        synthetic["photo"],
        render,
        mask_path=synthetic["mask"],
        out_dir=synthetic["folder"] / "half",
    )
    assert report["size"] == [HEIGHT, WIDTH]
    assert any("render resampled" in note and "480x360" in note for note in report["notes"])
    assert report["regions"]["1"]["dE00_mean"] <= 1  # the background, away from the chart's edges


def test_photograph_without_chart_is_compared_uncorrected_with_a_note(synthetic):
    grey = np.full((HEIGHT, WIDTH, 3), 120, np.uint8)
    photo = synthetic["folder"] / "grey.png"
    write_png(photo, grey)
    report = compare_images(photo, photo, out_dir=synthetic["folder"] / "grey")
    assert report["colorchecker"] is None
    assert any("no ColorChecker" in note for note in report["notes"])
    assert report["overall"]["dE00_mean"] == 0


def test_bad_inputs_name_the_file_and_the_problem(synthetic, tmp_path):
    photo, render = synthetic["photo"], synthetic["render"]
    with pytest.raises(ValueError, match=r"missing\.png: no such file"):
        compare_images(tmp_path / "missing.png", render, out_dir=tmp_path)
    garbage = tmp_path / "garbage.png"
    garbage.write_text("not an image")
    with pytest.raises(ValueError, match=r"garbage\.png: unreadable image"):
        compare_images(photo, garbage, out_dir=tmp_path)
    nan = synthetic["scene"].copy()
    nan[10, 20] = np.nan
    write_rgb_exr(tmp_path / "nan.exr", nan)
    with pytest.raises(ValueError, match=r"nan\.exr: 1 pixels are NaN or infinite"):
        compare_images(photo, tmp_path / "nan.exr", out_dir=tmp_path)
    write_rgb_exr(tmp_path / "square.exr", np.zeros((400, 400, 3)))
    with pytest.raises(ValueError, match=r"square\.exr: size 400x400 does not match .* 960x720"):
        compare_images(photo, tmp_path / "square.exr", out_dir=tmp_path)
    write_png(tmp_path / "empty_mask.png", np.zeros((HEIGHT, WIDTH), np.uint8))
    with pytest.raises(ValueError, match=r"empty_mask\.png: the mask has no pixel"):
        compare_images(photo, render, mask_path=tmp_path / "empty_mask.png", out_dir=tmp_path)
    with pytest.raises(ValueError, match="colorchecker must be one of 'auto', 'require', 'off'"):
        compare_images(photo, render, colorchecker="on", out_dir=tmp_path)
    assert not list(tmp_path.glob("*.json"))  # nothing is written for a failed comparison
