"""Pictures of a run: rendered frames, a contact sheet, a time-lapse GIF and time-series plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from decaysim.core.body import LayeredBody
from decaysim.core.units import DAY
from decaysim.io.files import read_exr


def load_run(run_dir: str | Path) -> tuple[Path, dict, LayeredBody]:
    """(folder, manifest, body) of a ``decaysim run`` output folder, checked by
    :class:`decaysim.export.RunFolder` (clear errors naming the missing piece)."""
    from decaysim.io.export import RunFolder

    run = RunFolder(run_dir)
    return run.path, run.manifest, run.body


def select_outputs(manifest: dict, frames: list[int] | None = None,
                   times_h: list[float] | None = None) -> list[dict]:
    """Output entries by step number, or the ones closest to the given times [h] (default: all)."""
    outputs = sorted(manifest["outputs"], key=lambda o: o["step"])
    if frames:
        by_step = {o["step"]: o for o in outputs}
        missing = [f for f in frames if f not in by_step]
        if missing:
            raise ValueError(f"no output at step(s) {missing}; stored steps: "
                             f"{[o['step'] for o in outputs]}")
        return [by_step[f] for f in frames]
    if times_h:
        times = np.array([o["time_s"] for o in outputs]) / 3600.0
        return [outputs[int(np.argmin(np.abs(times - t)))] for t in times_h]
    return outputs


def frame_inputs(run_dir: Path, output: dict):
    """The :class:`~decaysim.render.Frame` of one stored output step (textures, skin positions,
    node fields and positions)."""
    from decaysim.optics.medium_fields import NODE_FIELD_KEYS
    from decaysim.render.scene import Frame

    files = output["files"]
    textures = next((read_exr(run_dir / f) for f in files if f.endswith(".exr") and "_atlas" not in f), {})
    with np.load(run_dir / next(f for f in files if f.endswith("_nodes.npz"))) as data:
        stored = set(data.files)
        return Frame(textures=textures,
                     skin_positions=data["skin_vertex_position"] if "skin_vertex_position" in stored else None,
                     node_fields={name: data[key] for name, key in NODE_FIELD_KEYS.items() if key in stored},
                     node_positions=data["node_position"] if "node_position" in stored else None)


def texture_size(frame) -> int:
    """Albedo texture size [texels] for a run: its field textures', 256 without any."""
    return next(iter(frame.textures.values())).shape[0] if frame.textures else 256


def render_run(run_dir: str | Path, spp: int = 64, resolution=(800, 600), lights: str = "studio",
               frames: list[int] | None = None, times_h: list[float] | None = None,
               out: str | Path | None = None, progress: bool = True,
               view=(0.35, -1.0, 0.45), variant: str | None = None,
               volumetric=None) -> list[Path]:
    """Render stored steps of a run with the spectral skin model (scene loaded once).

    Writes ``renders/step_NNNNNN.exr`` (beauty + albedo/normal/depth AOVs) and ``.png``; returns
    the PNG paths. ``view`` is the direction from the body to the camera in the body's rest
    frame (the renders show the body as meshed; z up); ``variant`` a Mitsuba variant (default:
    the session's, ``llvm_ad_rgb``; spectral variants render the skin spectrally);
    ``volumetric`` (:class:`~decaysim.render.Volumetric`) renders the dermis as a chromophore
    medium (spectral variants).
    """
    from tqdm import tqdm

    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.render.backend import mitsuba
    from decaysim.render.scene import FrameRenderer, write_frame

    mitsuba(variant)
    run_dir, manifest, body = load_run(run_dir)
    chosen = select_outputs(manifest, frames, times_h)
    out = Path(out) if out else run_dir / "renders"
    size = texture_size(frame_inputs(run_dir, chosen[0]))
    renderer = FrameRenderer(body, SkinAppearance(), size, resolution, spp, lights, view, volumetric)
    pngs = []
    import sys

    for output in tqdm(chosen, desc="render", unit="frame", disable=not progress,
                       mininterval=0.2 if sys.stderr.isatty() else 30):
        image = renderer.render(frame_inputs(run_dir, output), seed=output["step"])
        pngs.append(write_frame(image, out / f"step_{output['step']:06d}")[1])
    return pngs


def _label(output: dict) -> str:
    t = output["time_s"]
    return f"{t / 3600:.1f} h" if t < 2 * DAY else f"{t / DAY:.0f} d"


def contact_sheet(pngs: list[Path], outputs: list[dict], path: str | Path, columns: int = 4) -> Path:
    """A grid of rendered frames labelled with their simulated time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = int(np.ceil(len(pngs) / columns))
    fig, axes = plt.subplots(rows, min(columns, len(pngs)), figsize=(3.2 * min(columns, len(pngs)), 2.6 * rows),
                             squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, png, output in zip(axes.ravel(), pngs, outputs):
        ax.imshow(plt.imread(png))
        ax.set_title(_label(output), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def time_lapse(pngs: list[Path], path: str | Path, seconds_per_frame: float = 0.4) -> Path:
    """An animated GIF of the frames in order."""
    from PIL import Image

    images = [Image.open(p).convert("RGB") for p in pngs]
    images[0].save(path, save_all=True, append_images=images[1:], loop=0,
                   duration=int(seconds_per_frame * 1000))
    return Path(path)


def time_series(run_dir: str | Path) -> dict[str, np.ndarray]:
    """Per output step: time [h], mean skin blood saturation and oxygen saturation [1], water
    left [1], flesh volume ratio [1] and methaemoglobin fraction [1]; NaN where a quantity is
    not simulated at that step."""
    run_dir, manifest, body = load_run(run_dir)
    from decaysim.geometry.tets import tet_signed_volumes

    flesh = ~body.tet_is_bone
    rest_volume = body.tet_volumes[flesh].sum()
    flesh_nodes = ~body.node_is_bone
    rows = []
    for output in select_outputs(manifest):
        with np.load(run_dir / next(f for f in output["files"] if f.endswith("_nodes.npz"))) as d:
            row = {"time_h": output["time_s"] / 3600.0}
            if "derived/haemoglobin_saturation" in d.files:
                row["skin_blood_saturation"] = float((body.node_to_skin @ d["derived/haemoglobin_saturation"]).mean())
                row["oxygen_saturation"] = float(np.average(d["derived/oxygen_saturation"][flesh_nodes]))
            if "node_moisture" in d.files:
                row["water_left"] = float(np.average(d["node_moisture"][flesh_nodes],
                                                     weights=body.node_volumes[flesh_nodes]))
            if "node_position" in d.files:
                row["volume_ratio"] = float(tet_signed_volumes(d["node_position"], body.tets[flesh]).sum()
                                            / rest_volume)
            if "node_methaemoglobin_fraction" in d.files:
                row["methaemoglobin_fraction"] = float(d["node_methaemoglobin_fraction"][flesh_nodes].mean())
        rows.append(row)
    keys = list(dict.fromkeys(k for row in rows for k in row))
    return {k: np.array([row.get(k, np.nan) for row in rows]) for k in keys}


def plot_time_series(series: dict[str, np.ndarray], path: str | Path) -> Path:
    """One panel per quantity against simulated time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in series if k != "time_h"]
    if not keys:
        raise ValueError("no quantities to plot")
    time = series["time_h"]
    in_days = time[-1] > 48
    fig, axes = plt.subplots(len(keys), 1, figsize=(6, 2.0 * len(keys)), sharex=True, squeeze=False)
    for ax, key in zip(axes[:, 0], keys):
        ax.plot(time / 24 if in_days else time, series[key], marker=".")
        ax.set_ylabel(key.replace("_", " "), fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time after death [d]" if in_days else "time after death [h]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
