"""Property: random valid scenarios on the tiny body (test_faults) run to their end with every
stored value finite and without a single warning (a NaN that only warns would pass as exit 0).

A seeded generator draws 50 scenarios: one or two phases (livor, mummification) with steps
log-uniform in each solver's ``dt_range``, 1-3 steps each, a random orientation and gravity,
random turn/press/release/lay_on_surface/lift events and output cadences.
"""

import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_faults import tiny_scene

from decaysim.pipeline.scenario import Scenario, dt_ranges, run_scenario

CASES = 50
# [s] step ranges drawn from: inside each process's solver dt_range (tested to agree with it)
STEP_RANGES = {"livor": (0.01, 60.0), "mummification": (600.0, 30 * 86400.0)}


def vector(rng, scale=1.0) -> str:
    v = rng.normal(size=3)
    return "[" + ", ".join(f"{x * scale:.6g}" for x in v) + "]"


def random_scenario(seed: int) -> str:
    rng = np.random.default_rng(seed)
    processes = ["livor"] if rng.random() < 0.5 else ["livor", "mummification"]
    if rng.random() < 0.25:
        processes = ["mummification"]
    lines = [
        f'name = "property-{seed}"',
        "[body]",
        'skin = "tiny.obj"',
        "edge_length_m = 0.015",
        f"orientation_axis = {vector(rng)}",
        f"orientation_deg = {rng.uniform(-360, 360):.6g}",
        "[environment]",
        f"gravity = {vector(rng, 9.81)}",
    ]
    total_steps, total_h = 0, 0.0
    for process in processes:
        low, high = STEP_RANGES[process]
        dt = float(f"{np.exp(rng.uniform(np.log(low), np.log(high))):.4g}")
        steps = int(rng.integers(1, 4))
        lines += ["[[phase]]", f'process = "{process}"', f"duration_h = {steps * dt / 3600!r}"]
        lines += [f"dt_s = {dt!r}"]
        total_steps += steps
        total_h += steps * dt / 3600
    for _ in range(rng.integers(0, 4)):
        action = rng.choice(["turn", "press", "release", "lay_on_surface", "lift"])
        lines += ["[[event]]", f"at_h = {rng.uniform(0, total_h)!r}", f'action = "{action}"']
        if action == "turn":
            lines += [f"axis = {vector(rng)}", f"angle_deg = {rng.uniform(-360, 360):.6g}"]
        if action == "press":
            lines += [f"position = {vector(rng, 0.03)}", f"direction = {vector(rng)}"]
            lines += [f"radius_m = {rng.uniform(0.002, 0.02):.4g}"]
            lines += [f"depth_m = {rng.uniform(0.0, 0.01):.4g}"]
    lines += [
        "[output]",
        f"every_steps = {rng.integers(1, total_steps + 1)}",
        f"checkpoint_every_steps = {rng.integers(1, total_steps + 1)}",
        "texture_resolution = 16",
    ]
    return "\n".join(lines) + "\n"


def test_the_step_ranges_drawn_from_lie_in_the_solvers_ranges():
    for process, (low, high) in STEP_RANGES.items():
        for r_low, r_high, _, inclusive in dt_ranges(process).values():
            assert (low >= r_low if inclusive else low > r_low) and high <= r_high, process


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """The tiny body's inputs in a folder in memory where there is one (test_faults.fast_tmp);
    every scenario runs on the one body built from them (they all name the same meshes)."""
    shm = os.path.isdir("/dev/shm")
    folder = Path(tempfile.mkdtemp(dir="/dev/shm")) if shm else tmp_path_factory.mktemp("p")
    body = Scenario.load(tiny_scene(folder)).build_body()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Scenario, "build_body", lambda self: body)
        yield folder
    if shm:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.parametrize("seed", range(CASES))
def test_random_valid_scenarios_stay_finite_and_silent(seed, folder, capsys):
    path = folder / f"scene_{seed}.toml"
    path.write_text(random_scenario(seed))
    scenario = Scenario.load(path)
    out = folder / f"run_{seed}"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning (invalid value, overflow) fails
        manifest = run_scenario(scenario, out, show_progress=False)
    assert manifest["completed_steps"] == manifest["total_steps"] > 0
    assert capsys.readouterr().err == ""  # no warning printed either
    stored = [out / "checkpoint.npz", *(out / o["files"][1] for o in manifest["outputs"])]
    for npz in stored:
        with np.load(npz) as data:
            for key in data.files:
                value = data[key]
                if value.dtype.kind == "f":
                    assert np.isfinite(value).all(), (npz.name, key)
