"""The benchmarks run on a small body and report what they say (speed targets live in
``decaysim bench``, never in tests)."""

import math

from decaysim.analysis.benchmarks.livor import bench_livor
from decaysim.analysis.benchmarks.mummify import bench_mummify


def test_mummify_benchmark_runs_every_solver(arm_body):
    result = bench_mummify(arm_body, steps=2, warmup_days=1.0)
    assert result["tet_nodes"] == arm_body.n_nodes and result["steps"] == 2
    for key in ("moisture_step_ms", "volume_step_ms", "skin_step_ms"):
        assert math.isfinite(result[key]) and result[key] > 0, key
    assert result["moisture_cg_iterations"] >= 1
    for count in {result["drjit_threads"], 1}:  # the thread side by side times every step
        for name in ("volume", "skin", "moisture_after_skin"):
            assert result[f"{name}_ms_threads_{count}"] > 0, (name, count)
            assert result[f"{name}_cpu_ms_threads_{count}"] > 0, (name, count)


def test_livor_benchmark_times_the_step_and_its_floor(arm_body):
    """The step is timed on the state after 6 h; the floor replays the sparse products the
    step performs: the sedimentation's Courant number and its two-product transfer."""
    result = bench_livor(arm_body, steps=50)
    assert result["nodes"] == arm_body.n_nodes
    assert result["state_time_h"] >= 6.0
    assert result["sparse_products"] >= 3
    assert result["step_ms"] > 0 and result["floor_ms"] > 0
    assert result["ratio_to_floor"] == result["step_ms"] / result["floor_ms"]


def test_weathering_benchmark_replays_the_passes_own_segments():
    """The floor casts the recorded segments again: as many, in as many launches, hitting the
    surface exactly where the pass had its contacts (the benchmark refuses to report otherwise);
    the gamma-ton side is the pass with deposits on."""
    from decaysim.analysis.benchmarks.weathering import bench_weathering

    result = bench_weathering(particles=1500, resolution=128, repeats=1, fine_levels=0)
    assert result["segments"] > result["particles"] and result["launches"] >= 2
    assert result["replayed_hits"] == result["contacts"] > 0
    assert result["deposits"] > 0 and result["deposit_s"] > 0
    assert result["replay_ratio"] == (
        result["gammaton_segments_per_s"] / result["replayed_segment_casts_per_s"]
    )
    assert result["gammaton_segments_per_s"] == result["segments"] / result["pass_s"]
    assert "ratio" not in result  # no comparison against unbounded rays


def test_bench_json_reports_a_benchmark_that_cannot_run(tmp_path, capsys, monkeypatch):
    """--json stays one machine-readable object on stdout, with a non-zero exit code: 2 for bad
    input (a missing body file), 1 for a failure while running; what a benchmark's libraries
    print while it runs goes to stderr."""
    import json

    import decaysim.analysis.benchmarks.weathering as weathering
    from decaysim.cli import main

    missing = tmp_path / "missing.npz"
    assert main(["bench", "livor", "--body", str(missing), "--json"]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "livor"
    assert out["error_type"] == "FileNotFoundError" and "missing.npz" in out["error"]

    def broken(**_):
        raise RuntimeError("Embree failed")

    monkeypatch.setattr(weathering, "bench_weathering", broken)
    assert main(["bench", "weathering", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out == {
        "benchmark": "weathering",
        "error": "Embree failed",
        "error_type": "RuntimeError",
    }

    def chatty(**_):  # as Warp prints its initialisation when Newton is imported
        print("Warp 1.20.1 initialized:")
        return {"deposits_per_s": 1.0}

    monkeypatch.setattr(weathering, "bench_weathering", chatty)
    assert main(["bench", "weathering", "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out) == {"deposits_per_s": 1.0}
    assert "Warp 1.20.1 initialized:" in captured.err


def test_cycles_keys_are_null_naming_the_extra_without_bpy(arm_body, tmp_path, monkeypatch):
    """Where ``bpy`` cannot be imported (a stub first on the child's path that raises as a
    missing module does) the Cycles keys of ``bench render`` are null and ``cycles_skipped``
    names the extra; the extra stays out of ``all`` (the test install must not pull Blender)."""
    import os
    import tomllib
    from pathlib import Path

    from decaysim.analysis.benchmarks.cycles import KEYS, bench_cycles
    from decaysim.analysis.benchmarks.render import _textures
    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.render.scene import FrameRenderer

    (tmp_path / "bpy.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'bpy'\", name='bpy')\n"
    )
    path = os.pathsep.join(p for p in (str(tmp_path), os.environ.get("PYTHONPATH")) if p)
    monkeypatch.setenv("PYTHONPATH", path)
    monkeypatch.delenv("DECAYSIM_BPY_PYTHON", raising=False)
    textures = _textures(arm_body, 16)
    renderer = FrameRenderer(arm_body, SkinAppearance(), 16, (32, 18), 1, quality="film")
    result = bench_cycles(renderer, textures, spp=1, threads=1, film_cost_ratio=1.5)
    assert set(KEYS) <= set(result)
    assert all(result[key] is None for key in KEYS)
    assert "[cycles]" in result["cycles_skipped"] and "bpy" in result["cycles_skipped"]

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    extras = project["project"]["optional-dependencies"]
    assert any(d.startswith("bpy") for d in extras["cycles"])
    assert "cycles" not in extras["all"][0] and "cycles" not in " ".join(extras["test"])


def test_mitsuba_camera_and_lights_map_to_blender():
    """A Blender camera built from the Mitsuba sensor (x and z axes negated, horizontal fov)
    sees the points along Mitsuba's camera rays at the film positions those rays were sampled
    for; it looks at the target; the studio's area lights face the scene centre with Mitsuba's
    rectangle sides."""
    import numpy as np

    from decaysim.analysis.benchmarks.cycles import (
        blender_camera_matrix,
        blender_lights,
        blender_project,
    )
    from decaysim.core.backend import mitsuba
    from decaysim.render.camera import framing_camera
    from decaysim.render.lights import studio_lights

    mi = mitsuba()
    lo, hi = np.array([-0.1, -0.05, 0.0]), np.array([0.3, 0.05, 0.08])
    resolution = (64, 36)
    sensor_dict = framing_camera(lo, hi, resolution=resolution, spp=1, fov=35.0)
    sensor = mi.load_dict(sensor_dict)
    rng = np.random.default_rng(3)
    film = rng.uniform(0.02, 0.98, (50, 2))
    rays, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(film[:, 0], film[:, 1]), mi.Point2f(0.5))
    origin, direction = np.asarray(rays.o).T, np.asarray(rays.d).T
    points = origin + rng.uniform(0.1, 2.0, (50, 1)) * direction
    matrix = blender_camera_matrix(np.array(sensor_dict["to_world"].matrix))
    seen = blender_project(matrix, 35.0, resolution, points)
    assert np.abs(seen - film).max() < 1e-4
    centre = 0.5 * (lo + hi)
    view = (centre - matrix[:3, 3]) / np.linalg.norm(centre - matrix[:3, 3])
    assert np.allclose(-matrix[:3, 2], view, atol=1e-6)  # Blender cameras look along -z
    assert np.allclose(matrix[:3, :3].T @ matrix[:3, :3], np.eye(3), atol=1e-6)
    assert np.linalg.det(matrix[:3, :3]) > 0  # a rotation, no mirror

    lights = blender_lights(studio_lights(lo, hi))
    size = np.linalg.norm(hi - lo)
    assert [a["name"] for a in lights["areas"]] == ["key", "fill", "rim"]
    assert np.allclose(lights["world"], 0.05)
    for area in lights["areas"]:
        light = np.asarray(area["matrix"])
        towards = (centre - light[:3, 3]) / np.linalg.norm(centre - light[:3, 3])
        assert np.allclose(-light[:3, 2], towards, atol=1e-6)  # area lights emit along -z
        assert np.isclose(area["size_x"], 0.8 * size) and np.isclose(area["size_y"], 0.8 * size)
