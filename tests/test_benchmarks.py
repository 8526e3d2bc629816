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
    input (a missing body file), 1 for a failure while running."""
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
