"""Procedural assets: topology, geometry on the analytic surfaces, bones, flesh, UV atlas."""

import igl
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from decaysim.assets.build import ASSET_NAMES, PRESETS, build_asset
from decaysim.geometry.raster import rasterize_uv
from decaysim.geometry.sdf import triangle_min_angles
from decaysim.geometry.uv_atlas import chart_density, chart_overlaps, face_neighbours

GUTTER_TEXELS = 4  # build_atlas' default gutter at its default resolution 1024


@pytest.fixture(scope="module", params=ASSET_NAMES)
def asset(request):
    return build_asset(request.param, "test")


@pytest.fixture(scope="module")
def arm():
    return build_asset("arm", "test")


def _components(n_vertices, faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    labels = connected_components(g, directed=False)[1]
    return len(np.unique(labels[np.unique(faces)]))


def _check_closed_surface(mesh):
    f = mesh.faces
    face_neighbours(f)  # raises unless every half-edge has an opposite twin
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    assert np.all(count == 2), f"{mesh.name}: edges not shared by exactly two faces"
    assert len(np.unique(f)) == len(mesh.vertices), f"{mesh.name}: unreferenced vertices"
    assert _components(len(mesh.vertices), f) == 1, f"{mesh.name}: several components"
    euler = len(mesh.vertices) - len(count) + len(f)
    assert euler == 2, f"{mesh.name}: Euler characteristic {euler} (not a sphere)"
    assert mesh.enclosed_volume() > 0, f"{mesh.name}: not outward-facing"
    assert triangle_min_angles(mesh).min() > 5.0, f"{mesh.name}: sliver triangles"
    edge = np.linalg.norm(mesh.vertices[f] - mesh.vertices[np.roll(f, 1, axis=1)], axis=2)
    assert mesh.face_areas().min() > 1e-3 * edge.mean() ** 2, f"{mesh.name}: degenerate faces"


def test_invalid_arguments():
    with pytest.raises(ValueError, match="arm, head, prop"):
        build_asset("leg")
    with pytest.raises(ValueError, match="test, preview, thesis"):
        build_asset("arm", "ultra")
    assert PRESETS == ("test", "preview", "thesis")


def test_deterministic_for_seed():
    a, b = (build_asset("arm", seed=3, resolution=0.02, use_cache=False) for _ in range(2))
    c = build_asset("arm", seed=4, resolution=0.02, use_cache=False)
    for x, y in [
        (a.skin.vertices, b.skin.vertices),
        (a.skin.faces, b.skin.faces),
        (a.skin.uvs, b.skin.uvs),
        (a.skin.uv_faces, b.skin.uv_faces),
        (a.bones[5].vertices, b.bones[5].vertices),
    ]:
        np.testing.assert_array_equal(x, y)
    assert a.skin.vertices.shape != c.skin.vertices.shape or not np.array_equal(
        a.skin.vertices, c.skin.vertices
    )
    assert not np.isclose(a.skin.enclosed_volume(), c.skin.enclosed_volume(), rtol=1e-6)


def test_a_second_build_loads_the_same_meshes_from_the_cache(tmp_path, monkeypatch):
    """The cache returns bitwise the meshes a fresh build makes; another seed is another entry;
    a truncated entry is built again (and replaced), not trusted."""
    monkeypatch.setenv("DECAYSIM_CACHE_DIR", str(tmp_path))
    fresh = build_asset("arm", seed=5, resolution=0.02, use_cache=False)
    first = build_asset("arm", seed=5, resolution=0.02)
    (entry,) = (tmp_path / "assets").glob("arm-*.npz")
    cached = build_asset("arm", seed=5, resolution=0.02)
    for built in (first, cached):
        for key in ("vertices", "faces", "uvs", "uv_faces"):
            np.testing.assert_array_equal(getattr(built.skin, key), getattr(fresh.skin, key))
        np.testing.assert_array_equal(built.face_chart, fresh.face_chart)
        assert [b.name for b in built.bones] == [b.name for b in fresh.bones]
        for b, f in zip(built.bones, fresh.bones, strict=True):
            np.testing.assert_array_equal(b.vertices, f.vertices)
            np.testing.assert_array_equal(b.faces, f.faces)
    assert cached.skin.name == "arm_skin" and cached.skin_sdf is not None
    build_asset("arm", seed=6, resolution=0.02)
    assert len(list((tmp_path / "assets").glob("arm-*.npz"))) == 2
    entry.write_bytes(entry.read_bytes()[:100])
    again = build_asset("arm", seed=5, resolution=0.02)
    np.testing.assert_array_equal(again.skin.vertices, fresh.skin.vertices)
    assert entry.stat().st_size > 1000


def test_resolution_override_changes_skin_size():
    coarse = build_asset("head", resolution=0.014)
    assert len(coarse.skin.faces) < 0.6 * len(build_asset("head", resolution=0.009).skin.faces)


def test_skin_and_bones_closed_manifold(asset):
    for mesh in [asset.skin, *asset.bones]:
        _check_closed_surface(mesh)


def test_skin_on_analytic_surface(asset):
    edge = np.linalg.norm(np.diff(asset.skin.vertices[asset.skin.faces], axis=1), axis=2).mean()
    assert np.abs(asset.skin_sdf(asset.skin.vertices)).max() < 0.01 * edge
    if asset.bones:
        v = np.vstack([b.vertices for b in asset.bones])
        assert np.abs(asset.bone_sdf(v)).max() < 0.01 * edge
        assert np.all(asset.skin_sdf(v) < 0)


def test_arm_bone_names(arm):
    names = {b.name for b in arm.bones}
    expected = (
        {"radius", "ulna", "carpals"}
        | {f"metacarpal_{i}" for i in range(1, 6)}
        | {"phalanx_1_1", "phalanx_1_2"}
        | {f"phalanx_{i}_{k}" for i in range(2, 6) for k in (1, 2, 3)}
    )
    assert len(arm.bones) == 22 and names == expected


def test_bones_present_except_on_prop(asset):
    assert (asset.bones == [] and asset.bone_sdf is None) == (asset.name == "prop")


def test_flesh_over_bone(asset):
    skin = asset.skin
    for bone in asset.bones:
        sd = igl.signed_distance(bone.vertices, skin.vertices, skin.faces)[0]
        assert -sd.max() >= 1.5e-3, f"{bone.name}: flesh only {-sd.max() * 1e3:.2f} mm"


def test_bones_do_not_touch(asset):
    for i, bone in enumerate(asset.bones):
        others = np.vstack([b.vertices for j, b in enumerate(asset.bones) if j != i])
        sd = igl.signed_distance(others, bone.vertices, bone.faces)[0]
        assert sd.min() > 5e-4, f"{bone.name} is {sd.min() * 1e3:.2f} mm from another bone"


def test_uv_atlas_valid(asset):
    s = asset.skin
    assert s.uvs.min() >= 0 and s.uvs.max() <= 1
    t = s.uvs[s.uv_faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    signed = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert np.all(signed > 0), "flipped or degenerate UV triangles"
    n_cross, self_overlapping = chart_overlaps(s.uvs, s.uv_faces, asset.face_chart, 512)
    assert n_cross == 0 and len(self_overlapping) == 0
    # charts are separated by the gutter: at 1024^2, no texel of one chart (centre inside it)
    # lies within GUTTER_TEXELS (Chebyshev) of a texel of another
    R = 1024
    pixel, face, _ = rasterize_uv(s.uvs, s.uv_faces, R, strict=False, every=True)
    label = np.full(R * R, -1)
    label[pixel] = asset.face_chart[face]
    label = np.pad(label.reshape(R, R), GUTTER_TEXELS, constant_values=-1)
    inner = label[GUTTER_TEXELS:-GUTTER_TEXELS, GUTTER_TEXELS:-GUTTER_TEXELS]
    for dy in range(-GUTTER_TEXELS, GUTTER_TEXELS + 1):
        for dx in range(-GUTTER_TEXELS, GUTTER_TEXELS + 1):
            near = label[GUTTER_TEXELS + dy : R + GUTTER_TEXELS + dy][
                :, GUTTER_TEXELS + dx : R + GUTTER_TEXELS + dx
            ]
            assert not np.any((inner >= 0) & (near >= 0) & (inner != near)), (dx, dy)
    # UVs are continuous inside a chart: faces sharing an edge in one chart share its UV corners
    nb = face_neighbours(s.faces)
    same = asset.face_chart[nb] == asset.face_chart[:, None]
    edge_uv = np.stack([s.uv_faces, np.roll(s.uv_faces, -1, axis=1)], axis=2)[same]  # (k, 2)
    twin_uv = s.uv_faces[nb[same]]  # (k, 3)
    assert np.all((edge_uv[:, :, None] == twin_uv[:, None, :]).any(axis=2))


def test_texel_density(asset):
    s = asset.skin
    d = chart_density(s.vertices, s.faces, s.uvs, s.uv_faces, asset.face_chart)
    ratio = d.max() / d.min()
    if asset.name == "prop":
        assert ratio >= 4.0
    else:
        assert ratio <= 2.0 + 1e-9
    assert asset.face_chart.max() + 1 >= 20


def test_five_separate_fingers(arm):
    v, f = arm.skin.vertices, arm.skin.faces
    palm_centre = np.array([0.311, 0.0, 0.0])
    keep = (np.linalg.norm(v - palm_centre, axis=1) > 0.095) & (v[:, 0] > 0.27)
    assert _components(len(v), f[keep[f].all(axis=1)]) == 5
    length = v[:, 0].max() - v[:, 0].min()
    assert 0.42 < length < 0.48
