"""Scenario files: validation errors, shipped scenes, outputs, kill-and-resume equality."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import SHORT_SCENARIO as SHORT
from conftest import ellipsoid

from decaysim.core.body import BodyState, LayeredBody
from decaysim.core.config import ConfigError
from decaysim.io.files import CheckpointError, load_checkpoint, read_exr, save_checkpoint
from decaysim.pipeline.scenario import Scenario, run_scenario

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def write(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


BAD = {
    "unknown top-level key": (SHORT + "\ncolour = 3\n", r"colour: unknown key; allowed keys here"),
    "unknown nested key": (
        SHORT.replace('preset = "test"', 'preset = "test"\nsize = 2'),
        r"body.size: unknown key",
    ),
    "wrong type": (
        SHORT.replace("duration_h = 1.0", 'duration_h = "long"'),
        r"phase\[0\].duration_h = 'long': not a number",
    ),
    "out of range": (
        SHORT.replace("dt_s = 20.0", "dt_s = -5.0"),
        r"phase\[0\].dt_s = -5.0: out of range; allowed: float in \[0.001",
    ),
    "unknown choice": (
        SHORT.replace('asset = "arm"', 'asset = "leg"'),
        r"body.asset = 'leg': unknown choice; allowed: one of 'arm'",
    ),
    "missing required": (SHORT.replace('process = "livor"\n', ""), r"phase\[0\].process: missing"),
    "vector length": (
        SHORT.replace("axis = [1.0, 0.0, 0.0]", "axis = [1.0, 0.0]"),
        r"event\[0\].axis = \[1.0, 0.0\]: has 2 entries",
    ),
    "not TOML": ("name = [unclosed", r"not valid TOML"),
    "no phase": ('name = "x"\n', r"phase: needs at least 1 \[\[phase\]\]"),
    "event after end": (
        SHORT.replace("at_h = 0.5", "at_h = 5.0"),
        r"event\[0\].at_h = 5.0: after the last phase",
    ),
    "solver parameter range": (
        SHORT.replace("dt_s = 20.0", "dt_s = 20.0\n[phase.params]\nhaematocrit = 3.0"),
        r"phase\[0\].params: haematocrit = 3.0? is outside the allowed range",
    ),
    "unknown solver parameter": (
        SHORT.replace("dt_s = 20.0", "dt_s = 20.0\n[phase.params]\nspeed = 1"),
        r"phase\[0\].params.speed: unknown parameter of LivorParams",
    ),
    "zero orientation axis": (
        SHORT.replace('preset = "test"', 'preset = "test"\norientation_axis = [0.0, 0.0, 0.0]'),
        r"body.orientation_axis = \[0, 0, 0\]: has no direction",
    ),
    "zero turn axis": (
        SHORT.replace("axis = [1.0, 0.0, 0.0]", "axis = [0.0, 0.0, 0.0]"),
        r"event\[0\].axis = \[0, 0, 0\]: a turn needs a direction",
    ),
    "phase shorter than its step": (
        SHORT.replace("duration_h = 1.0", "duration_h = 0.001").replace("at_h = 0.5", "at_h = 0.0"),
        r"phase\[0\].duration_h = 0.001: not a whole number of time steps dt_s = 20.0 s",
    ),
    "phase not a multiple of its step": (
        SHORT.replace("duration_h = 1.0", "duration_h = 1.001"),
        r"phase\[0\].duration_h = 1.001: not a whole number of time steps",
    ),
    "missing mesh file": (
        SHORT.replace('asset = "arm"', 'skin = "nowhere.obj"\nedge_length_m = 0.01'),
        r"body.skin = 'nowhere.obj': no such file",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenarios_are_clear_errors_and_write_nothing(case, tmp_path):
    text, message = BAD[case]
    path = write(tmp_path, text)
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=message) as info:
        run_scenario(Scenario.load(path), out, show_progress=False)
    assert str(path) in str(info.value)
    assert not out.exists()


@pytest.mark.parametrize("scene", sorted(p.name for p in SCENES.glob("*.toml")))
def test_shipped_scenes_run_and_outputs_open(scene, tmp_path, arm_body):
    scenario = Scenario.load(SCENES / scene)
    phases = scenario.config["phase"]
    # Into the last phase: every process of the scene takes two steps.
    until_h = sum(p["duration_h"] for p in phases[:-1]) + 2 * phases[-1]["dt_s"] / 3600
    manifest = run_scenario(scenario, tmp_path, until_h=until_h, show_progress=False)
    assert manifest["completed_steps"] > 0
    last = manifest["outputs"][-1]
    from plyfile import PlyData

    ply = PlyData.read(tmp_path / last["files"][0])
    vertex = ply["vertex"].data
    body = LayeredBody.load(tmp_path / "body.npz")
    assert len(vertex) == len(body.skin.vertices) and ply["face"].count == len(body.skin.faces)
    positions = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1)
    assert np.isfinite(positions).all()
    process = phases[-1]["process"]
    if process == "weathering":
        atlas = read_exr(tmp_path / last["files"][-1], layer="atlas")
        assert set(atlas) == set(phases[-1]["params"]["atlas"]["channels"])
        assert all(np.isfinite(v).all() and v.min() >= 0 for v in atlas.values())
        assert sum(v.sum() for v in atlas.values()) > 0
        return
    textures = read_exr(tmp_path / last["files"][2], layer="fields")
    expected = {
        "livor": {"haemoglobin_saturation", "oxygen_saturation", "fixed_fraction"},
        "mummification": {"moisture"},
    }[process]
    assert expected <= textures.keys() and expected <= set(vertex.dtype.names)
    for name in expected:
        assert (
            np.isfinite(textures[name]).all()
            and 0 <= textures[name].min()
            and textures[name].max() <= 1
        )
    assert (
        json.loads((tmp_path / "manifest.json").read_text())["scenario_hash"]
        == manifest["scenario_hash"]
    )


def final_state(folder):
    with np.load(folder / "checkpoint.npz") as data:
        return {k: data[k] for k in data.files if k != "checkpoint_meta"}


def test_kill_and_resume_is_bitwise_identical(tmp_path, arm_body):
    scene = write(tmp_path, SHORT)
    reference = tmp_path / "reference"
    run_scenario(Scenario.load(scene), reference, show_progress=False)

    killed = tmp_path / "killed"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    process = subprocess.Popen(
        [sys.executable, "-m", "decaysim.cli", "run", str(scene), "--out", str(killed)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while (
        not (killed / "checkpoint.npz").exists()
        and time.time() < deadline
        and process.poll() is None
    ):
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert (killed / "checkpoint.npz").exists()
    _, step = load_checkpoint(killed / "checkpoint.npz", Scenario.load(scene).text_hash)
    manifest = run_scenario(Scenario.load(scene), killed, resume=True, show_progress=False)
    assert manifest["completed_steps"] == 180
    a, b = final_state(reference), final_state(killed)
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert 0 < step < 180  # the kill came before the end: the resume path ran


def test_corrupted_and_foreign_checkpoints_are_refused(tmp_path, blob_body):
    path = tmp_path / "checkpoint.npz"
    save_checkpoint(path, BodyState.at_rest(blob_body), 5, "aaaa")
    with pytest.raises(CheckpointError, match="written for another scenario"):
        load_checkpoint(path, "bbbb")
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="corrupted or not a decaysim checkpoint"):
        load_checkpoint(path, "aaaa")


def test_existing_run_needs_resume(tmp_path):
    scene = write(
        tmp_path,
        SHORT.replace("duration_h = 1.0", "duration_h = 0.2").replace("at_h = 0.5", "at_h = 0.1"),
    )
    run_scenario(Scenario.load(scene), tmp_path / "out", show_progress=False)
    with pytest.raises(ConfigError, match="holds a run already"):
        run_scenario(Scenario.load(scene), tmp_path / "out", show_progress=False)


def short_scene(tmp_path):
    return write(
        tmp_path,
        SHORT.replace("duration_h = 1.0", "duration_h = 0.2").replace("at_h = 0.5", "at_h = 0.1"),
    )


def test_a_second_writer_is_refused(tmp_path):
    from decaysim.io.run_folder import RunFolder, RunFolderBusy

    scene = short_scene(tmp_path)
    with RunFolder(tmp_path / "out").writing():  # another run holds the folder
        with pytest.raises(RunFolderBusy, match=r"another decaysim run \(pid \d+\) is writing"):
            run_scenario(Scenario.load(scene), tmp_path / "out", show_progress=False)
        done = subprocess.run(
            [sys.executable, "-m", "decaysim.cli", "run", str(scene), "--out", tmp_path / "out"],
            capture_output=True,
            text=True,
        )
        assert done.returncode == 2 and "is writing into this folder" in done.stderr
        assert "Traceback" not in done.stderr
    assert not (tmp_path / "out" / "checkpoint.npz").exists()
    run_scenario(Scenario.load(scene), tmp_path / "out", show_progress=False)  # free again


def test_resume_uses_the_runs_own_body_and_clears_temporaries(tmp_path, monkeypatch):
    """Resume continues on body.npz (no new tet mesh: fTetWild differs run to run, and the mesh
    cache may be gone) and removes the temporaries of a killed write."""
    scene = short_scene(tmp_path)
    reference = run_scenario(Scenario.load(scene), tmp_path / "reference", show_progress=False)
    out = tmp_path / "out"
    run_scenario(Scenario.load(scene), out, until_h=0.1, show_progress=False)
    stale = out / "step_000036.plyk2j3h4.tmp"
    stale.write_bytes(b"half a file")

    def no_meshing(self):
        raise AssertionError("resume built a new body")

    monkeypatch.setattr(Scenario, "build_body", no_meshing)
    resumed = run_scenario(Scenario.load(scene), out, resume=True, show_progress=False)
    assert not stale.exists() and not list(out.glob("*.tmp"))
    assert resumed["completed_steps"] == reference["completed_steps"] == 36
    assert [o for o in resumed["outputs"] if o["step"] == 36] == reference["outputs"]
    a, b = final_state(tmp_path / "reference"), final_state(out)
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_a_kill_between_manifest_and_checkpoint_loses_no_outputs(tmp_path, monkeypatch):
    """The manifest is written before the checkpoint: a crash between the two leaves an older
    checkpoint, and the resumed run lists every output step, as an uninterrupted run does."""
    from decaysim.io.run_folder import RunFolder

    scene = short_scene(tmp_path)
    reference = run_scenario(Scenario.load(scene), tmp_path / "reference", show_progress=False)
    save = RunFolder.save_checkpoint
    calls = []

    def crash_on_the_second(self, state, step, scenario_hash):
        calls.append(step)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed right after the manifest of this step
        save(self, state, step, scenario_hash)

    monkeypatch.setattr(RunFolder, "save_checkpoint", crash_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        run_scenario(Scenario.load(scene), tmp_path / "out", show_progress=False)
    monkeypatch.setattr(RunFolder, "save_checkpoint", save)
    resumed = run_scenario(Scenario.load(scene), tmp_path / "out", resume=True, show_progress=False)
    assert [o["step"] for o in resumed["outputs"]] == [o["step"] for o in reference["outputs"]]
    assert resumed["outputs"] == reference["outputs"]


@pytest.mark.parametrize("until", ["-1", "nan", "inf", "soon"])
def test_until_must_be_a_time(tmp_path, until):
    scene = short_scene(tmp_path)
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "decaysim.cli",
            "run",
            str(scene),
            "--out",
            str(tmp_path / "out"),
            "--until",
            until,
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "--until" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


def test_large_textures_are_announced(tmp_path, capsys):
    from decaysim.pipeline.scenario import _warn_texture_size

    scenario = Scenario.load(short_scene(tmp_path))
    _warn_texture_size(scenario, 8192)
    assert "8192 writes about 1611 MB" in capsys.readouterr().err
    _warn_texture_size(scenario, 256)  # the control: a normal size says nothing
    assert capsys.readouterr().err == ""


def test_ctrl_c_says_how_to_resume(tmp_path):
    scene = write(tmp_path, SHORT)
    out = tmp_path / "out"
    process = subprocess.Popen(
        [sys.executable, "-m", "decaysim.cli", "run", str(scene), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        # Ctrl-C as in a terminal's foreground job: a shell starts background jobs (a CI script
        # run with `&`) with SIGINT ignored, which Python and this child would inherit
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 120
    while (
        not (out / "checkpoint.npz").exists() and time.time() < deadline and process.poll() is None
    ):
        time.sleep(0.01)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    assert "interrupted; resume with `decaysim run" in err and "--resume`" in err
    assert "Traceback" not in err
    step = int(err.split("checkpoint at step ")[1].split(")")[0])
    assert 0 < step < 180
    resumed = run_scenario(Scenario.load(scene), out, resume=True, show_progress=False)
    assert resumed["completed_steps"] == 180


def test_an_output_folder_that_cannot_be_written_is_refused_before_work(tmp_path):
    scene = short_scene(tmp_path)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    done = subprocess.run(
        [sys.executable, "-m", "decaysim.cli", "run", str(scene), "--out", blocker / "out"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "cannot write the run folder here" in done.stderr
    assert "Traceback" not in done.stderr


def test_mesh_paths_outside_the_scenario_folder_need_allow_outside(tmp_path):
    from decaysim.geometry.surface import save_obj

    save_obj(ellipsoid((0.04, 0.04, 0.12)), tmp_path / "skin.obj")
    (tmp_path / "scenes").mkdir()
    text = SHORT.replace('asset = "arm"', 'skin = "../skin.obj"\nedge_length_m = 0.02')
    scene = write(tmp_path / "scenes", text)
    with pytest.raises(ConfigError, match=r"body.skin = '../skin.obj': outside the scenario"):
        Scenario.load(scene)
    assert Scenario.load(scene, allow_outside=True).config["body"]["skin"] == "../skin.obj"
    inside = write(tmp_path, text.replace("../skin.obj", "skin.obj"), name="inside.toml")
    assert Scenario.load(inside).config["body"]["skin"] == "skin.obj"  # the control


@pytest.mark.parametrize("process", ["livor", "mummification"])
def test_phase_steps_are_refused_where_the_solvers_refuse_them(process, tmp_path, blob_body):
    """Scenario.load enforces each solver's own ``dt_range`` (the range its ``step`` checks),
    naming phase[0].dt_s, before anything is built; the solvers refuse the same values."""
    from decaysim.core.conditions import Conditions
    from decaysim.pipeline.scenario import PROCESSES, dt_ranges

    ranges = dt_ranges(process)
    assert ranges  # both processes limit their steps
    high = min(r[1] for r in ranges.values())
    tightest = min(ranges, key=lambda name: ranges[name][1])
    low = max(r[0] for r in ranges.values())

    def text(dt):
        steps = 4
        return (
            f'[body]\nasset = "arm"\n[[phase]]\nprocess = "{process}"\n'
            f"duration_h = {steps * dt / 3600!r}\ndt_s = {dt!r}\n"
        )

    assert Scenario.load(write(tmp_path, text(high))).config["phase"][0]["dt_s"] == high
    with pytest.raises(ConfigError, match=rf"phase\[0\].dt_s = {1.5 * high!r} is outside .*"
                       rf"\(the step of {tightest}\)"):  # fmt: skip
        Scenario.load(write(tmp_path, text(1.5 * high)))
    if low > 0:
        with pytest.raises(ConfigError, match=r"phase\[0\].dt_s = .* is outside"):
            Scenario.load(write(tmp_path, text(0.5 * low)))
    module, name, *_ = next(e for e in PROCESSES[process] if e[1] == tightest)
    import importlib

    solver = getattr(importlib.import_module(module), name)(blob_body)
    solver.set_conditions(Conditions())
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    with pytest.raises(ValueError, match=r"dt = .* is outside"):  # the solver agrees
        solver.step(state, 1.5 * high)
