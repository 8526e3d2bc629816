"""Volume shrinkage (F17 6.5): bones fixed, no inversions, volume follows the water loss."""

import numpy as np
import pytest

from decaysim.core.body import BodyState
from decaysim.core.units import DAY
from decaysim.geometry.tets import tet_signed_volumes
from decaysim.solvers.moisture import MoistureSolver
from decaysim.solvers.shrinkage import (
    ShrinkageParams,
    ShrinkageSolver,
    determinant,
    rotation_update,
)


@pytest.fixture(scope="module")
def arm_run(arm_body):
    moisture, shrinkage = MoistureSolver(arm_body), ShrinkageSolver(arm_body)
    state = BodyState.at_rest(arm_body)
    moisture.initialise(state)
    shrinkage.initialise(state)
    diagonal = np.linalg.norm(np.ptp(arm_body.tet_nodes, axis=0))
    bone = arm_body.node_is_bone
    worst_bone, worst_det, iterations = 0.0, np.inf, set()
    for _ in range(30):
        moisture.step(state, 2 * DAY)
        shrinkage.step(state, 2 * DAY)
        iterations.add(shrinkage.last_stats["iterations"])
        worst_bone = max(
            worst_bone, np.abs(state.node_position[bone] - arm_body.tet_nodes[bone]).max()
        )
        worst_det = min(
            worst_det, determinant(shrinkage.deformation_gradients(state.node_position)).min()
        )
    return dict(
        state=state,
        shrinkage=shrinkage,
        worst_bone=worst_bone / diagonal,
        worst_det=worst_det,
        iterations=iterations,
    )


def test_bones_never_move(arm_run):
    assert arm_run["worst_bone"] < 1e-9


def test_no_tet_inverts(arm_run, arm_body):
    assert arm_run["worst_det"] > 0.0
    assert tet_signed_volumes(arm_run["state"].node_position, arm_body.tets).min() > 0.0


def test_slivers_need_no_untangling_iterations(arm_run):
    """Nearly degenerate tets take their rotated rest shape as volume target
    (DEGENERATE_VOLUME), so no step of the drying arm needs the extra iterations of an inverted
    tet (with uniform scaling down to det F = 0, two of these 30 steps did)."""
    assert arm_run["iterations"] == {ShrinkageParams().iterations}


def test_volume_follows_moisture_loss(arm_run):
    shrinkage, state = arm_run["shrinkage"], arm_run["state"]
    rest = shrinkage.volumes.sum()
    expected = shrinkage.target_volume_ratio(state) @ shrinkage.volumes
    actual = shrinkage.flesh_volume(state.node_position)
    assert rest - expected > 0.3 * rest  # it really shrank
    assert abs(actual - expected) <= 0.05 * (rest - expected), (actual / rest, expected / rest)


def test_rotation_update_finds_polar_rotation():
    rng = np.random.default_rng(1)
    F = rng.normal(size=(200, 3, 3)) + 3 * np.eye(3)
    F = F[np.linalg.det(F) > 0]
    U, _, Vt = np.linalg.svd(F)
    R = rotation_update(F, np.broadcast_to(np.eye(3), F.shape).copy(), iterations=100)
    assert np.abs(R - U @ Vt).max() < 1e-8
    one_step = rotation_update(F, np.broadcast_to(np.eye(3), F.shape).copy())
    assert np.abs(one_step.transpose(0, 2, 1) @ one_step - np.eye(3)).max() < 1e-12


def test_params_are_validated():
    with pytest.raises(ValueError, match="volume_weight"):
        ShrinkageParams(volume_weight=-1.0)
    with pytest.raises(ValueError, match="iterations"):
        ShrinkageParams(iterations=0)
    with pytest.raises(ValueError, match="linear_solver = 'lu'; allowed: cholespy, superlu"):
        ShrinkageParams(linear_solver="lu")


def test_cholesky_and_superlu_steps_agree(arm_run, arm_body):
    """The sparse Cholesky (cholespy) global step matches SuperLU's on a drying state."""
    moist = arm_run["state"]
    positions = {}
    for name in ("cholespy", "superlu"):
        solver = ShrinkageSolver(arm_body, params=ShrinkageParams(linear_solver=name))
        state = BodyState(
            node_moisture=moist.node_moisture.copy(), tet_rotation=moist.tet_rotation.copy()
        )
        solver.initialise(state)
        solver.step(state, DAY)
        positions[name] = state.node_position
    scale = np.abs(arm_body.tet_nodes - positions["superlu"]).max()
    assert scale > 1e-3  # the step moved the nodes by millimetres
    assert np.abs(positions["cholespy"] - positions["superlu"]).max() < 1e-9 * scale + 1e-15
