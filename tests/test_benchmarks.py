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
    result = bench_livor(arm_body, steps=50)
    assert result["nodes"] == arm_body.n_nodes
    assert result["step_ms"] > 0 and result["floor_ms"] > 0
    assert result["ratio_to_floor"] == result["step_ms"] / result["floor_ms"]
