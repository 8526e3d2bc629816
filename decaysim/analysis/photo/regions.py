"""Region-to-region colour comparison of a photograph and a render that are not pixel-aligned.

Each image has its own region file: a label image (:func:`~decaysim.analysis.compare.
read_label_mask`: 0 excluded, every value > 0 one region) or a polygon file (JSON, see
:func:`read_polygons`), at the image's own size. The photograph is ColorChecker-corrected as in
``decaysim compare`` (:func:`~decaysim.analysis.compare.correct_photograph`). The regions with
the same label are then compared by their colour statistics only, so that the two images may
come from different cameras, distances and angles:

* mean and standard deviation ("spread") of the per-pixel [CIE Lab D65], and the mean CIEDE2000
  of the pixels to their region mean;
* CIEDE2000 of the two region means (Sharma, Wu & Dalal 2005);
* histogram distances: per channel the 1-D Wasserstein (earth mover's) distance of the L*, a*, b*
  distributions [Lab units] (``scipy.stats.wasserstein_distance``) and the Hellinger distance
  [1] of the joint L*a*b* histograms on the fixed bins :data:`HISTOGRAM_BINS` (0 identical, 1
  disjoint).

A render's regions may instead be named body regions (e.g. "dependent forearm",
:func:`body_region_labels`): they are resolved on the render by a label pass of the run's body
from the render's camera (:mod:`decaysim.render.labels`), so no mask needs drawing on the render.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from decaysim.analysis.compare import (
    MATCH_THRESHOLD_DE00,
    correct_photograph,
    read_label_mask,
    read_linear_rgb,
)
from decaysim.optics.colour import delta_e00, linear_srgb_to_lab, srgb_encode

HISTOGRAM_BINS = (
    np.linspace(0.0, 100.0, 21),  # L*, 5 units a bin
    np.linspace(-60.0, 60.0, 25),  # a*, 5 units a bin
    np.linspace(-60.0, 60.0, 25),  # b*
)
"""Bin edges of the joint L*a*b* histogram [Lab units]; values outside go to the edge bins."""


def read_polygons(path, shape: tuple[int, int]) -> np.ndarray:
    """Rasterise a polygon file to (H, W) int64 labels for an image of ``shape`` (H, W).

    The file is JSON: either one polygon, a list of ``[x, y]`` vertices (label 1), or an object
    mapping integer labels (> 0) to one polygon or a list of polygons. Vertices are image
    pixels, x to the right and y down from the top-left corner of the image; a pixel belongs to
    a polygon when its centre ``(col + 0.5, row + 0.5)`` is inside (matplotlib ``Path``); a later
    label overwrites an earlier one where they overlap.
    """
    from matplotlib.path import Path as Polygon

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a polygon file ({exc})") from None
    regions = data if isinstance(data, dict) else {"1": data}
    height, width = shape
    rows, cols = np.mgrid[0:height, 0:width]
    centres = np.column_stack([cols.ravel() + 0.5, rows.ravel() + 0.5])
    labels = np.zeros(height * width, np.int64)
    for key, polygons in regions.items():
        if not (str(key).isdigit() and int(key) > 0):
            raise ValueError(f"{path}: region label {key!r} must be an integer > 0")
        vertices = np.asarray(polygons, dtype=float)
        for polygon in vertices if vertices.ndim == 3 else [vertices]:
            if polygon.ndim != 2 or polygon.shape[1] != 2 or len(polygon) < 3:
                raise ValueError(
                    f"{path}: region {key}: a polygon is a list of at least 3 [x, y] vertices"
                )
            labels[Polygon(polygon).contains_points(centres)] = int(key)
    return labels.reshape(shape)


def read_regions(path, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) int64 labels of a region file for an image of ``shape``: a polygon file
    (``.json``, :func:`read_polygons`) or a label image of exactly that size. ``ValueError``
    names the file when the size differs or no pixel is selected."""
    if Path(path).suffix.lower() == ".json":
        labels = read_polygons(path, shape)
    else:
        labels = read_label_mask(path)
        if labels.shape != tuple(shape):
            raise ValueError(
                f"{path}: mask size {labels.shape[1]}x{labels.shape[0]} does not match its "
                f"image's {shape[1]}x{shape[0]} px"
            )
    if not np.any(labels > 0):
        raise ValueError(f"{path}: the region file selects no pixel (no label > 0)")
    return labels


def run_face_region(run, name: str) -> np.ndarray:
    """(n_faces,) bool: the skin faces of body region ``name`` of a
    :class:`~decaysim.io.run_folder.RunFolder` (:func:`~decaysim.render.labels.face_region`):
    parts from its scenario's asset and seed, the sides from its gravity at the start."""
    from decaysim.pipeline.pictures import run_gravity
    from decaysim.pipeline.scenario import Scenario
    from decaysim.render.labels import face_region

    gravity = run_gravity(run)  # ValueError naming the scenario where it cannot be read
    body_table = Scenario.load(run.manifest["scenario"]).config["body"]
    asset = None if body_table["file"] or body_table["skin"] else body_table["asset"]
    return face_region(run.body, name, asset=asset, seed=body_table["seed"], gravity=gravity)


def body_region_labels(run_dir, names, *, shape, step=None, camera=None) -> np.ndarray:
    """(H, W) int64 labels of a render of run ``run_dir``: label k + 1 on the pixels that show
    only body region ``names[k]`` (:func:`run_face_region`), 0 elsewhere.

    The render is taken to come from ``decaysim render`` of that run at output step ``step``
    (the skin positions of that step; None: the rest shape), at ``shape`` (H, W) pixels, with
    the run's camera (its scenario's ``[camera]`` block), or ``camera``: a view name
    (:data:`~decaysim.render.camera.VIEWS` or ``dependent``) or a
    :class:`~decaysim.render.camera.Camera`.
    """
    from decaysim.io.run_folder import RunFolder
    from decaysim.pipeline.pictures import run_camera, run_gravity
    from decaysim.render.labels import region_mask

    run = RunFolder.open(run_dir)
    if camera is None or isinstance(camera, str):
        camera = run_camera(run, {"view": camera})
    positions = None
    if step is not None:
        positions = run.frame_inputs(run.select(frames=[step])[0]).skin_positions
    labels = np.zeros(shape, np.int64)
    for k, name in enumerate(names):
        mask = region_mask(
            run.body,
            run_face_region(run, name),
            resolution=(shape[1], shape[0]),
            camera=camera,
            gravity=run_gravity(run),
            positions=positions,
        )
        if not mask.any():
            raise ValueError(
                f"body region {name!r} is not visible in the render from this camera "
                f"({camera or 'default framing'}, step {step})"
            )
        labels[mask] = k + 1
    return labels


def colour_statistics(rgb: np.ndarray) -> dict:
    """Colour statistics of (N, 3) [linear sRGB] pixels: ``n_pixels``, ``Lab_mean`` and
    ``Lab_std`` (per-pixel [CIE Lab D65]), ``spread_dE00`` (mean CIEDE2000 of the pixels to
    ``Lab_mean``) and ``rgb_mean`` [linear sRGB]."""
    lab = linear_srgb_to_lab(rgb)
    mean = lab.mean(axis=0)
    return {
        "n_pixels": int(len(rgb)),
        "Lab_mean": mean.tolist(),
        "Lab_std": lab.std(axis=0).tolist(),
        "spread_dE00": float(delta_e00(lab, mean).mean()),
        "rgb_mean": rgb.mean(axis=0).tolist(),
    }


def histogram_distances(lab_a: np.ndarray, lab_b: np.ndarray) -> dict:
    """Distances of two (N, 3) [CIE Lab] pixel sets: ``wasserstein_Lab`` (per channel, [Lab
    units]) and ``hellinger`` [1] of the joint histograms on :data:`HISTOGRAM_BINS`."""
    from scipy.stats import wasserstein_distance

    def histogram(lab):
        clipped = np.column_stack(
            [np.clip(lab[:, k], edges[0], edges[-1]) for k, edges in enumerate(HISTOGRAM_BINS)]
        )
        counts = np.histogramdd(clipped, bins=HISTOGRAM_BINS)[0]
        return counts / counts.sum()

    bhattacharyya = np.sum(np.sqrt(histogram(lab_a) * histogram(lab_b)))
    return {
        "wasserstein_Lab": [wasserstein_distance(lab_a[:, k], lab_b[:, k]) for k in range(3)],
        "hellinger": float(np.sqrt(max(0.0, 1.0 - bhattacharyya))),
    }


def compare_region_pixels(
    photo: np.ndarray, render: np.ndarray, *, match_threshold: float = MATCH_THRESHOLD_DE00
) -> dict:
    """Compare two pixel sets (N, 3) and (M, 3) [linear sRGB]: their :func:`colour_statistics`
    (``photo``, ``render``), ``dE00_of_means``, ``match`` (``dE00_of_means <= match_threshold``)
    and the :func:`histogram_distances`."""
    stats = {"photo": colour_statistics(photo), "render": colour_statistics(render)}
    means = [np.array(stats[side]["Lab_mean"]) for side in ("photo", "render")]
    de = float(delta_e00(*means))
    return {
        **stats,
        "dE00_of_means": de,
        "match": de <= match_threshold,
        **histogram_distances(linear_srgb_to_lab(photo), linear_srgb_to_lab(render)),
    }


def _write_swatches(path, photo, render, photo_labels, render_labels, regions: dict) -> None:
    """Both images with their regions outlined, and the mean colour of each region pair."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(12, 4.5), layout="constrained")
    for k, (title, rgb, labels) in enumerate(
        (("photo (compared)", photo, photo_labels), ("render", render, render_labels))
    ):
        ax = fig.add_subplot(1, 3, k + 1)
        ax.imshow(srgb_encode(rgb))
        ax.contour(labels, levels=np.unique(labels) + 0.5, colors="#00ff00", linewidths=0.8)
        ax.set_title(title, fontsize=10)
        ax.set_axis_off()
    ax = fig.add_subplot(1, 3, 3)
    for row, (label, region) in enumerate(regions.items()):
        for col, side in enumerate(side for side in ("photo", "render") if side in region):
            colour = srgb_encode(np.array(region[side]["rgb_mean"]))
            ax.add_patch(Rectangle((col, -row), 1, 0.9, color=colour))
        text = f"dE00 {region['dE00_of_means']:.2f}" if "render" in region else "photo only"
        ax.text(2.1, -row + 0.45, f"{label}: {text}", va="center")
    ax.set(xlim=(0, 3.5), ylim=(-len(regions) + 0.9, 1.1), title="region means: photo | render")
    ax.set_axis_off()
    fig.savefig(path, dpi=120)


def compare_regions(
    photo_path,
    render_path=None,
    *,
    photo_regions,
    render_regions=None,
    body_regions: dict | None = None,
    colorchecker: str = "auto",
    correction: str = "Finlayson 2015",
    out_dir="compare_regions",
    match_threshold: float = MATCH_THRESHOLD_DE00,
) -> dict:
    """Compare the regions of a photograph and a render by colour statistics (module docstring).

    ``photo_regions`` / ``render_regions``: region files of each image (:func:`read_regions`);
    both must hold the same labels. Instead of ``render_regions``, ``body_regions`` names body
    regions of the render: ``run`` (the run folder it was rendered from), ``names`` (label k + 1
    is ``names[k]``), optional ``step`` (default: from a render named ``step_NNNNNN``, else the
    rest shape) and ``camera`` (:func:`body_region_labels`). Without a
    render (``render_path`` ``None``) the photograph's regions are only measured: each region
    then holds ``photo`` (:func:`colour_statistics`). ``colorchecker`` and ``correction`` as in
    :func:`~decaysim.analysis.compare.correct_photograph` (the render is never corrected).

    Writes ``report.json`` (the returned dict) and ``regions.png`` (both images with the regions
    outlined and the mean colours side by side) to ``out_dir``. Report keys: ``photo``,
    ``render``, ``photo_regions``, ``render_regions`` (paths, or the body regions' names),
    ``notes``, ``colorchecker``, ``match_threshold_dE00``, ``regions`` (label ->
    :func:`compare_region_pixels`), ``files``.
    """
    photo = read_linear_rgb(photo_path)
    photo_labels = read_regions(photo_regions, photo.shape[:2])
    in_photo = set(np.unique(photo_labels)) - {0}
    if render_path is not None:
        if (render_regions is None) == (body_regions is None):
            raise ValueError(
                f"{render_path}: a render needs its own region file or named body regions "
                "(one of the two)"
            )
        render = read_linear_rgb(render_path)
        if body_regions is None:
            render_labels = read_regions(render_regions, render.shape[:2])
        else:
            step = body_regions.get("step")
            named = re.fullmatch(r"step_(\d+)", Path(render_path).stem)
            if step is None and named:  # the name decaysim render gives a step's frame
                step = int(named.group(1))
            render_labels = body_region_labels(
                body_regions["run"],
                body_regions["names"],
                shape=render.shape[:2],
                step=step,
                camera=body_regions.get("camera"),
            )
            render_regions = "body regions " + ", ".join(
                f"{k + 1}: {name}" for k, name in enumerate(body_regions["names"])
            )
        in_render = set(np.unique(render_labels)) - {0}
        if in_photo != in_render:
            raise ValueError(
                f"{photo_regions} has labels {sorted(map(int, in_photo))}, {render_regions} has "
                f"{sorted(map(int, in_render))}: both region files must hold the same labels"
            )
    photo, checker, _, notes = correct_photograph(
        photo, photo_path, colorchecker=colorchecker, correction=correction
    )
    regions = {
        str(int(label)): {"photo": colour_statistics(photo[photo_labels == label])}
        if render_path is None
        else compare_region_pixels(
            photo[photo_labels == label],
            render[render_labels == label],
            match_threshold=match_threshold,
        )
        for label in sorted(in_photo)
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {name: str(out / name) for name in ("report.json", "regions.png")}
    if render_path is None:
        render, render_labels = photo, photo_labels
    _write_swatches(files["regions.png"], photo, render, photo_labels, render_labels, regions)
    report = {
        "photo": os.fspath(photo_path),
        "render": None if render_path is None else os.fspath(render_path),
        "photo_regions": os.fspath(photo_regions),
        "render_regions": None
        if render_regions is None
        else render_regions
        if isinstance(render_regions, str)
        else os.fspath(render_regions),
        "notes": notes,
        "colorchecker": checker,
        "match_threshold_dE00": match_threshold,
        "regions": regions,
        "files": files,
    }
    Path(files["report.json"]).write_text(json.dumps(report, indent=2))
    return report
