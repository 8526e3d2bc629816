"""Mummification step timings against F17 table 6.4 (DESIGN 5)."""

from __future__ import annotations

import time

import numpy as np

from decaysim.core.body import BodyState
from decaysim.core.units import DAY
from decaysim.solvers.moisture import MoistureSolver
from decaysim.solvers.shrinkage import ShrinkageSolver
from decaysim.solvers.skin.solver import SkinSolver

THESIS_MS = {"moisture": 372.0, "volume": 2563.0, "skin": 173.0}


def _timed_ms(call) -> float:
    start = time.perf_counter()
    call()
    return 1e3 * (time.perf_counter() - start)


def bench_mummify(body, *, steps: int = 20, dt: float = DAY / 6, warmup_days: float = 10.0) -> dict:
    """Median step times [ms] of the moisture, volume and skin solvers on ``body``.

    The state is first dried for ``warmup_days`` (so the coefficients vary, as in a run), then
    ``steps`` coupled steps of ``dt`` [s] (F17: 1/6 day) are timed. The skin step is the default
    :class:`~decaysim.solvers.skin.SkinParams`: 10 iterations with boundary collisions.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    moisture, shrinkage, skin = MoistureSolver(body), ShrinkageSolver(body), SkinSolver(body)
    state = BodyState.at_rest(body)
    moisture.initialise(state)
    shrinkage.initialise(state)
    skin.initialise(state)
    for _ in range(int(round(warmup_days * DAY / dt))):
        moisture.step(state, dt)
    shrinkage.step(state, dt)
    timings = np.array(
        [
            (
                _timed_ms(lambda: moisture.step(state, dt)),
                _timed_ms(lambda: shrinkage.step(state, dt)),
                _timed_ms(lambda: skin.step(state, dt)),
            )
            for _ in range(steps)
        ]
    )
    return {
        "body": body.name,
        "tet_nodes": int(body.n_nodes),
        "tets": int(len(body.tets)),
        "flesh_tets": int((~body.tet_is_bone).sum()),
        "skin_triangles": int(len(body.skin.faces)),
        "steps": int(steps),
        "moisture_step_ms": float(np.median(timings[:, 0])),
        "moisture_cg_iterations": int(moisture.last_stats["cg_iterations"]),
        "volume_step_ms": float(np.median(timings[:, 1])),
        "volume_iterations": int(shrinkage.params.iterations),
        "skin_step_ms": float(np.median(timings[:, 2])),
        "skin_iterations": int(skin.params.iterations),
        "thesis_ms": dict(THESIS_MS),
    }
