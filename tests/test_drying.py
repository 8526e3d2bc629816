"""Drying time from a region's colour (``analysis.photo.drying``): the family's premise (the
moisture does not see the shrunken geometry), a round trip with a run outside the family, and
``decaysim estimate --drying``."""

import dataclasses
import json

import numpy as np
import pytest

from decaysim.analysis.photo.drying import drying_colours, drying_family
from decaysim.analysis.photo.inverse import estimate_times
from decaysim.core.units import DAY
from decaysim.solvers.degradation import DegradationParams
from decaysim.solvers.moisture import MoistureParams

REGION = "upper forearm"
DAYS, DT = 24.0, DAY
TRUTH = 1.4  # mass transfer of the observed run, times the default (not in the family) [1]


@pytest.fixture(scope="module")
def region(arm_body):
    from decaysim.render.labels import face_region, uv_region

    faces = face_region(arm_body, REGION, asset="arm", gravity=(0.0, 0.0, -9.81))
    return uv_region(arm_body, faces, 32)


@pytest.fixture(scope="module")
def truth(arm_body, region):
    """Daily region colours (24, 3) [CIE Lab] of the observed run."""
    moisture = MoistureParams()
    params = dataclasses.replace(moisture, mass_transfer=TRUTH * moisture.mass_transfer)
    return drying_colours(
        arm_body,
        region,
        moisture=params,
        degradation=DegradationParams(),
        duration_s=DAYS * DAY,
        dt_s=DT,
        outputs=24,
    )[1]


def test_moisture_does_not_see_the_shrunken_geometry_without_supports(arm_body):
    """The family steps moisture and degradation on the rest mesh: that is exact only if the
    moisture solve ignores the node positions where nothing supports the body. Control: with a
    support under the body, the same shrinkage changes the step."""
    from decaysim.core.body import BodyState
    from decaysim.core.conditions import Conditions, SupportPlane
    from decaysim.solvers.moisture import MoistureSolver

    def step(positions, conditions=None):
        solver = MoistureSolver(arm_body)
        if conditions is not None:
            solver.set_conditions(conditions)
        state = BodyState.at_rest(arm_body)
        state.node_position = positions
        solver.initialise(state)
        solver.step(state, DAY)
        return state.node_moisture

    rest = arm_body.tet_nodes
    centre = rest.mean(axis=0)
    shrunk = centre + 0.85 * (rest - centre)
    assert np.array_equal(step(rest), step(shrunk))
    assert step(rest).min() < 0.99  # it did dry
    table = Conditions(pressures=(SupportPlane(),))  # a table under the lowest node
    assert np.abs(step(rest, table) - step(shrunk, table)).max() > 1e-4


def test_drying_time_round_trip_from_a_run_outside_the_family(arm_body, region, truth):
    """Family: mass transfer x 0.5, 1, 2 of the default over 24 days. Observed: the run at
    x 1.4 (not in the family) at 2, 5 and 9 days, with 0.2 Lab-unit noise: the 95 % intervals
    hold the true times. The colour stops changing once the methaemoglobin conversion (0.1/day)
    and the surface drying are complete, so the later intervals are wider."""
    moisture, degradation = MoistureParams(), DegradationParams()
    common = {"duration_s": DAYS * DAY, "dt_s": DT, "outputs": 24}
    family = drying_family(
        arm_body,
        region,
        moisture=moisture,
        degradation=degradation,
        factors=(0.5, 1, 2),
        **common,
    )
    assert np.allclose(family["times_h"], np.arange(1, 25) * 24.0)
    rng = np.random.default_rng(5)
    true_days = (2, 5, 9)
    observations = [
        {"lab": truth[d - 1] + rng.normal(0, 0.2, 3), "sigma_dE00": 0.5} for d in true_days
    ]
    result = estimate_times(
        observations, times_h=family["times_h"], lab=family["lab"], parameters=family["parameters"]
    )
    for d, estimate in zip(true_days, result["observations"]):
        low, high = estimate["interval_95_h"]
        assert low <= 24 * d <= high, (d, estimate)
        assert estimate["informative"]
    widths = [estimate["interval_width_h"] for estimate in result["observations"]]
    assert widths[0] < widths[2]


SCENARIO = """
name = "dry"
[body]
asset = "arm"
preset = "test"
[[phase]]
process = "mummification"
duration_h = 576.0
dt_s = 86400.0
[output]
texture_resolution = 32
"""


def test_estimate_drying_cli(truth, tmp_path, capsys):
    """``decaysim estimate --drying``: a uniform linear 'photograph' of the x 1.4 run's region
    colour at 5 days, against the scenario's family; and its errors."""
    import colour
    from test_compare import write_rgb_exr

    from decaysim.cli import main

    scenario = tmp_path / "dry.toml"
    scenario.write_text(SCENARIO)
    white = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    rgb = colour.XYZ_to_RGB(colour.Lab_to_XYZ(truth[4], white), "sRGB", apply_cctf_encoding=False)
    write_rgb_exr(tmp_path / "photo.exr", np.broadcast_to(rgb, (12, 12, 3)))
    args = ["estimate", "--photo", str(tmp_path / "photo.exr"), "--colorchecker", "off"]
    out = ["--out", str(tmp_path / "t"), "--sigma-de", "0.5"]
    assert main([*args, "--drying", str(scenario), *out]) == 2
    assert "--drying needs --body-region" in capsys.readouterr().err
    livor = tmp_path / "livor.toml"
    livor.write_text(SCENARIO.replace("mummification", "livor").replace("86400.0", "60.0"))
    assert main([*args, "--drying", str(livor), "--body-region", REGION, *out]) == 2
    assert "no mummification phase" in capsys.readouterr().err
    assert main([*args, "--drying", str(scenario), "--body-region", REGION, *out]) == 0
    printed = json.loads(capsys.readouterr().out)
    low, high = printed["observations"][0]["interval_95_h"]
    assert low <= 5 * 24 <= high
    assert len(printed["runs"]) == 5 and (tmp_path / "t" / "time.png").stat().st_size > 1000
