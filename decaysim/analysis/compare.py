"""Compare a photograph with a render: ColorChecker correction and CIEDE2000 region statistics.

The pipeline of :func:`compare_images` (``decaysim compare``):

1. Both images are read as [linear sRGB] (:func:`read_linear_rgb`): 8/16-bit PNG, JPEG and TIFF
   files are sRGB-encoded and decoded with the sRGB EOTF (IEC 61966-2-1); float images (EXR)
   are taken as linear sRGB as they are.
2. Optionally a ColorChecker Classic (24 patches) is found in the photograph with the
   segmentation method of ``colour-checker-detection`` (no model download) and the photograph
   is colour-corrected towards the reference chart values, with every 4th patch held out of the
   fit and its CIEDE2000 reported: a linear 3x3 matrix (Cheung et al. 2004, 3 terms) or a
   degree-2 root-polynomial (Finlayson et al. 2015), both least-squares fits of
   ``colour.colour_correction``.
3. Both images are converted to [CIE Lab D65] (sRGB primaries, Y = 1 for RGB = (1, 1, 1), i.e.
   a perfect white diffuser after correction) and compared per pixel with CIEDE2000
   (Sharma, Wu & Dalal 2005); the statistics are reported over the mask and per mask label.

References
----------
- Cheung, V., Westland, S., Connah, D., Ripamonti, C. (2004). A comparative study of the
  characterisation of colour cameras by means of neural networks and polynomial transforms.
  Coloration Technology 120(1), 19-25.
- Finlayson, G. D., Mackiewicz, M., Hurlbert, A. (2015). Color correction using
  root-polynomial regression. IEEE Transactions on Image Processing 24(5), 1460-1470.
- Sharma, G., Wu, W., Dalal, E. N. (2005). The CIEDE2000 color-difference formula:
  implementation notes, supplementary test data, and mathematical observations.
  Color Research & Application 30(1), 21-30.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from decaysim.optics.colour import delta_e00, linear_srgb_to_lab

COLORCHECKER = "ColorChecker24 - After November 2014"
"""Reference chart of colour-science (CIE xyY under D50, adapted to D65 with CAT02)."""

HELD_OUT = slice(3, None, 4)
"""Patches held out of the correction fit (every 4th: 3, 7, ..., 23)."""

CORRECTION_METHODS = {"Cheung 2004": {"terms": 3}, "Finlayson 2015": {"degree": 2}}
"""``colour.colour_correction`` methods and their arguments: linear 3x3, root-polynomial."""

MATCH_THRESHOLD_DE00 = 1.0
"""Mean CIEDE2000 at or below which a render is reported as matching the photograph."""

HEATMAP_MAX_DE00 = 10.0
"""Upper end of the fixed colour scale of the dE00 heat map, so that maps are comparable."""

ASPECT_TOLERANCE = 0.01
"""Relative aspect-ratio difference up to which a render (or mask) is resampled to the photo."""


def _read_native(path):
    """Pixels of an image file as (H, W, C) float32 (integer formats scaled to [0, 1]) and the
    OpenImageIO base type of the stored values."""
    import OpenImageIO as oiio

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    image_input = oiio.ImageInput.open(str(path))
    if image_input is None:
        raise ValueError(f"{path}: unreadable image ({oiio.geterror() or 'unknown format'})")
    spec = image_input.spec()
    pixels = image_input.read_image("float")  # integer formats are scaled to [0, 1]
    image_input.close()
    if pixels is None:
        raise ValueError(f"{path}: unreadable image data ({oiio.geterror()})")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    names = list(spec.channelnames)
    if all(c in names for c in "RGB"):
        pixels = pixels[..., [names.index(c) for c in "RGB"]]
    return pixels, spec.format.basetype


def _is_float(basetype) -> bool:
    import OpenImageIO as oiio

    return basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)


def read_linear_rgb(path) -> np.ndarray:
    """An image file as (H, W, 3) float64 [linear sRGB].

    Integer files (8/16-bit PNG, JPEG, TIFF) are taken as sRGB-encoded and decoded with the sRGB
    EOTF; float files (EXR, float TIFF) as linear sRGB. Grey images are replicated to three
    channels. ``ValueError`` names the file when it is missing, unreadable, has fewer than three
    colour channels (other than grey) or holds NaN/infinite values.
    """
    import colour

    pixels, basetype = _read_native(path)
    channels = pixels.shape[2]
    if channels in (1, 2):  # grey, grey + alpha
        pixels = np.repeat(pixels[..., :1], 3, axis=2)
    elif channels > 3:
        pixels = pixels[..., :3]
    if not np.all(np.isfinite(pixels)):
        bad = int(np.count_nonzero(~np.isfinite(pixels).all(axis=2)))
        raise ValueError(f"{path}: {bad} pixels are NaN or infinite")
    pixels = pixels.astype(np.float64)
    return pixels if _is_float(basetype) else colour.models.eotf_sRGB(pixels)


def read_label_mask(path) -> np.ndarray:
    """A mask file as (H, W) int64 labels: 0 is excluded, every other value is one region.

    The first channel is used; integer files keep their stored values (e.g. 0..255 for 8 bit),
    float files must hold integral values.
    """
    import OpenImageIO as oiio

    pixels, basetype = _read_native(path)
    values = pixels[..., 0].astype(np.float64)
    if not _is_float(basetype):
        values *= {oiio.UINT8: 255, oiio.UINT16: 65535}.get(basetype, 1)
    labels = np.rint(values)
    if not np.all(np.isfinite(values)) or np.abs(values - labels).max() > 1e-3:
        raise ValueError(f"{path}: a label mask must hold integer values")
    return labels.astype(np.int64)


def reference_colorchecker() -> tuple[list[str], np.ndarray]:
    """Patch names and (24, 3) reference values of :data:`COLORCHECKER` in [linear sRGB] (D65)."""
    import colour

    chart = colour.CCS_COLOURCHECKERS[COLORCHECKER]
    xyY = np.array(list(chart.data.values()))
    rgb = colour.XYZ_to_RGB(
        colour.xyY_to_XYZ(xyY), "sRGB", chart.illuminant, chromatic_adaptation_transform="CAT02"
    )
    return list(chart.data.keys()), rgb


def detect_colorchecker(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Find a ColorChecker Classic in a [linear sRGB] image (colour-checker-detection,
    segmentation).

    Returns ``(swatches, quadrilateral, count)``: the (24, 3) mean [linear sRGB] of each patch in
    the chart's reading order, the (4, 2) corners of the chart in image pixels (x right, y down)
    and the number of charts found (the first is used); ``None`` when there is none.
    """
    from colour_checker_detection import (
        SETTINGS_SEGMENTATION_COLORCHECKER_CLASSIC,
        detect_colour_checkers_segmentation,
    )

    found = detect_colour_checkers_segmentation(rgb.astype(np.float32), additional_data=True)
    if not found:
        return None
    # The detector rotates portrait images clockwise and resizes them to its working width.
    height, width = rgb.shape[:2]
    corners = np.asarray(found[0].quadrilateral, dtype=np.float64)
    corners *= max(width, height) / SETTINGS_SEGMENTATION_COLORCHECKER_CLASSIC["working_width"]
    if width < height:
        corners = np.column_stack([corners[:, 1], height - 1 - corners[:, 0]])
    return np.asarray(found[0].swatch_colours, dtype=np.float64), corners, len(found)


def fit_correction(measured: np.ndarray, reference: np.ndarray, method: str):
    """Fit a colour correction on the training patches and score it on the held-out ones.

    ``measured`` and ``reference`` are (24, 3) [linear sRGB]; the patches :data:`HELD_OUT` are
    left out of the least-squares fit. Returns ``(correct, scores)``: a function mapping
    [linear sRGB] arrays of the photograph to corrected [linear sRGB], and the training and
    held-out CIEDE2000 (mean, max) and the held-out relative RMS error [1] of each channel
    (``held_out_relative_rms_rgb``, the correction's uncertainty in a corrected colour).
    """
    import colour

    train = np.ones(len(reference), bool)
    train[HELD_OUT] = False
    kwargs = CORRECTION_METHODS[method]

    def correct(rgb):
        return colour.colour_correction(
            rgb, measured[train], reference[train], method=method, **kwargs
        )

    corrected = correct(measured)
    error = delta_e00(linear_srgb_to_lab(corrected), linear_srgb_to_lab(reference))
    relative = (corrected[~train] - reference[~train]) / reference[~train]
    scores = {
        "training_dE00_mean": float(error[train].mean()),
        "held_out_dE00_mean": float(error[~train].mean()),
        "held_out_dE00_max": float(error[~train].max()),
        "held_out_relative_rms_rgb": np.sqrt(np.mean(relative**2, axis=0)).tolist(),
    }
    return correct, scores


COLORCHECKER_MODES = ("auto", "require", "off")
"""``auto``: correct with a detected chart, or note that there is none; ``require``: no chart is
an error; ``off``: no correction."""


def check_correction_options(colorchecker: str, correction: str) -> None:
    """ValueError naming the option when ``colorchecker`` or ``correction`` is not allowed."""
    if colorchecker not in COLORCHECKER_MODES:
        raise ValueError(
            f"colorchecker must be one of {', '.join(map(repr, COLORCHECKER_MODES))}, "
            f"not {colorchecker!r}"
        )
    if correction not in CORRECTION_METHODS:
        raise ValueError(
            f"correction must be one of {sorted(CORRECTION_METHODS)}, not {correction!r}"
        )


def correct_photograph(photo: np.ndarray, path, *, colorchecker: str, correction: str):
    """ColorChecker correction of a [linear sRGB] photograph (read from ``path``).

    Returns ``(corrected, checker, corners, notes)``: the corrected (H, W, 3) [linear sRGB]
    image (the input when there is no correction), the ``colorchecker`` report (``None``
    without correction; keys in :func:`compare_images`), the chart's (4, 2) corners [px] or
    ``None``, and a list of notes. ``colorchecker`` is one of :data:`COLORCHECKER_MODES`;
    ``"require"`` raises ``ValueError`` naming ``path`` when no chart is found.
    """
    check_correction_options(colorchecker, correction)
    if colorchecker == "off":
        return photo, None, None, []
    found = detect_colorchecker(photo)
    if found is None:
        if colorchecker == "require":
            raise ValueError(
                f"{path}: no ColorChecker found in the photograph (colour correction was "
                "required; pass colorchecker 'auto' or 'off' to go on without it)"
            )
        return photo, None, None, ["no ColorChecker found in the photograph: compared uncorrected"]
    swatches, corners, count = found
    names, reference = reference_colorchecker()
    methods, corrected = {}, photo
    for method in CORRECTION_METHODS:
        correct, methods[method] = fit_correction(swatches, reference, method)
        if method == correction:
            corrected = correct(photo)
    uncorrected = delta_e00(linear_srgb_to_lab(swatches), linear_srgb_to_lab(reference))[HELD_OUT]
    checker = {
        "reference": COLORCHECKER,
        "method": correction,
        "charts_found": count,
        "quadrilateral_px": corners.tolist(),
        "held_out_patches": names[HELD_OUT],
        "held_out_dE00_uncorrected_mean": float(uncorrected.mean()),
        "methods": methods,
    }
    return corrected, checker, corners, []


def _resample_to(image: np.ndarray, shape: tuple[int, int], path, order: int) -> np.ndarray:
    """Resample ``image`` to ``shape`` (order 1: bilinear, 0: nearest) if the aspect ratios
    agree."""
    from scipy.ndimage import zoom

    (h, w), (H, W) = image.shape[:2], shape
    if abs((w / h) / (W / H) - 1) > ASPECT_TOLERANCE:
        raise ValueError(
            f"{path}: size {w}x{h} does not match the photograph's {W}x{H} "
            f"(aspect ratios differ by more than {ASPECT_TOLERANCE:.0%})"
        )
    factors = (H / h, W / w) + (1,) * (image.ndim - 2)
    return zoom(image, factors, order=order, grid_mode=True, mode="nearest")


def _stats(values: np.ndarray) -> dict:
    return {
        "dE00_mean": float(values.mean()),
        "dE00_median": float(np.median(values)),
        "dE00_p95": float(np.percentile(values, 95)),
    }


def region_statistics(
    dE: np.ndarray,
    rgb_photo: np.ndarray,
    rgb_render: np.ndarray,
    lab_photo: np.ndarray,
    lab_render: np.ndarray,
    labels: np.ndarray,
    match_threshold: float = MATCH_THRESHOLD_DE00,
) -> dict:
    """CIEDE2000 statistics and mean colours of each label (> 0) of ``labels``.

    Per region: pixel count, dE00 mean / median / 95th percentile, whether the mean is at most
    ``match_threshold``, the mean of the per-pixel [CIE Lab D65] of photo and render and the CIE
    1931 xy chromaticity of their mean [linear sRGB].
    """
    import colour

    regions = {}
    for label in np.unique(labels[labels > 0]):
        inside = labels == label
        region = {"n_pixels": int(inside.sum()), **_stats(dE[inside])}
        region["match"] = region["dE00_mean"] <= match_threshold
        for name, rgb, lab in (("photo", rgb_photo, lab_photo), ("render", rgb_render, lab_render)):
            region[f"{name}_Lab_mean"] = lab[inside].mean(axis=0).tolist()
            xyz = colour.RGB_to_XYZ(rgb[inside].mean(axis=0), "sRGB")
            region[f"{name}_xy"] = colour.XYZ_to_xy(xyz).tolist()
        regions[str(int(label))] = region
    return regions


def _display(rgb: np.ndarray) -> np.ndarray:
    """[linear sRGB] -> sRGB-encoded [0, 1] for display."""
    import colour

    return np.clip(colour.models.eotf_inverse_sRGB(np.clip(rgb, 0, 1)), 0, 1)


def _write_side_by_side(path, panels: list[tuple[str, np.ndarray]], corners) -> None:
    from matplotlib.figure import Figure

    h, w = panels[0][1].shape[:2]
    fig = Figure(figsize=(4.5 * len(panels), 4.5 * h / w + 0.5), layout="constrained")
    for i, (title, rgb) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        ax.imshow(_display(rgb), interpolation="antialiased")
        if corners is not None and i == 0:
            ax.plot(*np.vstack([corners, corners[:1]]).T, color="#00ff00", lw=1)
        ax.set_title(title, fontsize=10)
        ax.set_axis_off()
    fig.savefig(path, dpi=150)


def _write_heatmap(path, dE: np.ndarray, inside: np.ndarray) -> None:
    from matplotlib.figure import Figure

    h, w = dE.shape
    fig = Figure(figsize=(7, 7 * h / w + 0.3), layout="constrained")
    ax = fig.add_subplot()
    image = ax.imshow(
        np.where(inside, dE, np.nan),
        cmap="magma",
        vmin=0,
        vmax=HEATMAP_MAX_DE00,
        interpolation="nearest",
    )
    fig.colorbar(image, ax=ax, extend="max", label="CIEDE2000 (photo vs render)")
    ax.set_axis_off()
    fig.savefig(path, dpi=150)


def _write_chromaticity(path, regions: dict) -> None:
    """CIE 1931 xy diagram and a*b* plane [CIE Lab D65] of the region means, photo -> render."""
    from colour.plotting import plot_chromaticity_diagram_CIE1931
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 5.5), layout="constrained")
    ax_xy, ax_ab = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    plot_chromaticity_diagram_CIE1931(
        axes=ax_xy, show=False, title="CIE 1931 xy of the region means"
    )
    for ax, key, index in ((ax_xy, "xy", slice(0, 2)), (ax_ab, "Lab_mean", slice(1, 3))):
        for label, region in regions.items():
            photo, render = region[f"photo_{key}"][index], region[f"render_{key}"][index]
            ax.plot(*zip(photo, render), color="black", lw=0.8)
            ax.plot(*photo, "o", mfc="white", mec="black", ms=6)
            ax.plot(*render, "s", color="black", ms=5)
            ax.annotate(label, render, textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.plot([], [], "o", mfc="white", mec="black", label="photo")
        ax.plot([], [], "s", color="black", label="render")
        ax.legend(loc="upper right")
    ax_ab.set(
        xlabel="a*", ylabel="b*", title="CIE Lab (D65) a*b* of the region means", aspect="equal"
    )
    ax_ab.margins(0.3)
    ax_ab.grid(alpha=0.3)
    fig.savefig(path, dpi=120)


def compare_images(
    photo_path,
    render_path,
    *,
    mask_path=None,
    colorchecker: str = "auto",
    out_dir="compare",
    correction: str = "Finlayson 2015",
    match_threshold: float = MATCH_THRESHOLD_DE00,
) -> dict:
    """Compare a photograph with a render in [CIE Lab D65] and write pictures and a JSON report.

    ``photo_path`` / ``render_path``: image files read by :func:`read_linear_rgb`. The render is
    resampled (bilinear) to the photograph's size when the aspect ratios agree within
    :data:`ASPECT_TOLERANCE` (noted in the report), otherwise ``ValueError``.
    ``mask_path``: optional label image (:func:`read_label_mask`; resampled nearest-neighbour the
    same way); the statistics cover the labels > 0, each label is a region. Without a mask the
    whole image is region ``"1"``.
    ``colorchecker``: ``"auto"`` corrects the photograph with a detected ColorChecker (noted, and
    left uncorrected, when none is found); ``"require"`` does the same but a photograph without a
    chart is a ``ValueError``; ``"off"`` compares the photograph as it is
    (:func:`correct_photograph`).
    ``correction``: a key of :data:`CORRECTION_METHODS`; both methods are fitted and scored on
    the held-out patches, this one is applied.

    Writes to ``out_dir``: ``report.json`` (the returned dict), ``side_by_side.png``,
    ``dE00_heatmap.png`` (fixed scale 0..:data:`HEATMAP_MAX_DE00`), ``chromaticity.png`` (CIE
    1931 xy and a*b* of the region means), ``dE00.exr`` (per-pixel CIEDE2000, channel ``Y``, 0
    outside the mask) and ``photo_linear.exr`` (the compared, possibly corrected, photograph in
    [linear sRGB], channels R, G, B).

    Report keys: ``photo``, ``render``, ``mask`` (paths), ``size`` ([height, width] px),
    ``notes`` (list of str), ``colorchecker`` (``None`` or ``{"reference", "method",
    "charts_found", "quadrilateral_px", "held_out_patches", "held_out_dE00_uncorrected_mean",
    "methods": {method: {"training_dE00_mean", "held_out_dE00_mean", "held_out_dE00_max",
    "held_out_relative_rms_rgb"}}}``),
    ``overall`` (``n_pixels``, ``dE00_mean``, ``dE00_median``, ``dE00_p95``, ``match``),
    ``match_threshold_dE00``, ``regions`` (label -> :func:`region_statistics`) and ``files``
    (name -> path).
    """
    from decaysim.io.files import write_exr

    check_correction_options(colorchecker, correction)
    photo = read_linear_rgb(photo_path)
    render = read_linear_rgb(render_path)
    shape = photo.shape[:2]
    notes = []
    if render.shape[:2] != shape:
        notes.append(
            f"render resampled (bilinear) from {render.shape[1]}x{render.shape[0]} to the "
            f"photograph's {shape[1]}x{shape[0]} px"
        )
        render = _resample_to(render, shape, render_path, order=1)
    if mask_path is None:
        labels = np.ones(shape, np.int64)
    else:
        labels = read_label_mask(mask_path)
        if labels.shape != shape:
            notes.append(f"mask resampled (nearest) from {labels.shape[1]}x{labels.shape[0]} px")
            labels = _resample_to(labels, shape, mask_path, order=0)
        if not np.any(labels > 0):
            raise ValueError(f"{mask_path}: the mask has no pixel with a label > 0")

    photo_as_captured = photo
    photo, report_checker, corners, checker_notes = correct_photograph(
        photo, photo_path, colorchecker=colorchecker, correction=correction
    )
    notes += checker_notes

    lab_photo, lab_render = linear_srgb_to_lab(photo), linear_srgb_to_lab(render)
    dE = delta_e00(lab_photo, lab_render)
    inside = labels > 0
    overall = {"n_pixels": int(inside.sum()), **_stats(dE[inside])}
    overall["match"] = overall["dE00_mean"] <= match_threshold
    regions = region_statistics(dE, photo, render, lab_photo, lab_render, labels, match_threshold)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        name: str(out / name)
        for name in (
            "report.json",
            "side_by_side.png",
            "dE00_heatmap.png",
            "chromaticity.png",
            "dE00.exr",
            "photo_linear.exr",
        )
    }
    panels = [("photo (corrected)" if report_checker else "photo", photo), ("render", render)]
    if report_checker:
        panels.insert(0, ("photo (as captured)", photo_as_captured))
    _write_side_by_side(files["side_by_side.png"], panels, corners if report_checker else None)
    _write_heatmap(files["dE00_heatmap.png"], dE, inside)
    _write_chromaticity(files["chromaticity.png"], regions)
    write_exr(files["dE00.exr"], {"Y": np.where(inside, dE, 0.0)})
    write_exr(files["photo_linear.exr"], {c: photo[..., i] for i, c in enumerate("RGB")})

    report = {
        "photo": os.fspath(photo_path),
        "render": os.fspath(render_path),
        "mask": None if mask_path is None else os.fspath(mask_path),
        "size": list(shape),
        "notes": notes,
        "colorchecker": report_checker,
        "overall": overall,
        "match_threshold_dE00": match_threshold,
        "regions": regions,
        "files": files,
    }
    Path(files["report.json"]).write_text(json.dumps(report, indent=2))
    return report
