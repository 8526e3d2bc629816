"""Input validation and the labelled tet mesh: invariants, not counts (fTetWild varies run to
run)."""

import igl
import numpy as np
import pytest
from conftest import ellipsoid

from decaysim.geometry.meshing import (
    MeshingParams,
    MeshValidationError,
    concatenate,
    validate_layers,
    validate_surface,
)
from decaysim.geometry.surface import SurfaceMesh, load_obj


def tetrahedron_surface(offset=(0, 0, 0), name="tet"):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.01 + offset
    return SurfaceMesh(v, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], name=name)


def test_clean_surfaces_pass():
    validate_surface(ellipsoid((0.05, 0.04, 0.1)))
    validate_surface(tetrahedron_surface())


def test_nan_vertex_is_named():
    mesh = ellipsoid((0.05, 0.04, 0.1), name="nan.obj")
    mesh.vertices[7] = np.nan
    with pytest.raises(MeshValidationError, match=r"nan.obj: vertex 7 has non-finite"):
        validate_surface(mesh)


def test_degenerate_face_is_named():
    mesh = ellipsoid((0.05, 0.04, 0.1), name="flat.obj")
    f = mesh.faces[10]
    mesh.vertices[f[2]] = 0.5 * (mesh.vertices[f[0]] + mesh.vertices[f[1]])
    with pytest.raises(MeshValidationError, match=r"flat.obj: face \d+ .* is degenerate"):
        validate_surface(mesh)


def test_open_surface_is_not_watertight():
    mesh = ellipsoid((0.05, 0.04, 0.1), name="open.obj")
    mesh = SurfaceMesh(mesh.vertices, np.delete(mesh.faces, 5, axis=0), name="open.obj")
    with pytest.raises(
        MeshValidationError, match=r"open.obj: edge .* not watertight \(3 open edges\)"
    ):
        validate_surface(mesh)


def test_non_manifold_edge():
    # Two tetrahedra glued along one edge: that edge borders four faces.
    a = tetrahedron_surface()
    b_vertices = np.array([[0, 0, 0], [0.01, 0, 0], [0, -0.01, 0], [0, 0, -0.01]])
    vertices = np.concatenate([a.vertices, b_vertices[2:]])
    b_faces = np.array([[0, 1, 4], [0, 5, 1], [0, 4, 5], [1, 5, 4]])
    mesh = SurfaceMesh(vertices, np.concatenate([a.faces, b_faces]), name="glued.obj")
    with pytest.raises(
        MeshValidationError, match=r"glued.obj: edge \[0, 1\] is shared by 4 faces .* non-manifold"
    ):
        validate_surface(mesh)


def test_inconsistent_orientation():
    mesh = ellipsoid((0.05, 0.04, 0.1), name="mixed.obj")
    mesh.faces[3] = mesh.faces[3, ::-1]
    with pytest.raises(MeshValidationError, match=r"mixed.obj: faces .* inconsistent orientation"):
        validate_surface(mesh)


def test_inward_normals():
    mesh = ellipsoid((0.05, 0.04, 0.1), name="inward.obj")
    mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1], name="inward.obj")
    with pytest.raises(MeshValidationError, match=r"inward.obj: .* faces inward"):
        validate_surface(mesh)


def test_self_intersection():
    crossing = concatenate(
        [ellipsoid((0.05, 0.05, 0.05)), ellipsoid((0.05, 0.05, 0.05), (0.04, 0, 0))],
        name="crossing.obj",
    )
    with pytest.raises(MeshValidationError, match=r"crossing.obj: faces \d+ and \d+ intersect"):
        validate_surface(crossing)
    apart = concatenate([ellipsoid((0.05, 0.05, 0.05)), ellipsoid((0.05, 0.05, 0.05), (0.2, 0, 0))])
    validate_surface(apart)


def test_bone_outside_flesh():
    skin = ellipsoid((0.05, 0.05, 0.15), name="skin.obj")
    inside = ellipsoid((0.01, 0.01, 0.05), name="inside_bone.obj")
    validate_layers(skin, [inside])
    poking = ellipsoid((0.01, 0.01, 0.05), (0.0, 0.045, 0.0), name="poking_bone.obj")
    with pytest.raises(
        MeshValidationError, match=r"poking_bone.obj: vertex \d+ .* lies outside skin.obj"
    ):
        validate_layers(skin, [poking])
    overlapping = ellipsoid((0.01, 0.01, 0.05), (0.015, 0.0, 0.0), name="second_bone.obj")
    with pytest.raises(MeshValidationError, match=r"inside_bone.obj and second_bone.obj intersect"):
        validate_layers(skin, [inside, overlapping])


def test_meshing_params_ranges():
    with pytest.raises(ValueError, match="edge_length must be > 0"):
        MeshingParams(-1.0, 0.001)
    with pytest.raises(ValueError, match="envelope must be in"):
        MeshingParams(0.01, 0.02)


def test_tet_mesh_invariants(blob_body):
    summary = blob_body.summary()
    assert summary["inverted_tets"] == 0
    assert summary["min_dihedral_deg"] > 1.0
    assert abs(summary["volume_tets"] / summary["volume_skin"] - 1) < 0.01
    # The boundary of the tet mesh is closed: every boundary edge borders exactly two boundary
    # faces.
    edges = np.sort(
        np.stack([blob_body.boundary_faces, np.roll(blob_body.boundary_faces, -1, 1)], 2).reshape(
            -1, 2
        ),
        1,
    )
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()
    assert np.isclose(blob_body.node_volumes.sum(), blob_body.tet_volumes.sum(), rtol=1e-12)


def test_bone_nodes_are_those_inside_the_bone(blob_body):
    bone = ellipsoid((0.015, 0.015, 0.08), resolution=24)
    signed, *_ = igl.signed_distance(blob_body.tet_nodes, bone.vertices, bone.faces)
    margin = 2 * 0.0005  # twice the fTetWild envelope of the fixture
    assert (signed < -margin).sum() > 0
    assert blob_body.node_is_bone[signed < -margin].all()
    assert not blob_body.node_is_bone[signed > margin].any()
    tet_centroid_inside = (
        igl.winding_number(bone.vertices, bone.faces, blob_body.tet_nodes[blob_body.tets].mean(1))
        > 0.5
    )
    assert np.array_equal(tet_centroid_inside, blob_body.tet_is_bone)


def test_tet_adjacency_is_symmetric(blob_body):
    neighbours = blob_body.tet_neighbours
    tets, faces = np.nonzero(neighbours >= 0)
    back = neighbours[neighbours[tets, faces]]
    assert (back == tets[:, None]).any(axis=1).all()
    assert (neighbours < 0).sum() == len(blob_body.boundary_faces)
    adjacency = blob_body.node_adjacency
    assert (adjacency != adjacency.T).nnz == 0
    assert adjacency.nnz == 2 * len(blob_body.edges)


OBJ = """v 0 0 0
v 1 0 0
v 0 1 0
v 0 0 1
vt 0 0
vt 1 0
vt 0 1
"""


@pytest.mark.parametrize(
    "faces, message",
    [
        (
            "f 1/1 2/2 3/9\nf 1/1 3/3 4/2\n",
            r"bad.obj:8: face 0 references a texture coordinate "
            r"\(vt\) outside 1..3",
        ),
        ("f 1/1 2/2 3/3\nf 1 3 4\n", r"bad.obj:9: face without texture indices"),
        ("f 1/1 2/2 3\n", r"bad.obj:8: .* some corners have a texture index"),
    ],
)
def test_obj_texture_indices_are_checked(tmp_path, faces, message):
    path = tmp_path / "bad.obj"
    path.write_text(OBJ + faces)
    with pytest.raises(ValueError, match=message):
        load_obj(path)
    path.write_text(OBJ + "f 1/1 2/2 3/3\nf 1/1 3/3 4/2\n")  # the control: valid UVs load
    assert load_obj(path).has_uv
    path.write_text(OBJ + "f 1 2 3\nf 1 3 4\n")  # and no UVs at all is fine
    assert not load_obj(path).has_uv


def test_the_test_bodies_mesh_from_the_fixed_store(arm_asset):
    """Every session meshes the test bodies from tests/data/tetmesh (conftest), so no test
    sees a new fTetWild mesh; when the inputs change, rebuild the store with
    scripts/freeze_test_meshes.py."""
    from conftest import FIXED_MESHES

    from decaysim.geometry.meshing import MeshingParams, _input_hash

    blob = _input_hash(
        ellipsoid((0.05, 0.05, 0.15), name="blob_skin"),
        [ellipsoid((0.015, 0.015, 0.08), resolution=24, name="blob_bone")],
        MeshingParams(0.012, 0.0005),
    )
    arm = _input_hash(
        arm_asset.skin,
        arm_asset.bones,
        MeshingParams(arm_asset.tet_edge_length, arm_asset.tet_envelope),
    )
    stored = {p.stem for p in FIXED_MESHES.glob("*.npz")}
    assert {blob, arm} <= stored, "the test meshes changed: run scripts/freeze_test_meshes.py"


def test_overlapping_boxes_are_exactly_the_brute_force_pairs():
    """The size-class search finds every overlapping pair once, over three decades of box
    sizes and with query chunks smaller than the classes."""
    from decaysim.geometry.meshing import overlapping_boxes

    rng = np.random.default_rng(7)
    centre = rng.random((500, 3))
    half = 10 ** rng.uniform(-3.0, -0.5, (500, 3))
    lo, hi = centre - half, centre + half
    found = np.concatenate(list(overlapping_boxes(lo, hi, chunk=37)))
    i, j = np.triu_indices(len(lo), 1)
    overlap = ((lo[i] <= hi[j]) & (lo[j] <= hi[i])).all(axis=1)
    assert overlap.sum() > 100  # the control: the boxes do overlap in many pairs
    assert len(found) == len(set(map(tuple, found)))
    assert set(map(tuple, found)) == set(zip(i[overlap], j[overlap]))


def test_self_intersection_between_tiny_and_huge_triangles():
    """A fine sphere (about 2 mm triangles) against a coarse icosahedron (0.3 m triangles):
    poking through one large face is found, lying inside or beside it is not."""
    import pyvista as pv

    from decaysim.geometry.meshing import find_self_intersection

    ico = pv.Icosahedron(radius=0.3).triangulate().clean()
    coarse = SurfaceMesh(np.asarray(ico.points), ico.faces.reshape(-1, 4)[:, 1:], name="coarse")
    face = coarse.vertices[coarse.faces[0]]
    centre, normal = face.mean(axis=0), np.cross(face[1] - face[0], face[2] - face[0])
    normal = normal / np.linalg.norm(normal) * np.sign(normal @ centre)
    for offset, intersects in ((0.0, True), (-0.05, False), (0.05, False)):
        fine = ellipsoid((0.02, 0.02, 0.02), centre + offset * normal, resolution=60)
        mesh = concatenate([coarse, fine])
        hit = find_self_intersection(mesh.vertices, mesh.faces)
        assert (hit is not None) == intersects, offset
        if hit is not None:
            assert min(hit) < len(coarse.faces) <= max(hit)  # one face of each part


def test_meshing_benchmark_reports_time_and_memory():
    from decaysim.analysis.benchmarks.meshing import bench_meshing

    result = bench_meshing(faces=2000, repeats=1)
    assert 2000 <= result["faces"] < 2300 and result["triangle_size_ratio"] > 10
    assert result["validate_s"] > 0 and result["peak_alloc_mb"] > 0


def test_bodies_of_any_size_mesh_like_a_ten_centimetre_one():
    """fTetWild hung on a 1e-6 m sphere; scaled by a power of two into its size window, a
    micrometre and a 100 m sphere mesh like a 0.1 m one (same relative edge and envelope)."""
    from decaysim.geometry.meshing import tetrahedralize_layers
    from decaysim.geometry.tets import tet_signed_volumes

    counts = {}
    for radius in (0.05, 5e-7, 50.0):
        sphere = ellipsoid((radius,) * 3, resolution=20)
        params = MeshingParams(0.3 * radius, 0.015 * radius)
        mesh = tetrahedralize_layers(sphere, [], params, use_cache=False)
        volumes = tet_signed_volumes(mesh.nodes, mesh.tets)
        assert volumes.min() > 0, radius
        # The boundary lies within the envelope: a shell of that thickness, 3 envelope / radius.
        assert abs(volumes.sum() / sphere.enclosed_volume() - 1) < 3 * 0.015, radius
        assert np.abs(mesh.nodes).max() < 1.01 * radius  # scaled back to the input's size
        counts[radius] = len(mesh.tets)
    assert 0.67 < counts[5e-7] / counts[0.05] < 1.5 and 0.67 < counts[50.0] / counts[0.05] < 1.5


def test_ftetwild_scale_is_a_power_of_two_into_the_window():
    from decaysim.geometry.meshing import FTETWILD_DIAGONAL, ftetwild_scale

    low, high = FTETWILD_DIAGONAL
    for diagonal in (1.7e-6, 0.01, low, 0.5, high, 173.0, 3e4):
        scale = ftetwild_scale(diagonal)
        assert np.log2(scale) == round(np.log2(scale))
        assert low <= diagonal * scale < high, diagonal
    assert ftetwild_scale(0.5) == 1.0  # bodies in the window mesh unscaled (stored meshes hold)


def test_edge_lengths_unfit_for_the_body_are_refused_before_meshing():
    from decaysim.geometry.meshing import MeshSizeError, tetrahedralize_layers

    arm_like = ellipsoid((0.23, 0.06, 0.05), resolution=16, name="arm_like")  # 0.1 m thin
    with pytest.raises(MeshSizeError, match=r"1 m gives 0.1 tet edges across arm_like .* at most"):
        tetrahedralize_layers(arm_like, [], MeshingParams(1.0, 0.01), use_cache=False)
    with pytest.raises(MeshSizeError, match=r"1e-05 m gives about .* tets for arm_like"):
        tetrahedralize_layers(arm_like, [], MeshingParams(1e-5, 1e-6), use_cache=False)
    coarse = MeshingParams(0.03, 0.003)  # 3.3 edges across: refused, meshed with force
    with pytest.raises(MeshSizeError, match="edges across"):
        tetrahedralize_layers(arm_like, [], coarse, use_cache=False)
    mesh = tetrahedralize_layers(arm_like, [], coarse, use_cache=False, force=True)
    assert len(mesh.tets) > 0


@pytest.mark.parametrize("high", [50, 2**22])  # packed keys, and rows too wide to pack
def test_unique_rows_is_numpys_unique_over_rows(high):
    from decaysim.geometry.tets import unique_rows

    rows = np.random.default_rng(3).integers(0, high, (4000, 3))
    rows[::7] = rows[1::7][: len(rows[::7])]  # repeated rows
    unique, inverse, counts = np.unique(rows, axis=0, return_inverse=True, return_counts=True)
    got = unique_rows(rows)
    assert np.array_equal(got[0], unique) and np.array_equal(got[2], counts)
    assert np.array_equal(got[1], inverse.ravel()) and counts.max() > 1
