"""Frames and parameter sweeps as dask.distributed tasks (a local cluster or a real one).

:func:`render_distributed` renders the stored output steps of a run, one task per chunk of
frames; :func:`sweep` runs the variants of a scenario over a grid of parameter values, one task
per variant. Both default to a :class:`distributed.LocalCluster` of ``workers`` processes with
one thread each (Dr.Jit already uses every core of a process for its kernels).

Every worker gets :class:`DrJitCachePlugin`, which gives it its own Dr.Jit kernel cache
(``DRJIT_CACHE_DIR``, set before drjit is imported there); render tasks select the Mitsuba
variant in their worker process.

Pointing it at a real cluster: start a scheduler and workers on the machines
(``dask scheduler`` on one, ``dask worker tcp://HOST:8786 --nthreads 1`` on each, in an
environment with decaysim installed) and pass ``scheduler="tcp://HOST:8786"``. Workers read
and write the run and sweep folders directly, so those must lie on a filesystem every worker
sees under the same absolute path (NFS, a cluster filesystem); pass absolute paths.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import json
import logging
import os
import re
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from distributed import Client, LocalCluster, WorkerPlugin, get_worker

from decaysim.core.config import ConfigError
from decaysim.io.run_folder import RunFolder

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- cluster and workers
class DrJitCachePlugin(WorkerPlugin):
    """Gives each worker process its own Dr.Jit kernel cache folder.

    The folder is ``ROOT/worker-NAME`` on the worker's machine, ROOT being the worker's
    ``DRJIT_CACHE_DIR`` when it started (Dr.Jit's default ``~/.drjit`` when unset) and NAME the
    worker's name (``0``, ``1``, ... in a LocalCluster, so the caches are reused across runs).
    Dr.Jit reads the variable once, when it is imported, so this must run before any task
    imports drjit in that process: a plugin's ``setup`` runs when the plugin is registered and on
    every worker that joins later, before the worker gets tasks.
    """

    name = "decaysim-drjit-cache"

    def setup(self, worker) -> None:
        folder = str(
            Path(_cache_root()) / f"worker-{re.sub(r'[^A-Za-z0-9_.-]', '_', str(worker.name))}"
        )
        if "drjit" in sys.modules and os.environ.get("DRJIT_CACHE_DIR") != folder:
            logger.warning(
                "worker %s imported drjit before decaysim's plugin ran; it keeps the "
                "kernel cache %s",
                worker.name,
                os.environ.get("DRJIT_CACHE_DIR", "~/.drjit"),
            )
            return
        os.environ["DRJIT_CACHE_DIR"] = folder


_CACHE_ROOT: list[str] = []  # the worker process's DRJIT_CACHE_DIR before the plugin changed it


def _cache_root() -> str:
    if not _CACHE_ROOT:
        _CACHE_ROOT.append(os.environ.get("DRJIT_CACHE_DIR") or str(Path.home() / ".drjit"))
    return _CACHE_ROOT[0]


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int = 2):
    """A :class:`distributed.Client` with :class:`DrJitCachePlugin` registered.

    ``scheduler``: address of a running scheduler (``tcp://host:port``); None starts a
    LocalCluster of ``workers`` processes with one thread each (no dashboard), shut down on exit.
    """
    with contextlib.ExitStack() as stack:
        if scheduler:
            client = stack.enter_context(Client(scheduler))
        else:
            if workers < 1:
                raise ValueError(f"workers = {workers}: need at least 1")
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
                )
            )
            client = stack.enter_context(Client(cluster))
        client.register_plugin(DrJitCachePlugin())
        yield client


def _worker_address() -> str:
    return get_worker().address


# ---------------------------------------------------------------------------- rendering
_RENDERER: dict = {}  # worker process: (key, FrameRenderer) of the latest run and settings


def _renderer(run: RunFolder, settings: dict):
    """The worker's loaded FrameRenderer for this run and these settings, and whether it was
    just loaded (one per process: consecutive frames of the same run reuse the scene)."""
    from decaysim.optics.appearance.micro_normal import MicroNormal
    from decaysim.pipeline.pictures import run_appearance
    from decaysim.render.scene import FrameRenderer, Volumetric

    key = (str(run.path), run.body_path.stat().st_mtime_ns, json.dumps(settings, sort_keys=True))
    if _RENDERER.get("key") == key:
        return _RENDERER["renderer"], False
    _RENDERER.clear()
    appearance, normal_map = run_appearance(run, settings["texture_size"])
    renderer = FrameRenderer(
        run.body,
        appearance,
        settings["texture_size"],
        tuple(settings["resolution"]),
        settings["spp"],
        settings["lights"],
        tuple(settings["view"]),
        Volumetric(**settings["volumetric"]) if settings["volumetric"] else None,
        quality=settings["quality"],
        normal_map=normal_map,
        micro_normal=MicroNormal(**settings["micro_normal"]),
    )
    _RENDERER.update(key=key, renderer=renderer)
    return renderer, True


def _render_chunk(run_dir: str, outputs: list[dict], settings: dict) -> list[dict]:
    """Worker task: render ``outputs`` (manifest entries) of the run into ``RUN/renders``."""
    from decaysim.core.backend import mitsuba
    from decaysim.render.scene import write_frame

    mitsuba(settings["variant"])
    run = RunFolder.open(run_dir)
    records = []
    for output in outputs:
        started = time.perf_counter()
        renderer, loaded = _renderer(run, settings)
        image = renderer.render(run.frame_inputs(output), seed=output["step"])
        exr, png = write_frame(image, run.render_stem(output["step"]))
        records.append(
            {
                "step": output["step"],
                "time_s": float(output["time_s"]),
                "time_h": float(output["time_s"]) / 3600.0,
                "png": str(png.relative_to(run_dir)),
                "exr": str(exr.relative_to(run_dir)),
                "worker": _worker_address(),
                "scene_loaded": loaded,
                "seconds": time.perf_counter() - started,
            }
        )
    return records


def render_distributed(
    run_dir: str | Path,
    *,
    frames: list[int] | None = None,
    spp: int = 64,
    resolution=(800, 600),
    lights: str = "studio",
    variant: str = "llvm_ad_rgb",
    scheduler: str | None = None,
    workers: int = 2,
    retries: int = 2,
    chunk_size: int = 1,
    view=(0.35, -1.0, 0.45),
    volumetric=None,
    quality: str = "film",
    micro_normal=None,
) -> dict:
    """Render stored output steps of a run as dask tasks, as :func:`render_run` renders them.

    Args:
        run_dir: output folder of ``decaysim run`` (absolute, on a shared filesystem, for a
            real cluster).
        frames: output steps to render (default: all stored steps), rendered in step order.
        spp: samples per pixel; resolution: (width, height) [pixels]; lights: ``studio`` or
            ``overcast``; variant: Mitsuba variant each worker selects; view: direction from the
            body to the camera, volumetric: :class:`~decaysim.render.Volumetric` settings or
            None, quality: ``film`` or ``preview`` (as in
            :func:`decaysim.pipeline.pictures.render_run`); micro_normal: the skin's
            :class:`~decaysim.optics.appearance.micro_normal.MicroNormal` (None: the run's
            scenario's ``[render]`` settings).
        scheduler: ``tcp://host:port`` of a running cluster; None: a LocalCluster of
            ``workers`` single-threaded processes for this call.
        retries: how often a failed task (exception) is re-run, each independently of the
            others; tasks on a worker that dies are rescheduled by dask anyway.
        chunk_size: frames per task (1: every frame is retried on its own). A worker keeps its
            loaded scene between tasks, so consecutive frames on a worker never reload it.

    Each frame is rendered with seed = its output step and the inputs and settings
    :func:`render_run` uses, so the worker, the chunking and retries do not enter the image:
    the frames are bitwise those of :func:`render_run` (scenes load through
    :func:`decaysim.render.scene.load_scene`, without object merging or parallel loading, so a
    render is bitwise reproducible from one process to the next). Writes
    ``renders/step_NNNNNN.exr`` (beauty + AOVs) and ``.png`` into the run folder plus
    ``renders/manifest.json``; returns that manifest: settings, and per frame (in step order)
    its index, step, time [s, h], EXR and PNG paths (relative to the run folder), the worker's
    address, whether it loaded the scene, and render-and-write time [s] (the scene load
    included where it loaded it).
    """
    from decaysim.pipeline.pictures import run_micro_normal

    run = RunFolder.open(Path(run_dir).resolve())
    run_dir = run.path
    chosen = run.select(frames=frames)
    if chunk_size < 1:
        raise ValueError(f"chunk_size = {chunk_size}: need at least 1 frame per task")
    settings = {
        "spp": int(spp),
        "resolution": [int(v) for v in resolution],
        "lights": lights,
        "variant": variant,
        "view": [float(v) for v in view],
        "volumetric": dataclasses.asdict(volumetric) if volumetric else None,
        "quality": quality,
        "texture_size": run.texture_size(chosen[0]),
        "micro_normal": dataclasses.asdict(micro_normal or run_micro_normal(run)),
    }
    chunks = [chosen[i : i + chunk_size] for i in range(0, len(chosen), chunk_size)]
    started = time.perf_counter()
    with dask_client(scheduler, workers) as client:
        futures = [
            client.submit(
                _render_chunk,
                str(run_dir),
                chunk,
                settings,
                retries=retries,
                key=f"decaysim-render-{run_dir.name}-{chunk[0]['step']}-{os.urandom(4).hex()}",
            )
            for chunk in chunks
        ]
        records = [r for chunk in client.gather(futures) for r in chunk]
    records.sort(key=lambda r: r["step"])
    result = {
        "run": str(run_dir),
        "scheduler": scheduler or "local",
        "settings": settings,
        "retries": retries,
        "chunk_size": chunk_size,
        "total_seconds": time.perf_counter() - started,
        "frames": [{"frame": i, **r} for i, r in enumerate(records)],
    }
    run.write_renders_manifest(result)
    return result


# ---------------------------------------------------------------------------- sweeps
def toml_text(data: dict) -> str:
    """``data`` (TOML's types but dates: tables, arrays, str, int, float, bool) as TOML text;
    ``tomllib.loads`` gives ``data`` back."""

    def key(k: str) -> str:
        return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else string(k)

    def string(s: str) -> str:
        return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)  # Python's float repr (1e-05, inf, nan) is TOML
        if isinstance(v, str):
            return string(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{key(k)} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(f"cannot write {v!r} ({type(v).__name__}) as TOML")

    def table_array(v) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    def table(data: dict, name: list[str], lines: list[str]) -> None:
        lines += [
            f"{key(k)} = {value(v)}"
            for k, v in data.items()
            if not isinstance(v, dict) and not table_array(v)
        ]
        for k, v in data.items():
            path = ".".join([*name, key(k)])
            if isinstance(v, dict):
                lines += ["", f"[{path}]"]
                table(v, [*name, key(k)], lines)
            elif table_array(v):
                for item in v:
                    lines += ["", f"[[{path}]]"]
                    table(item, [*name, key(k)], lines)

    lines: list[str] = []
    table(data, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def parse_value(text: str):
    """One ``--param`` value: TOML syntax (``1e-3``, ``true``, ``"text"``, ``[1, 0, 0]``); a bare
    word that is not TOML (``head``) is taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_param(text: str) -> tuple[str, list]:
    """``KEY=V1,V2,...`` -> (KEY, [values]); commas inside ``[...]``, ``{...}`` or quotes do not
    split (``body.orientation_axis=[1,0,0],[0,1,0]`` has two values)."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not key or not rest.strip():
        raise ConfigError(
            f"--param {text!r}: expected KEY=V1,V2,... (e.g. "
            "phase.0.params.sedimentation_velocity=2e-5,5e-5)"
        )
    values, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(rest + ","):
        if quote:
            quote = "" if ch == quote and rest[i - 1] != "\\" else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            item = rest[start:i].strip()
            if not item:
                raise ConfigError(f"--param {text!r}: empty value")
            values.append(parse_value(item))
            start = i + 1
    return key, values


def set_key(data: dict, key: str, value) -> None:
    """Set ``value`` at the dotted key path ``key`` of a TOML document (in place).

    Key paths: names separated by dots, an integer indexing an array from 0 —
    ``output.every_steps``, ``phase.0.dt_s``, ``phase.1.params.moisture.diffusivity``,
    ``event.0.axis.2``. Missing tables on the way are created (``phase.0.params`` need not be in the
    file); whether the key is allowed is for the scenario schema to say.
    """
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(
            f"--param {key}: empty name in the key path (names are separated by single dots)"
        )
    node = data
    for i, part in enumerate(parts):
        where = ".".join(parts[:i]) or "the top level"
        last = i == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(
                    f"--param {key}: {where} is an array of {len(node)}; "
                    f"'{part}' must be an index in 0..{len(node) - 1}"
                )
            part = int(part)
        elif isinstance(node, dict):
            if not last and part not in node:
                if parts[i + 1].isdigit():
                    raise ConfigError(
                        f"--param {key}: {'.'.join(parts[: i + 1])} is not in the "
                        "scenario, so it has no entry to index"
                    )
                node[part] = {}
        else:
            raise ConfigError(f"--param {key}: {where} = {node!r} is a value, not a table or array")
        if last:
            node[part] = value
        else:
            node = node[part]


def _variant_document(base: dict, scene_dir: Path, assignment: dict) -> dict:
    data = copy.deepcopy(base)
    for key, value in assignment.items():
        set_key(data, key, value)
    body = data.get("body")
    if isinstance(body, dict):  # mesh paths stay valid in the variant's folder
        for name in ("skin", "flesh"):
            if isinstance(body.get(name), str) and body[name]:
                body[name] = str((scene_dir / body[name]).resolve())
        if isinstance(body.get("bones"), list):
            body["bones"] = [
                str((scene_dir / b).resolve()) if isinstance(b, str) else b for b in body["bones"]
            ]
    return data


def _run_variant(scene_toml: str, folder: str, until_h: float | None) -> dict:
    """Worker task: run one variant (resuming its own checkpoint if a retry finds one)."""
    from decaysim.pipeline.scenario import Scenario, run_scenario

    started = time.perf_counter()
    manifest = run_scenario(
        Scenario.load(scene_toml), folder, resume=True, until_h=until_h, show_progress=False
    )
    return {
        "completed_steps": manifest["completed_steps"],
        "total_steps": manifest["total_steps"],
        "outputs": len(manifest["outputs"]),
        "worker": _worker_address(),
        "seconds": time.perf_counter() - started,
    }


def sweep(
    scene_path: str | Path,
    params: dict[str, list],
    out_dir: str | Path,
    *,
    scheduler: str | None = None,
    workers: int = 2,
    until_h: float | None = None,
    retries: int = 1,
) -> dict:
    """Run the variants of a scenario over a grid of parameter values as dask tasks.

    Args:
        scene_path: the scenario TOML.
        params: dotted key path (see :func:`set_key`) -> values; the variants are the Cartesian
            product in the given order, the last key varying fastest.
        out_dir: the sweep folder (absolute, on a shared filesystem, for a real cluster).
        scheduler, workers: as for :func:`render_distributed`.
        until_h: stop every variant at this simulated time [h] (default: the scenario's end).
        retries: re-runs of a failed variant; a re-run continues from the variant's checkpoint.

    Every variant is validated as a scenario first (a bad key or value is a
    :class:`ConfigError` naming the variant's assignment and the key path, and nothing is
    written). Variant ``i`` is written to ``out_dir/variant_NNN/scenario.toml`` and run there
    with :func:`decaysim.scenario.run_scenario`. Returns the contents of ``out_dir/sweep.json``:
    scene, grid, until_h, and per variant its index, parameter values, folder, completed and
    total steps, number of output steps, worker and wall time [s].
    """
    from decaysim.io.atomic import atomic_write_json
    from decaysim.pipeline.scenario import Scenario

    scene_path, out_dir = Path(scene_path).resolve(), Path(out_dir).resolve()
    if not params or not all(params.values()):
        raise ConfigError("a sweep needs at least one --param with at least one value")
    Scenario.load(scene_path)  # the base scenario must be valid itself (clear errors)
    base = tomllib.loads(scene_path.read_text(encoding="utf-8"))
    keys = list(params)
    assignments = [dict(zip(keys, values)) for values in itertools.product(*params.values())]
    documents = []
    with tempfile.TemporaryDirectory() as scratch:
        trial = Path(scratch) / scene_path.name
        for i, assignment in enumerate(assignments):
            what = ", ".join(f"{k}={v!r}" for k, v in assignment.items())
            document = _variant_document(base, scene_path.parent, assignment)
            trial.write_text(toml_text(document), encoding="utf-8")
            try:
                Scenario.load(trial)
            except ConfigError as exc:
                message = str(exc).removeprefix(f"{trial}: ")
                raise ConfigError(f"{scene_path}, variant {i} ({what}): {message}") from None
            documents.append(document)
    folders = [out_dir / f"variant_{i:03d}" for i in range(len(assignments))]
    taken = [run.checkpoint_path for run in map(RunFolder, folders) if run.has_checkpoint]
    if taken:
        raise ConfigError(
            f"{out_dir}: holds a sweep already ({taken[0].relative_to(out_dir)}); "
            "choose another output folder"
        )
    for folder, document in zip(folders, documents):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "scenario.toml").write_text(toml_text(document), encoding="utf-8")
    started = time.perf_counter()
    with dask_client(scheduler, workers) as client:
        futures = [
            client.submit(
                _run_variant,
                str(folder / "scenario.toml"),
                str(folder),
                until_h,
                retries=retries,
                key=f"decaysim-sweep-{folder.name}-{os.urandom(4).hex()}",
            )
            for folder in folders
        ]
        results = client.gather(futures)
    summary = {
        "scene": str(scene_path),
        "params": params,
        "until_h": until_h,
        "total_seconds": time.perf_counter() - started,
        "variants": [
            {"variant": i, "params": assignment, "folder": folder.name, **result}
            for i, (assignment, folder, result) in enumerate(zip(assignments, folders, results))
        ],
    }
    atomic_write_json(out_dir / "sweep.json", summary)
    return summary
