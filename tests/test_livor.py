"""Livor mortis (F17 5.3): conservation, pooling, turning, blanching, fixation, oxygen, outputs."""

import copy
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from decaysim.core.body import BodyState
from decaysim.core.conditions import Conditions, PressureSphere, SupportPlane
from decaysim.core.units import HOUR, MINUTE
from decaysim.io.files import read_exr, write_exr
from decaysim.optics.appearance.livor import livor_textures, texel_positions
from decaysim.pipeline.timeline import advance
from decaysim.solvers.livor import LivorParams, LivorSolver, VesselTexture, kelman_saturation

GRAVITY = (-1.0, 0.0, 0.0)  # the blob lies on its side: blood pools at x < 0
DT = LivorParams().time_step
TURN = Rotation.from_euler("z", 180, degrees=True).as_matrix()  # about the blob's long axis
SNAPSHOTS = {"2h": 2 * HOUR, "8h": 8 * HOUR, "12.5h": 12.5 * HOUR}
# F17 Table 5.1's lambda_h (0.08/min): blood pools within the first hour, as in the thesis'
# figures, so the turning and pressure tests see developed livor at the thesis' times (Fig. 34).
# The package default is slower, calibrated to the forensic onset (visible after 20 min).
THESIS = LivorParams(transport_rate=0.08 / MINUTE)


def livor(body, gravity=GRAVITY, **options) -> LivorSolver:
    """A livor solver under gravity ``gravity`` (world = body frame)."""
    solver = LivorSolver(body, **options)
    solver.set_conditions(Conditions(gravity_world=gravity))
    return solver


def run(solver, state, duration, **options):
    advance([solver], state, duration, DT, **options)


def with_changes(solver, **changes) -> Conditions:
    """The solver's conditions with ``changes`` (e.g. pressures, rotation)."""
    return dataclasses.replace(solver.conditions, **changes)


def total(state):
    return (state.node_haemoglobin + state.node_fixed_haemoglobin).sum()


def centroid(body, state):
    blood = state.node_haemoglobin + state.node_fixed_haemoglobin
    return blood @ body.tet_nodes / blood.sum()


def boundary_saturation(solver, state):
    return solver.diagnostics(state)["haemoglobin_saturation"][solver.is_boundary]


@pytest.fixture(scope="module")
def blob_run(blob_body):
    """A full run with the thesis' parameters to 12.5 h, checking the invariants at every step."""
    solver = livor(blob_body, params=THESIS)
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    initial = copy.deepcopy(state)
    start = total(state)
    worst = {
        "step_drift": 0.0,
        "min_h": 0.0,
        "overfill": 0.0,
        "bone": 0.0,
        "pressure_rise": 0.0,
        "mean_oxygen_rise": -np.inf,
    }
    snaps, bone = {}, blob_body.node_is_bone
    previous_oxygen = np.average(
        solver.diagnostics(state)["oxygen_saturation"],
        weights=state.node_haemoglobin + state.node_fixed_haemoglobin,
    )
    while state.time < SNAPSHOTS["12.5h"] - 1e-6:
        before, pressure = total(state), state.node_oxygen_pressure.copy()
        solver.step(state, DT)
        state.time += DT
        h, f = state.node_haemoglobin, state.node_fixed_haemoglobin
        worst["step_drift"] = max(worst["step_drift"], abs(total(state) - before) / before)
        worst["min_h"] = min(worst["min_h"], h.min(), f.min())
        worst["overfill"] = max(
            worst["overfill"], ((h + f - solver.capacity) / solver.capacity.max()).max()
        )
        worst["bone"] = max(worst["bone"], np.abs(h[bone]).max(), np.abs(f[bone]).max())
        worst["pressure_rise"] = max(
            worst["pressure_rise"], (state.node_oxygen_pressure - pressure).max()
        )
        oxygen = np.average(solver.diagnostics(state)["oxygen_saturation"], weights=h + f)
        worst["mean_oxygen_rise"] = max(worst["mean_oxygen_rise"], oxygen - previous_oxygen)
        previous_oxygen = oxygen
        for name, t in SNAPSHOTS.items():
            if abs(state.time - t) < DT / 2:
                snaps[name] = copy.deepcopy(state)
    worst["run_drift"] = abs(total(state) - start) / start
    return solver, initial, snaps, worst


def test_capacity_initialisation(blob_body):
    params = LivorParams()
    solver = LivorSolver(blob_body, params=params)
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    assert solver.capacity.sum() == pytest.approx(params.total_blood, rel=1e-12)  # 5.1
    assert np.all(solver.capacity[blob_body.node_is_bone] == 0)
    assert np.all(solver.capacity[~blob_body.node_is_bone] > 0)
    np.testing.assert_allclose(state.node_haemoglobin, 0.45 * solver.capacity)  # 5.2


def test_conservation_bounds_and_bones(blob_run):
    _, _, _, worst = blob_run
    assert worst["step_drift"] < 1e-9
    assert worst["run_drift"] < 1e-9
    assert worst["min_h"] >= 0.0
    assert worst["overfill"] <= 1e-12
    assert worst["bone"] == 0.0


def test_blood_sinks_along_gravity(blob_body, blob_run):
    _, initial, snaps, _ = blob_run
    shift = centroid(blob_body, snaps["2h"]) - centroid(blob_body, initial)
    along = shift @ np.array(GRAVITY)
    assert along > 0.01  # [m] on a 0.1 m wide body
    assert np.linalg.norm(shift - along * np.array(GRAVITY)) < 0.1 * along


def test_early_livor_is_patchy(blob_body):
    """The dependent third of the skin is blotchy at 30 min and evenly livid at 6 h (F17 5.5.2).

    The blob's 12 mm tets are three times coarser than the thesis' arm, and transport is per edge
    hop, so a transport rate of 0.01/min (within Table 5.1) gives the arm's pooling time.
    """
    solver = livor(blob_body, params=LivorParams(transport_rate=0.01 / MINUTE))
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    x = blob_body.tet_nodes[solver.is_boundary, 0]
    lower = x <= np.quantile(x, 1 / 3)
    run(solver, state, 30 * MINUTE)
    early = boundary_saturation(solver, state)[lower]
    run(solver, state, 5.5 * HOUR)
    late = boundary_saturation(solver, state)[lower]
    assert early.var() > 4 * late.var()
    assert late.mean() > early.mean()


def turned(solver, state, hours=3.0):
    state, still = copy.deepcopy(state), solver.conditions
    run(solver, state, hours * HOUR, conditions=with_changes(solver, rotation=TURN))
    solver.set_conditions(still)
    return state


def test_turning_before_during_and_after_fixation(blob_body, blob_run):
    """F17 Fig. 34: lividity follows a turn before fixation, partly during, not after."""
    solver, _, snaps, _ = blob_run
    x = {}
    for name in ("2h", "8h", "12.5h"):
        x[name] = (
            centroid(blob_body, snaps[name])[0],
            centroid(blob_body, turned(solver, snaps[name]))[0],
        )
    # Before fixation the pool moves to the new lower side (+x), past the long axis x = 0.
    assert x["2h"][0] < -0.01 and x["2h"][1] > 0.01
    shift = {name: after - before for name, (before, after) in x.items()}
    assert 0.1 * shift["2h"] < shift["8h"] < 0.9 * shift["2h"]
    # After fixation (all but a mesh-dependent residue of 1e-4 of the blood is fixed) the skin
    # does not change.
    fixed = snaps["12.5h"]
    assert fixed.node_fixed_haemoglobin.sum() > 0.999 * total(fixed)
    before = boundary_saturation(solver, fixed)
    after = boundary_saturation(solver, turned(solver, fixed))
    assert np.abs(after - before).mean() < 0.02 * before.mean()
    assert abs(shift["12.5h"]) < 0.02 * shift["2h"]


def pressed_region(solver, state, finger):
    free = with_changes(solver, pressures=())
    baseline = copy.deepcopy(state)
    run(solver, baseline, 10 * MINUTE, conditions=free)
    pressed = copy.deepcopy(state)
    run(solver, pressed, 10 * MINUTE, conditions=with_changes(solver, pressures=(finger,)))
    solver.set_conditions(free)
    return baseline, pressed


def finger_on_lowest_point(body):
    tip = body.tet_nodes[np.argmin(body.tet_nodes[:, 0])]
    return PressureSphere.finger(
        tip, direction=(1.0, 0.0, 0.0), depth=0.008, radius=0.012, falloff=0.01
    )


def test_pressure_blanches_before_fixation_only(blob_body, blob_run):
    solver, _, snaps, _ = blob_run
    finger = finger_on_lowest_point(blob_body)
    inside = finger.distance(blob_body.tet_nodes) <= 0
    region = inside & solver.is_boundary
    assert region.sum() >= 3
    saturation = lambda s: solver.diagnostics(s)["haemoglobin_saturation"]  # noqa: E731

    baseline, pressed = pressed_region(solver, snaps["2h"], finger)
    assert saturation(pressed)[region].mean() < 0.5 * saturation(baseline)[region].mean()
    assert total(pressed) == pytest.approx(total(baseline), rel=1e-9)
    # The blood went to the neighbours: most of it to nodes outside the pressed zone (capacity
    # lowered within the falloff) but within 5 cm of the finger; the rest raised the pool level.
    distance = finger.distance(blob_body.tet_nodes)
    zone, near = distance < finger.falloff, (distance >= finger.falloff) & (distance < 0.05)
    lost = (baseline.node_haemoglobin - pressed.node_haemoglobin)[zone].sum()
    gained = (pressed.node_haemoglobin - baseline.node_haemoglobin)[near].sum()
    gained = (pressed.node_haemoglobin - baseline.node_haemoglobin)[near].sum()
    assert lost > 0 and gained > 0.5 * lost

    baseline, pressed = pressed_region(solver, snaps["12.5h"], finger)
    assert saturation(pressed)[region].mean() > 0.95 * saturation(baseline)[region].mean()


def test_support_plane_blanches_contact(blob_body):
    solver = livor(blob_body, params=THESIS)
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    plane = SupportPlane(normal=(1.0, 0.0, 0.0), falloff=0.01, contact=0.004)
    run(solver, state, 2 * HOUR, conditions=with_changes(solver, pressures=(plane,)))
    x = blob_body.tet_nodes[:, 0]
    s = solver.diagnostics(state)["haemoglobin_saturation"]
    contact = solver.is_boundary & (x - x.min() <= 0.004)
    flank = solver.is_boundary & (x - x.min() > 0.015) & (x - x.min() < 0.03)
    assert contact.sum() >= 3
    assert s[contact].max() < 0.05 and s[flank].mean() > 0.8


def test_oxygen_saturation_falls(blob_run):
    solver, initial, snaps, worst = blob_run
    assert worst["pressure_rise"] <= 0.0  # no node regains oxygen
    # The haemoglobin-weighted mean can only rise by blood moving between nodes of different
    # tension (the tension is per node, not carried with the blood): at most slightly.
    assert worst["mean_oxygen_rise"] < 2e-3
    mean = [
        np.average(
            solver.diagnostics(s)["oxygen_saturation"],
            weights=s.node_haemoglobin + s.node_fixed_haemoglobin,
        )
        for s in (snaps["2h"], snaps["8h"])
    ]
    assert mean[1] < 0.5 * mean[0]
    o0 = solver.diagnostics(initial)["oxygen_saturation"]
    o12 = solver.diagnostics(snaps["12.5h"])["oxygen_saturation"]
    assert o0.max() > 0.2 and o12.max() == 0.0  # fully deoxygenated after 11.1 h


def test_kelman_matches_literature():
    # P50 26.8 mmHg; Severinghaus (1979): 75.1 % at 40 mmHg, 91.1 % at 60, 97.7 % at 100.
    s = kelman_saturation([26.8, 40.0, 60.0, 100.0])
    assert s[0] == pytest.approx(0.50, abs=0.01)
    assert s[1] == pytest.approx(0.751, abs=0.015)
    assert s[2] == pytest.approx(0.911, abs=0.01)
    assert 0.97 <= s[3] <= 0.98
    low = kelman_saturation(np.linspace(0, 300, 3001))
    assert low.min() == 0.0 and low.max() <= 1.0 and np.all(np.diff(low) >= 0)


@pytest.mark.parametrize(
    "field, value",
    [
        ("total_blood", 10.0),
        ("time_step", 120.0),
        ("transport_rate", 1.0 / MINUTE),
        ("oxygen_decline_rate", 10.0),
        ("haematocrit", 0.0),
        ("fixation_onset", -1.0),
        ("transport_rate", float("nan")),
    ],
)
def test_parameter_validation(field, value):
    with pytest.raises(ValueError, match=f"{field} = .* outside the allowed range"):
        LivorParams(**{field: value})


def test_event_validation(blob_body):
    solver = LivorSolver(blob_body)
    state = BodyState.at_rest(blob_body)
    with pytest.raises(ValueError, match="initialise"):
        solver.step(state, DT)
    solver.initialise(state)
    with pytest.raises(ValueError, match="dt = 600"):
        solver.step(state, 600.0)
    with pytest.raises(ValueError, match="rotation"):
        Conditions(rotation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="no length"):
        solver.set_conditions(Conditions(gravity_world=(0, 0, 0)))
    with pytest.raises(ValueError, match="pressure mask"):
        Conditions(pressure_mask=np.full((8, 8), 2.0))
    with pytest.raises(ValueError, match="feature_size"):
        VesselTexture(feature_size=0.0)


def test_vessel_texture_scales_with_world_size(blob_body):
    points = np.random.default_rng(1).uniform(-0.1, 0.1, (500, 3))
    small, large = VesselTexture(0.01, floor=0.4, seed=3), VesselTexture(0.02, floor=0.4, seed=3)
    np.testing.assert_allclose(small(points), large(2 * points), atol=1e-12)
    values = small(points)
    assert values.min() >= 0.4 and values.max() <= 1.0 and values.std() > 0.05
    # Modulated boundary capacity still conserves haemoglobin and respects the bounds.
    solver = livor(blob_body, vessel_texture=small)
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    start = total(state)
    run(solver, state, HOUR)
    assert abs(total(state) - start) < 1e-9 * start
    assert np.all(state.node_haemoglobin <= solver.available * (1 + 1e-9) + 1e-15)


# ----------------------------------------------------------------- UV outputs (arm with UVs)


@pytest.fixture(scope="module")
def arm_belt(arm_body):
    """Arm lying with a belt across its long axis: runs with and without the belt mask."""
    resolution = 256
    pos = texel_positions(arm_body, resolution)
    extent = arm_body.tet_nodes.max(0) - arm_body.tet_nodes.min(0)
    axis = np.eye(3)[np.argmax(extent)]
    down = -np.eye(3)[np.argsort(extent)[1]]  # lying: gravity across the arm
    along = pos @ axis
    op = arm_body.texture_operator(resolution)
    centre = np.median(along[op.covered])
    width = 0.03
    edge_distance = np.abs(along - centre) - width / 2  # > 0 outside the belt [m]
    mask = ((edge_distance <= 0) & op.padded).astype(float)
    results = []
    for belt in (None, mask):
        solver = LivorSolver(arm_body)
        solver.set_conditions(Conditions(gravity_world=down, pressure_mask=belt))
        state = BodyState.at_rest(arm_body)
        solver.initialise(state)
        run(solver, state, 2 * HOUR)
        results.append((solver, state, livor_textures(solver, state, resolution)))
    return results, edge_distance, op


def test_belt_mask_edge_is_sharper_than_tets(arm_body, arm_belt):
    (_, free_state, free_tex), (_, belt_state, belt_tex) = arm_belt[0]
    edge_distance, op = arm_belt[1], arm_belt[2]
    assert total(belt_state) == pytest.approx(total(free_state), rel=1e-9)
    s_free, s_belt = free_tex["haemoglobin_saturation"], belt_tex["haemoglobin_saturation"]
    use = op.covered & (s_free > 0.2)
    ratio, d = s_belt[use] / s_free[use], edge_distance[use]
    assert ratio[d < 0].max() < 0.05  # blanched under the belt
    # Mean profile across the edge in 1 mm bins: the transition 0.2 -> 0.8 is narrower than
    # half the mean tet edge (blanching per node would spread over about one edge length).
    e = arm_body.edges
    spacing = np.linalg.norm(
        arm_body.tet_nodes[e[:, 0]] - arm_body.tet_nodes[e[:, 1]], axis=1
    ).mean()
    bins = np.arange(-0.01, 0.02, 0.001)
    k = np.digitize(d, bins)
    centres, profile = [], []
    for i in range(1, len(bins)):
        if (k == i).sum() >= 5:
            centres.append(0.5 * (bins[i - 1] + bins[i]))
            profile.append(ratio[k == i].mean())
    centres, profile = np.array(centres), np.array(profile)
    width = centres[profile > 0.8].min() - centres[profile < 0.2].max()
    assert width < 0.5 * spacing
    assert profile[centres > 0.5 * spacing].mean() > 0.8


def test_textures_and_exr_round_trip(arm_body, arm_belt, tmp_path):
    (solver, state, _), _ = arm_belt[0]
    textures = livor_textures(solver, state, 128)
    assert set(textures) == {"haemoglobin_saturation", "oxygen_saturation", "fixed_fraction"}
    for image in textures.values():
        assert image.shape == (128, 128) and image.min() >= 0 and image.max() <= 1
    path = tmp_path / "livor.exr"
    write_exr(path, textures)
    back = read_exr(path)
    assert set(back) == set(textures)
    for name, image in textures.items():
        assert back[name].dtype == np.float32
        np.testing.assert_array_equal(back[name], image.astype(np.float32))
