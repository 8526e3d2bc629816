"""LayeredBody: tracking points, transfer operators, persistence; BodyState round trip."""

import igl
import numpy as np
import pytest

from decaysim.core.body import BodyState, LayeredBody
from decaysim.geometry.raster import barycentric_2d


def test_tracking_points_lie_on_the_boundary(blob_body):
    points = blob_body.tracking_points()
    d2, *_ = igl.point_mesh_squared_distance(points, blob_body.tet_nodes, blob_body.boundary_faces)
    diagonal = np.linalg.norm(np.ptp(blob_body.tet_nodes, axis=0))
    assert np.sqrt(d2).max() < 1e-6 * diagonal
    bary = blob_body.skin_tracking_barycentric
    assert (bary >= 0).all() and np.allclose(bary.sum(1), 1)
    # Each skin vertex tracks a nearby boundary point (within the meshing envelope and chord error).
    assert np.linalg.norm(points - blob_body.skin.vertices, axis=1).max() < 0.004


def test_node_to_skin_transfers_linear_fields_exactly(blob_body):
    rng = np.random.default_rng(1)
    slope, offset = rng.normal(size=3), rng.normal()
    node_field = blob_body.tet_nodes @ slope + offset
    skin_field = blob_body.node_to_skin @ node_field
    expected = blob_body.tracking_points() @ slope + offset
    assert np.allclose(skin_field, expected, rtol=0, atol=1e-12)
    # Rows are partitions of unity: constants are preserved.
    assert np.allclose(blob_body.node_to_skin @ np.ones(blob_body.n_nodes), 1.0)


def test_texture_of_linear_field_is_exact(arm_body):
    operator = arm_body.texture_operator(256)
    rng = np.random.default_rng(2)
    slope, offset = rng.normal(size=3), rng.normal()
    image = operator.apply(arm_body.skin.vertices @ slope + offset)
    layout = arm_body.render_layout
    positions = arm_body.skin.vertices[layout.to_sim]
    covered = np.argwhere(operator.covered)
    for i, j in covered[rng.choice(len(covered), 40, replace=False)]:
        # Independent look-up: test the texel centre against every UV triangle.
        centre = np.array([(j + 0.5) / 256, 1 - (i + 0.5) / 256])
        tri_uv = layout.uv[layout.faces]
        bary = barycentric_2d(np.repeat(centre[None], len(tri_uv), 0), tri_uv)
        face = np.flatnonzero((bary >= -1e-9).all(1))[0]
        world = bary[face] @ positions[layout.faces[face]]
        assert image[i, j] == pytest.approx(world @ slope + offset, abs=1e-9)


def test_texture_seam_padding(arm_body):
    operator = arm_body.texture_operator(256, padding=3)
    assert operator.padded[operator.covered].all()
    grown = operator.padded & ~operator.covered
    assert grown.any()
    # A padded texel copies its nearest covered texel: a constant field stays constant.
    image = operator.apply(np.full(len(arm_body.skin.vertices), 0.7), background=-1)
    assert np.allclose(image[operator.padded], 0.7)
    assert np.all(image[~operator.padded] == -1)
    assert np.allclose(operator.matrix.sum(axis=1).A1[operator.padded.ravel()], 1.0)


def test_render_vertex_map_welds_seams(arm_body):
    layout = arm_body.render_layout
    assert len(layout.to_sim) > len(arm_body.skin.vertices)  # the atlas has seams
    assert np.array_equal(layout.to_sim[layout.faces], arm_body.skin.faces)
    assert np.array_equal(np.unique(layout.to_sim), np.arange(len(arm_body.skin.vertices)))


def test_body_save_load_round_trip(arm_body, tmp_path):
    path = tmp_path / "arm.npz"
    arm_body.save(path)
    loaded = LayeredBody.load(path)
    assert loaded.summary() == arm_body.summary()
    for name in (
        "tet_nodes",
        "tets",
        "tet_is_bone",
        "skin_tracking_face",
        "skin_tracking_barycentric",
    ):
        assert np.array_equal(getattr(loaded, name), getattr(arm_body, name))
    assert np.array_equal(loaded.skin.uvs, arm_body.skin.uvs)
    assert np.array_equal(loaded.skin.uv_faces, arm_body.skin.uv_faces)


def test_load_refuses_foreign_file(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, x=np.arange(3))
    with pytest.raises(ValueError, match="not a decaysim body file"):
        LayeredBody.load(path)


def test_state_round_trip_is_bitwise(blob_body, tmp_path):
    state = BodyState.at_rest(blob_body)
    rng = np.random.default_rng(3)
    state.time = 1234.5
    state.node_haemoglobin = rng.random(blob_body.n_nodes)
    state.atlas_material["rust"] = rng.random((8, 8))
    state.save(tmp_path / "state.npz")
    loaded = BodyState.load(tmp_path / "state.npz")
    assert loaded.time == state.time
    assert loaded.arrays().keys() == state.arrays().keys()
    for key, value in state.arrays().items():
        assert np.array_equal(loaded.arrays()[key], value)
    assert loaded.node_moisture is None
