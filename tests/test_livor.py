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
# The thesis' own model (F17 5.3-5.14) with Table 5.1's lambda_h (0.08/min) and no vessel
# texture: the tests of its mechanisms (per-edge pooling, fixation onset, blanching). The
# physical model (the default) has its own tests below and the validation suite's claims.
THESIS = LivorParams(model="f17", vessel_texture=False)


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
    """All haemoglobin of the state: mobile, fixed and the dermal compartments [ml]."""
    return sum(getattr(state, name).sum() for name in LivorSolver.blood_fields)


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
    # The capacity of the nodes and their dermal compartments holds the body's blood (5.1);
    # per volume of tissue it is the same everywhere (the physical model's density).
    total_capacity = solver.capacity.sum() + solver.dermis.capacity.sum()
    assert total_capacity == pytest.approx(params.total_blood, rel=1e-12)
    assert np.all(solver.capacity[blob_body.node_is_bone] == 0)
    assert np.all(solver.capacity[~blob_body.node_is_bone] > 0)
    np.testing.assert_allclose(state.node_haemoglobin, 0.45 * solver.capacity)  # 5.2
    flesh = ~blob_body.tet_is_bone
    volume = blob_body.tet_volumes[flesh].sum()
    assert total_capacity / volume == pytest.approx(solver.dermis.capacity.max() / (
        solver.dermis.areas.max() * params.dermis_thickness), rel=1e-12)
    f17 = LivorSolver(blob_body, params=THESIS)
    assert f17.capacity.sum() == pytest.approx(params.total_blood, rel=1e-12)  # F17 5.1
    assert not f17.dermis.capacity.any()


def test_conservation_bounds_and_bones(blob_run):
    _, _, _, worst = blob_run
    assert worst["step_drift"] < 1e-9
    assert worst["run_drift"] < 1e-9
    assert worst["min_h"] >= 0.0
    assert worst["overfill"] <= 1e-12
    assert worst["bone"] == 0.0


@pytest.fixture(scope="module")
def physical_run(blob_body):
    """The physical model (package defaults) on the blob to 3 h, invariants at every step."""
    solver = livor(blob_body)
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    start, inner = total(state), ~solver.is_boundary
    worst = {"drift": 0.0, "negative": 0.0, "overfill": 0.0, "dermal_overfill": 0.0}
    worst["inner_oxygen_rise"] = -np.inf
    snaps = {0.0: copy.deepcopy(state)}
    while state.time < 3 * HOUR - 1e-6:
        oxygen = state.node_oxygen_pressure[inner].copy()
        solver.step(state, DT)
        state.time += DT
        h, f = state.node_haemoglobin, state.node_fixed_haemoglobin
        h_d, f_d = state.node_dermal_haemoglobin, state.node_dermal_fixed_haemoglobin
        worst["drift"] = max(worst["drift"], abs(total(state) - start) / start)
        worst["negative"] = min(worst["negative"], h.min(), f.min(), h_d.min(), f_d.min())
        worst["overfill"] = max(worst["overfill"], ((h + f - solver.capacity) / start).max())
        worst["dermal_overfill"] = max(
            worst["dermal_overfill"], ((h_d + f_d - solver.dermis.capacity) / start).max()
        )
        worst["inner_oxygen_rise"] = max(
            worst["inner_oxygen_rise"], (state.node_oxygen_pressure[inner] - oxygen).max()
        )
        if abs(state.time - HOUR) < DT / 2:
            snaps[1.0] = copy.deepcopy(state)
    snaps[3.0] = state
    return solver, snaps, worst


def test_physical_model_conserves_blood_and_respects_capacities(blob_body, physical_run):
    solver, snaps, worst = physical_run
    assert worst["drift"] < 1e-12
    assert worst["negative"] >= 0.0
    assert worst["overfill"] <= 1e-12 and worst["dermal_overfill"] <= 1e-12
    assert worst["inner_oxygen_rise"] <= 0.0  # consumption only inside the body
    bone = blob_body.node_is_bone
    for s in snaps.values():
        assert not s.node_haemoglobin[bone].any() and not s.node_dermal_haemoglobin[bone].any()
    # The dermal compartments exist on the skin nodes only and start at the haematocrit.
    assert np.all((solver.dermis.capacity > 0) == solver.is_boundary & ~bone)
    np.testing.assert_allclose(
        snaps[0.0].node_dermal_haemoglobin, 0.45 * solver.dermis.capacity, rtol=1e-12
    )


def test_physical_dermis_fills_below_and_drains_above(blob_body, physical_run):
    """The skin facing down gains blood, the skin facing up loses it (F17 5.5.1), by the
    capillary sedimentation into and out of the dermis."""
    solver, snaps, _ = physical_run
    x = blob_body.tet_nodes[:, 0]
    skin = solver.is_boundary
    low, high = skin & (x < x.min() + 0.01), skin & (x > x.max() - 0.01)
    fill = {t: solver.diagnostics(s)["haemoglobin_saturation"] for t, s in snaps.items()}
    assert fill[3.0][low].mean() > fill[1.0][low].mean() > fill[0.0][low].mean() + 0.02
    assert fill[3.0][high].mean() < fill[1.0][high].mean() < fill[0.0][high].mean() - 0.02


def test_dual_face_vectors_close_every_inner_cell(blob_body):
    """The median-dual faces of a tet mesh close each inner node's cell (sum_j S_ij = 0) and
    S_ji = -S_ij: the finite-volume flux of a uniform flow has no divergence inside."""
    from decaysim.solvers.livor.transfer import dual_face_vectors

    src, dst, S = dual_face_vectors(blob_body.tet_nodes, blob_body.tets)
    n = blob_body.n_nodes
    closing = np.stack([np.bincount(src, S[:, k], n) for k in range(3)], axis=1)
    inner = np.ones(n, dtype=bool)
    inner[blob_body.boundary_nodes] = False
    scale = np.linalg.norm(S, axis=1).mean()
    assert np.abs(closing[inner]).max() < 1e-12 * scale
    # On the boundary the missing part is the node's share of the boundary: a third of the
    # incident boundary faces' outward area vectors.
    x, faces = blob_body.tet_nodes, blob_body.boundary_faces
    area = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]) / 2
    share = np.stack([np.bincount(faces.ravel(), np.repeat(area[:, k], 3), n) for k in range(3)], 1)
    np.testing.assert_allclose(closing + share / 3, 0.0, atol=1e-12 * scale)
    order = np.lexsort((src, dst))  # (dst, src) pairs in the order of (src, dst)
    np.testing.assert_array_equal(dst[order], src)
    np.testing.assert_allclose(S[order], -S, atol=1e-15 * scale)


def test_physical_flux_leaves_a_uniform_interior_unchanged(blob_body):
    """Finite-volume sedimentation: blood at the same fill everywhere flows through the inner
    nodes without changing them (F17's per-edge transport empties or fills nodes by their
    edge counts); only nodes next to the skin change in the first step."""
    solver = livor(blob_body, params=LivorParams(vessel_texture=False))
    state = BodyState.at_rest(blob_body)
    solver.initialise(state)
    before = total_per_node(state)
    solver.step(state, DT)
    adjacency = blob_body.node_adjacency
    near_skin = (adjacency @ solver.is_boundary.astype(float)) > 0
    on_bone = np.zeros(blob_body.n_nodes, dtype=bool)  # nodes of bone tets (the interface)
    on_bone[blob_body.tets[blob_body.tet_is_bone].ravel()] = True
    near_bone = (adjacency @ on_bone.astype(float)) > 0
    deep = ~solver.is_boundary & ~near_skin & ~on_bone & ~near_bone
    assert deep.sum() > 50
    change = np.abs(total_per_node(state) - before)[deep] / solver.capacity[deep]
    assert change.max() < 1e-12
    f17 = livor(blob_body, params=THESIS)
    other = BodyState.at_rest(blob_body)
    f17.initialise(other)
    start = total_per_node(other)
    f17.step(other, DT)
    assert (np.abs(total_per_node(other) - start)[deep] / f17.capacity[deep]).max() > 1e-4


def total_per_node(state):
    return state.node_haemoglobin + state.node_fixed_haemoglobin


def test_blood_sinks_along_gravity(blob_body, blob_run):
    _, initial, snaps, _ = blob_run
    shift = centroid(blob_body, snaps["2h"]) - centroid(blob_body, initial)
    along = shift @ np.array(GRAVITY)
    assert along > 0.01  # [m] on a 0.1 m wide body
    assert np.linalg.norm(shift - along * np.array(GRAVITY)) < 0.1 * along


def test_early_livor_is_patchy(blob_body):
    """F17 model: the dependent third of the skin is blotchy at 30 min and evenly livid at 6 h
    (F17 5.5.2).

    The blob's 12 mm tets are three times coarser than the thesis' arm, and transport is per edge
    hop, so a transport rate of 0.01/min (within Table 5.1) gives the arm's pooling time.
    """
    params = LivorParams(model="f17", transport_rate=0.01 / MINUTE, vessel_texture=False)
    solver = livor(blob_body, params=params)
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


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"ambient_temperature": -5.0}, r"ambient_temperature = -5.0 is outside .*\(0, 40\] degC"),
        ({"ambient_temperature": float("nan")}, "ambient_temperature = nan is outside"),
        ({"ambient_temperature": float("inf")}, "ambient_temperature = inf is outside"),
        ({"sedimentation_velocity": -1e-6}, r"sedimentation_velocity = .* \[1e-09, 0.001\] m/s"),
        ({"capillary_velocity": float("nan")}, "capillary_velocity = nan is outside"),
        ({"initial_oxygen_saturation": 1.5}, r"initial_oxygen_saturation = 1.5 .* \[0, 1\] 1"),
        ({"q10": 0.5}, "q10 = 0.5 is outside"),
        (
            {"ambient_temperature": 38.0, "body_temperature": 37.0},
            "cooling curve would heat the body",
        ),
        ({"model": "newton"}, "model = 'newton' is not one of physical, f17"),
        ({"body_mass": 0.05}, r"body_mass = 0.05 kg: use 0 .* \[0.1, 300\] kg"),
        ({"vessel_texture": 1}, "vessel_texture = 1 must be true or false"),
    ],
)
def test_physical_parameter_errors_name_the_key_and_range(changes, message):
    with pytest.raises(ValueError, match=message):
        LivorParams(**changes)


def test_henssge_cooling_and_equivalent_time():
    """Henssge's two-exponential law (Henssge 1988) and the Q10 clock against quadrature."""
    from scipy import integrate

    from decaysim.solvers.livor.thermal import CoolingBody

    body = CoolingBody(ambient=20.0, at_death=37.2, mass=70.0, q10=2.5)
    b = (-1.2815 * 70.0**-0.625 + 0.0284) / HOUR
    for t in (0.0, 3 * HOUR, 10 * HOUR):
        q = 1.25 * np.exp(b * t) - 0.25 * np.exp(5 * b * t)
        assert body.temperature(t) == pytest.approx(20.0 + q * 17.2, abs=1e-12)
    # Rectal temperature of a 70 kg body after 10 h at 20 degC: about 31.4 degC (nomogram).
    assert 30.5 < body.temperature(10 * HOUR) < 32.5
    warm = CoolingBody(ambient=30.0, at_death=37.2, mass=70.0, q10=2.5)  # A = 1.11 above 23.2
    q = 1.11 * np.exp(b * HOUR) - 0.11 * np.exp(1.11 / 0.11 * b * HOUR)
    assert warm.temperature(HOUR) == pytest.approx(30.0 + q * 7.2, abs=1e-12)
    for t in (37.0, 4321.0, 11.5 * HOUR):
        exact, _ = integrate.quad(lambda u: float(body.rate_factor(u)), 0.0, t, limit=200)
        assert body.equivalent_time(t) == pytest.approx(exact, rel=1e-6)
    flat = CoolingBody(ambient=20.0, at_death=37.2, mass=70.0, q10=1.0)
    assert flat.equivalent_time(5 * HOUR) == pytest.approx(5 * HOUR, rel=1e-12)
    # The clock at a time does not depend on how far it was read before (resume).
    fresh = CoolingBody(ambient=20.0, at_death=37.2, mass=70.0, q10=2.5)
    assert fresh.equivalent_time(2 * HOUR) == body.equivalent_time(2 * HOUR)


def test_lysed_fraction_is_depletion_then_lysis(blob_body):
    """The lysed share equals the convolution of the normal glucose-depletion times with the
    exponential lysis (computed here by quadrature), on the cooling body's clock. The normal
    law's tail below zero (Phi(-mu / sigma) = 3e-6 for the defaults) is part of the model."""
    from scipy import integrate, stats

    solver = livor(blob_body)
    p = solver.params
    density = stats.norm(p.glucose_depletion_time, p.glucose_depletion_spread).pdf
    for hours in (2.0, 6.0, 10.0):
        tau = solver.cooling.equivalent_time(hours * HOUR)
        exact, _ = integrate.quad(
            lambda u, tau=tau: density(u) * -np.expm1(-p.haemolysis_rate * (tau - u)),
            p.glucose_depletion_time - 12 * p.glucose_depletion_spread,
            tau,
        )
        assert solver.lysed_fraction(hours * HOUR) == pytest.approx(exact, abs=1e-7)
    assert solver.lysed_fraction(0.0) < 1e-6


def test_physical_livor_converges_with_the_mesh():
    """The same scenario on the ``test`` (about 20 mm tets) and ``preview`` (13 mm) arms:
    the time when livor becomes visible and the dependent skin's blood fill at 6 h agree
    within 10 % (the physical model; F17's per-edge transport pools at v ~ 1 / tet size)."""
    from decaysim.analysis.validation import forensic
    from decaysim.analysis.validation.livor import LivorExperiment
    from decaysim.io.package_data import scene_path
    from decaysim.optics.colour import delta_e00
    from decaysim.pipeline.scenario import Scenario

    results = {}
    for preset in ("test", "preview"):
        scenario = Scenario.load(
            scene_path("livor_lying", folder="validation"),
            overrides={
                "body": {"preset": preset},
                "phase": [{"process": "livor", "duration_h": 6.0, "dt_s": 60.0}],
                "output": {"every_steps": 2},
            },
        )
        exp = LivorExperiment(scenario).run()
        early = [s for s in exp.snapshots if s.time <= 1.5 * HOUR]
        lab = exp.region_lab(early)
        contrast = delta_e00(lab["dependent"], lab["upper"])
        visible = forensic.first_time_above([s.time for s in early], contrast, 3.0)
        fill = exp.skin_fields([exp.at(6.0)])["haemoglobin_saturation"][0]
        results[preset] = (visible, fill[exp.regions["dependent"]].mean(), exp.body.n_nodes)
    (v1, f1, n1), (v2, f2, n2) = results["test"], results["preview"]
    assert n2 > 1.3 * n1  # two different resolutions
    assert np.isfinite(v1) and abs(v1 - v2) < 0.1 * min(v1, v2)
    assert abs(f1 - f2) < 0.1 * min(f1, f2)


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
