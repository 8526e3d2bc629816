"""Frames and parameter sweeps as dask.distributed tasks: same images as the local path, sweeps
that run every variant, clear errors for bad sweep keys and values, no leaked processes."""

import json
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import SHORT_SCENARIO as SHORT

from decaysim.core.config import ConfigError  # noqa: E402
from decaysim.io.files import read_exr  # noqa: E402
from decaysim.pipeline.distributed import parse_param, render_distributed, sweep, toml_text  # noqa: E402
from decaysim.pipeline.scenario import Scenario, run_scenario  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"
RATE = "phase.0.params.sedimentation_velocity"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "short.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture(scope="module")
def run_dir(scene, arm_body):
    folder = scene.parent / "run"
    run_scenario(Scenario.load(scene), folder, show_progress=False)
    return folder


def assert_no_child_processes():
    """The cluster's processes are gone (multiprocessing's resource tracker, one per parent
    process for its lifetime, is not the cluster's)."""
    import psutil

    def children():
        return [
            p
            for p in psutil.Process().children(recursive=True)
            if "multiprocessing.resource_tracker" not in " ".join(p.cmdline())
        ]

    deadline = time.time() + 10
    while children() and time.time() < deadline:
        time.sleep(0.1)
    assert children() == []


def test_dask_frames_are_identical_to_local_frames(run_dir, tmp_path, monkeypatch):
    import shutil
    import subprocess
    import sys

    from PIL import Image

    # The local path as a user runs it: `decaysim render` in its own process, on a copy of the run.
    local_run = tmp_path / "local_run"
    shutil.copytree(run_dir, local_run)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "decaysim.cli",
            "render",
            str(local_run),
            "--spp",
            "4",
            "--res",
            "48x36",
            "--frames",
            "60",
            "180",
        ],
        check=True,
        capture_output=True,
    )
    local = local_run / "renders"
    cache_root = tmp_path / "drjit"  # inherited by the workers: their caches go below it
    monkeypatch.setenv("DRJIT_CACHE_DIR", str(cache_root))
    manifest = render_distributed(
        run_dir, frames=[60, 120, 180], spp=4, resolution=(48, 36), workers=2
    )
    assert_no_child_processes()

    assert manifest == json.loads((run_dir / "renders" / "manifest.json").read_text())
    frames = manifest["frames"]
    assert [(f["frame"], f["step"]) for f in frames] == [(0, 60), (1, 120), (2, 180)]
    assert [f["time_h"] for f in frames] == pytest.approx([1 / 3, 2 / 3, 1.0])
    # Same inputs, seed (the output step) and settings as the local path: bitwise the same
    # images, beauty and AOVs (a wrong frame, seed or setting changes nearly every skin pixel).
    for step in (60, 180):
        frame = next(f for f in frames if f["step"] == step)
        ours, theirs = read_exr(run_dir / frame["exr"]), read_exr(local / f"step_{step:06d}.exr")
        assert ours.keys() == theirs.keys() and len(ours) > 1  # beauty and AOVs
        differing = {k: float(np.abs(ours[k] - theirs[k]).max()) for k in ours}
        assert max(differing.values()) == 0.0, (step, differing)
        png = [
            np.asarray(Image.open(p))
            for p in (run_dir / frame["png"], local / f"step_{step:06d}.png")
        ]
        assert np.array_equal(png[0], png[1]), step
    # Each worker loaded the scene once and compiled its kernels into its own cache folder.
    workers = {f["worker"] for f in frames}
    assert sum(f["scene_loaded"] for f in frames) == len(workers)
    compiled = [d for d in cache_root.glob("worker-*") if any(d.glob("*.bin"))]
    assert len(compiled) == len(workers) and not any(cache_root.glob("*.bin"))


def haemoglobin_centroid_drop(folder: Path, step: int) -> float:
    """How far the haemoglobin-weighted centroid of the tet nodes has sunk along gravity [m]
    (the body is not turned before 0.5 h, so gravity is -z of the body frame)."""
    from decaysim.core.body import BodyState, LayeredBody
    from decaysim.solvers.livor import LivorSolver

    body = LayeredBody.load(folder / "body.npz")
    blood = LivorSolver.blood_fields  # mobile, fixed and dermal haemoglobin
    at_death = BodyState.at_rest(body)
    LivorSolver(body).initialise(at_death)
    rest = sum(getattr(at_death, name) for name in blood)
    with np.load(folder / f"step_{step:06d}_nodes.npz") as data:
        now = sum(data[name] for name in blood)
    z = body.tet_nodes[:, 2]
    return float(np.average(z, weights=rest) - np.average(z, weights=now))


def test_sweep_runs_every_variant_on_a_cluster_by_address(scene, run_dir, tmp_path, monkeypatch):
    from distributed import Client, LocalCluster

    monkeypatch.setenv("DRJIT_CACHE_DIR", str(tmp_path / "drjit"))
    out = tmp_path / "sweep"
    key, values = parse_param(f"{RATE}=2e-6,2e-5")
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        summary = sweep(scene, {key: values}, out, scheduler=cluster.scheduler_address, until_h=0.4)
        with Client(cluster) as client:
            caches = client.run(lambda: __import__("os").environ["DRJIT_CACHE_DIR"])
    assert_no_child_processes()
    assert sorted(caches.values()) == [
        str(tmp_path / "drjit" / "worker-0"),
        str(tmp_path / "drjit" / "worker-1"),
    ]

    assert summary == json.loads((out / "sweep.json").read_text())
    variants = summary["variants"]
    assert [(v["variant"], v["folder"], v["params"]) for v in variants] == [
        (0, "variant_000", {RATE: 2e-6}),
        (1, "variant_001", {RATE: 2e-5}),
    ]
    for v in variants:
        assert v["completed_steps"] == 72 and v["total_steps"] == 180 and v["outputs"] == 2
        written = tomllib.loads((out / v["folder"] / "scenario.toml").read_text())
        assert written["phase"][0]["params"]["sedimentation_velocity"] == v["params"][RATE]
        assert (
            json.loads((out / v["folder"] / "manifest.json").read_text())["completed_steps"] == 72
        )
    slow, fast = (haemoglobin_centroid_drop(out / v["folder"], 60) for v in variants)
    assert 0 < slow < fast  # faster transport pools more blood low down in the same 20 min


@pytest.mark.parametrize(
    "param, message",
    [
        (
            f"{RATE}=1e-5,5.0",
            rf"variant 1 \({RATE}=5.0\): phase\[0\].params: "
            r"sedimentation_velocity = 5.0 is outside",
        ),
        ("phase.0.params.speed=1", r"phase\[0\].params.speed: unknown parameter of LivorParams"),
        ("body.colour=red", r"body.colour: unknown key"),
        (
            "phase.2.dt_s=10",
            r"--param phase.2.dt_s: phase is an array of 1; '2' must be an index in 0..0",
        ),
        (
            "output.every_steps.3=1",
            r"--param output.every_steps.3: output.every_steps = 60 is a value",
        ),
        ("phase..dt_s=1", r"--param phase..dt_s: empty name"),
        ("output.every_steps=", r"expected KEY=V1,V2"),
    ],
)
def test_bad_sweep_keys_and_values_are_clear_errors_before_anything_runs(
    scene, tmp_path, param, message
):
    out = tmp_path / "sweep"
    with pytest.raises(ConfigError, match=message):
        sweep(scene, dict([parse_param(param)]), out)
    assert not out.exists()


def test_param_values_and_toml_round_trip():
    assert parse_param(f"{RATE}=1e-3, 2e-3") == (RATE, [1e-3, 2e-3])
    assert parse_param("body.asset=arm,head") == ("body.asset", ["arm", "head"])
    assert parse_param("event.0.axis=[1, 0, 0],[0,1,0]") == ("event.0.axis", [[1, 0, 0], [0, 1, 0]])
    assert parse_param('name="a,b",c') == ("name", ["a,b", "c"])
    tricky = {
        "name": 'say "hi"\n\tok',
        "weird key": {"x.y": [1.5e-5, -2, True]},
        "flag": False,
        "phase": [
            {"process": "livor", "params": {"inner": {"rate": 1e16}}, "list": [{"a": 1}, [2, 3]]},
            {"process": "mummification", "params": {}},
        ],
    }
    assert tomllib.loads(toml_text(tricky)) == tricky
    for path in SCENES.glob("*.toml"):
        data = tomllib.loads(path.read_text())
        assert tomllib.loads(toml_text(data)) == data, path.name


def test_hand_closeup_and_dask_renders_use_the_bodys_texture_maps(run_dir, monkeypatch):
    """The backlit close-up and the dask workers build their renderer with the run's body
    appearance and normal map (run_appearance: the scenario's [body] maps), not the default
    skin."""
    import decaysim.pipeline.pictures as pictures
    import decaysim.render.scene as scene
    from decaysim.pipeline import distributed

    appearance, normal_map = object(), object()
    seen = []

    class Stop(Exception):
        pass

    def renderer(body, skin, *args, **kwargs):
        seen.append((skin, kwargs.get("normal_map")))
        raise Stop

    monkeypatch.setattr(pictures, "run_appearance", lambda run, size: (appearance, normal_map))
    monkeypatch.setattr(scene, "FrameRenderer", renderer)
    with pytest.raises(Stop):
        pictures.hand_closeup(run_dir, run_dir / "hand.png", resolution=(8, 6), spp=1)
    settings = {
        "texture_size": 16,
        "resolution": [8, 6],
        "spp": 1,
        "lights": "studio",
        "view": [0.0, -1.0, 0.0],
        "volumetric": None,
        "quality": "preview",
        "micro_normal": {"scale": 0.4, "strength": 0.15, "seed": 0, "footprint": 0.0},
    }
    monkeypatch.setattr(distributed, "_RENDERER", {})
    with pytest.raises(Stop):
        distributed._renderer(distributed.RunFolder.open(run_dir), settings)
    assert seen == [(appearance, normal_map)] * 2
