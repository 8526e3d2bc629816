"""Livor mortis step timing against the step's own sparse products (DESIGN section 5).

The step is timed on a realistic state: the body lying on its side after ``hours`` (default
6 h) of livor with the package defaults, when sedimentation, the dermal exchange, haemolysis
and the oxygen chemistry are all active. The floor is a replay of the sparse matrix-vector
products that one such step performs (recorded while it runs: the same matrices, the same
vectors, as many products), timed interleaved with the step. ``ratio_to_floor`` is what the
rest of the step (element-wise updates, capacity limits, clocks) costs on top of the products
that no implementation of this scheme can avoid.
"""

from __future__ import annotations

import time

import numpy as np

from decaysim.core.body import BodyState
from decaysim.core.conditions import Conditions
from decaysim.core.units import HOUR
from decaysim.solvers.livor import LivorParams, LivorSolver
from decaysim.solvers.livor import solver as solver_module
from decaysim.solvers.livor import transfer as transfer_module

THESIS_STEP_MS = 59.0  # F17 Table 5.3, arm model (29k nodes), i7 3.4 GHz + GTX 760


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


def _recorded_products(solver, state, dt: float) -> list:
    """The (matrix, vector) pairs of the sparse products that one step performs."""
    products, original = [], transfer_module.matvec

    def recording(A, x, y):
        products.append((A, np.array(x)))
        return original(A, x, y)

    transfer_module.matvec = solver_module.matvec = recording
    try:
        solver.step(state, dt)
    finally:
        transfer_module.matvec = solver_module.matvec = original
    state.time += dt
    return products


def bench_livor(body, *, steps: int = 60, hours: float = 6.0, params=None) -> dict:
    """Median step time [ms] of :class:`LivorSolver` on ``body`` at ``hours`` after death and
    of the replay of its sparse products.

    Returns ``nodes, tets, edges, state_time_h, step_ms, step_ms_fresh, floor_ms,
    sparse_products, ratio_to_floor, thesis_step_ms``.
    """
    if steps < 50:
        raise ValueError(f"steps must be >= 50 for a stable median, got {steps}")
    if not 0.0 < hours <= 48.0:
        raise ValueError(f"hours = {hours} is outside the allowed range (0, 48] h")
    params = params if params is not None else LivorParams()
    solver = LivorSolver(body, params=params)
    extent = np.ptp(body.tet_nodes, axis=0)
    down = -np.eye(3)[np.argsort(extent)[1]]  # lying on its side: gravity across the body
    solver.set_conditions(Conditions(gravity_world=down))
    state = BodyState.at_rest(body)
    solver.initialise(state)
    dt = params.time_step

    def step():
        solver.step(state, dt)
        state.time += dt

    fresh = _interleaved_median_ms([step], steps)[0]
    while state.time < hours * HOUR:
        step()
    products = _recorded_products(solver, state, dt)
    outputs = [np.empty(A.shape[0]) for A, _ in products]

    def replay():
        for (A, x), y in zip(products, outputs):
            transfer_module.matvec(A, x, y)

    during, floor = _interleaved_median_ms([step, replay], steps)
    return {
        "nodes": int(body.n_nodes),
        "tets": int(len(body.tets)),
        "edges": int(len(body.edges)),
        "state_time_h": state.time / HOUR,
        "step_ms": during,
        "step_ms_fresh": fresh,
        "floor_ms": floor,
        "sparse_products": len(products),
        "ratio_to_floor": during / floor,
        "thesis_step_ms": THESIS_STEP_MS,
    }
