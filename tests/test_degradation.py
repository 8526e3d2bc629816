"""Haemoglobin degradation: exact first-order kinetics, bounds, moisture dependence."""

import numpy as np
import pytest

from decaysim.core.body import BodyState
from decaysim.core.units import DAY
from decaysim.solvers.degradation import DegradationParams, DegradationSolver


def run(body, moisture, days, dt=DAY / 6, params=None):
    solver = DegradationSolver(body, params=params)
    state = BodyState.at_rest(body)
    state.node_moisture = np.full(body.n_nodes, moisture)
    solver.initialise(state)
    for _ in range(int(round(days * DAY / dt))):
        solver.step(state, dt)
    return state


def test_constant_moisture_matches_the_analytic_solution(blob_body):
    params = DegradationParams()
    days = 10.0
    state = run(blob_body, 0.4, days, params=params)
    k_m = params.methaemoglobin_rate * (1 + params.drying_acceleration * 0.6)
    k_s = params.sulfhaemoglobin_rate * 0.4
    converted = 1 - np.exp(-(k_m + k_s) * days * DAY)
    flesh = ~blob_body.node_is_bone
    assert np.allclose(
        state.node_methaemoglobin_fraction[flesh], k_m / (k_m + k_s) * converted, rtol=1e-12
    )
    assert np.allclose(
        state.node_sulfhaemoglobin_fraction[flesh], k_s / (k_m + k_s) * converted, rtol=1e-12
    )
    assert np.all(state.node_methaemoglobin_fraction[~flesh] == 0)


def test_step_size_does_not_change_the_result(blob_body):
    coarse = run(blob_body, 0.7, 4.0, dt=DAY)
    fine = run(blob_body, 0.7, 4.0, dt=DAY / 24)
    assert np.allclose(
        coarse.node_methaemoglobin_fraction, fine.node_methaemoglobin_fraction, rtol=1e-10
    )


def test_fractions_stay_bounded_and_drying_favours_methaemoglobin(blob_body):
    fast = DegradationParams(methaemoglobin_rate=5 / DAY, sulfhaemoglobin_rate=5 / DAY)
    state = run(blob_body, 1.0, 30.0, params=fast)
    m, s = state.node_methaemoglobin_fraction, state.node_sulfhaemoglobin_fraction
    assert (m >= 0).all() and (s >= 0).all() and (m + s <= 1 + 1e-12).all()
    dry, wet = run(blob_body, 0.05, 5.0), run(blob_body, 1.0, 5.0)
    flesh = ~blob_body.node_is_bone
    assert (dry.node_methaemoglobin_fraction[flesh] > wet.node_methaemoglobin_fraction[flesh]).all()
    assert (
        dry.node_sulfhaemoglobin_fraction[flesh] < wet.node_sulfhaemoglobin_fraction[flesh]
    ).all()


def test_parameter_ranges():
    with pytest.raises(ValueError, match="methaemoglobin_rate = .* outside the allowed range"):
        DegradationParams(methaemoglobin_rate=-1.0)
