"""Livor mortis step timing against a memory-streaming floor (DESIGN section 5, F17 Table 5.3).

The floor is one streaming pass over the same arrays a step works on: gather a node field along
the edges, weight it and scatter it back to the nodes (``bincount(dst, h[src] * w)``). A step
needs a few such passes (capacity-limited transfers along gravity and, during fixation, along
all edges), so ``ratio_to_floor`` says how close the step is to the memory-bound minimum on
this machine, independent of its speed.
"""

from __future__ import annotations

import time

import numpy as np

from decaysim.core.body import BodyState
from decaysim.core.conditions import Conditions
from decaysim.solvers.livor import LivorParams, LivorSolver

THESIS_STEP_MS = 59.0  # F17 Table 5.3, arm model (29k nodes), i7 3.4 GHz + GTX 760


def _median_ms(fn, repeats: int) -> float:
    return _interleaved_median_ms([fn], repeats)[0]


def _interleaved_median_ms(fns, repeats: int) -> list[float]:
    """Median time [ms] of each of ``fns``, run in turn ``repeats`` times: a load change on a
    shared machine hits all of them alike, so their ratios stay stable."""
    times = np.empty((repeats, len(fns)))
    for r in range(repeats):
        for k, fn in enumerate(fns):
            start = time.perf_counter()
            fn()
            times[r, k] = time.perf_counter() - start
    return [float(v) for v in np.median(times, axis=0) * 1e3]


def bench_livor(body, steps: int = 60, params: LivorParams | None = None) -> dict:
    """Median step time [ms] of :class:`LivorSolver` on ``body`` and of the streaming floor.

    The step is timed during fixation (gravity transport, press-out check, leak and oxygen all
    active: the most expensive phase); ``step_ms_before_fixation`` times the pooling phase.
    Returns ``nodes, tets, edges, step_ms, step_ms_before_fixation, floor_ms, ratio_to_floor,
    thesis_step_ms``.
    """
    if steps < 50:
        raise ValueError(f"steps must be >= 50 for a stable median, got {steps}")
    params = params if params is not None else LivorParams()
    solver = LivorSolver(body, params=params)
    solver.set_conditions(Conditions(gravity_world=(-1.0, 0.0, 0.0)))
    state = BodyState.at_rest(body)
    solver.initialise(state)
    dt = params.time_step

    def step():
        solver.step(state, dt)

    solver.step(state, dt)  # builds the gravity matrices
    before = _median_ms(step, steps)
    state.time = max(state.time, params.fixation_onset + dt)

    edges = body.edges
    src, dst = edges[:, 0].copy(), edges[:, 1].copy()
    weight = np.linalg.norm(body.tet_nodes[dst] - body.tet_nodes[src], axis=1)
    field = np.array(state.node_haemoglobin)
    n = body.n_nodes
    during, floor = _interleaved_median_ms(
        [step, lambda: np.bincount(dst, field[src] * weight, n)], steps
    )
    return {
        "nodes": int(n),
        "tets": int(len(body.tets)),
        "edges": int(len(edges)),
        "step_ms": during,
        "step_ms_before_fixation": before,
        "floor_ms": floor,
        "ratio_to_floor": during / floor,
        "thesis_step_ms": THESIS_STEP_MS,
    }
