"""Depositing squares (F17 4.3): uniform world-space size, seam-safe polygons, splats, exchange."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from decaysim.core.atlas import MaterialAtlas
from decaysim.geometry.uv_atlas import chart_density
from decaysim.solvers.weathering.deposit import (
    BUILTIN_SPLATS,
    Depositor,
    builtin_splat,
    load_splat,
)

SIZE = 0.02  # depositing square edge [m]
RESOLUTION = 1024


@pytest.fixture(scope="module")
def prop():
    from decaysim.assets.build import build_asset

    return build_asset("prop", "test")


@pytest.fixture(scope="module")
def atlas(prop):
    return MaterialAtlas.for_surface(prop.skin, ["water"], RESOLUTION)


def _face_normals(mesh):
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return tri.mean(1), n / np.linalg.norm(n, axis=1, keepdims=True)


def _flat_points(mesh, n_points, radius, rng):
    """Random surface points around which the surface is flat within ``radius`` (F17 4.5.4)."""
    centroid, normal = _face_normals(mesh)
    area = mesh.face_areas()
    face = rng.choice(len(mesh.faces), 20 * n_points, p=area / area.sum())
    bary = rng.dirichlet([1, 1, 1], len(face))
    x = np.einsum("kc,kcd->kd", bary, mesh.vertices[mesh.faces[face]])
    near = cKDTree(centroid).query_ball_point(x, radius)
    flat = np.array([(normal[nb] @ normal[f]).min() >= 0.95 for nb, f in zip(near, face)])
    return x[flat][:n_points], face[flat][:n_points], bary[flat][:n_points]


def _areas(fp, atlas, k):
    """World area [m^2] of the texels each event wrote."""
    return np.bincount(fp.event, atlas.texel_area.ravel()[fp.texel] * (fp.weight > 0), minlength=k)


def test_uniform_deposit_size_squares_vs_one_texel(prop, atlas):
    mesh = prop.skin
    rng = np.random.default_rng(0)
    x, face, bary = _flat_points(mesh, 400, SIZE, rng)
    density = chart_density(mesh.vertices, mesh.faces, mesh.uvs, mesh.uv_faces, prop.face_chart)
    hit_density = density[prop.face_chart[face]]
    assert hit_density.max() / hit_density.min() >= 4.0  # charts >= 4x apart are sampled
    k = len(x)
    sizes, splats = np.full(k, SIZE), np.zeros(k, int)
    square = Depositor(mesh, atlas, "square", ["square"], SIZE).footprint(
        x, face, bary, sizes, splats
    )
    texel = Depositor(mesh, atlas, "texel", ["square"], SIZE).footprint(
        x, face, bary, sizes, splats
    )
    a_square, a_texel = _areas(square, atlas, k), _areas(texel, atlas, k)
    cv_square = a_square.std() / a_square.mean()
    cv_texel = a_texel.std() / a_texel.mean()
    assert cv_square <= 0.05, cv_square
    assert cv_texel > 0.5, cv_texel
    assert abs(a_square.mean() / SIZE**2 - 1) < 0.05


def _seam_point(prop):
    """Midpoint of an edge between two charts lying in a flat region, and a face on each side."""
    mesh = prop.skin
    centroid, normal = _face_normals(mesh)
    from decaysim.geometry.uv_atlas import face_neighbours

    nb = face_neighbours(mesh.faces)
    tree = cKDTree(centroid)
    for f in range(len(mesh.faces)):
        for e in range(3):
            g = nb[f, e]
            if prop.face_chart[g] == prop.face_chart[f] or normal[f] @ normal[g] < 0.99:
                continue
            a, b = mesh.vertices[mesh.faces[f, e]], mesh.vertices[mesh.faces[f, (e + 1) % 3]]
            x = 0.5 * (a + b)
            near = tree.query_ball_point(x, SIZE)
            if (normal[near] @ normal[f]).min() >= 0.97:
                return x, f
    raise AssertionError("no flat seam on the prop")


def _charts(prop, atlas, fp):
    """Charts holding the texels of a footprint."""
    return np.unique(prop.face_chart[atlas.texel_face.ravel()[fp.texel]])


def test_deposit_across_seam_matches_one_inside_a_chart(prop, atlas):
    mesh = prop.skin
    x_seam, f_seam = _seam_point(prop)
    bary_seam = np.linalg.lstsq(mesh.vertices[mesh.faces[f_seam]].T, x_seam, rcond=None)[0]
    rng = np.random.default_rng(3)
    x_in, f_in, b_in = _flat_points(mesh, 50, SIZE, rng)
    square = Depositor(mesh, atlas, "square", ["square"], SIZE)
    inside = next(
        i
        for i in range(len(x_in))
        if len(_charts(prop, atlas, square.footprint(*_one(x_in, f_in, b_in, i)))) == 1
    )
    results = []
    for x, f, b in ((x_seam, f_seam, bary_seam), (x_in[inside], f_in[inside], b_in[inside])):
        event = (x[None], np.array([f]), b[None], np.array([SIZE]), np.array([0]))
        atlas.data[:] = 0.0
        fp = Depositor(mesh, atlas, "square", ["round"], SIZE).footprint(*event)
        square.exchange(fp, np.array([[1e-6]]), np.zeros((1, 1)))
        written = np.flatnonzero(atlas.flat[0] > 0)
        charts = _charts(prop, atlas, fp)
        assert set(np.unique(prop.face_chart[atlas.texel_face.ravel()[written]])) <= set(charts)
        results.append((atlas.totals()[0], _areas(fp, atlas, 1)[0], len(charts)))
    (amount_s, _, n_charts_s), (amount_i, _, _) = results
    assert n_charts_s >= 2  # the square really straddles the seam
    assert amount_s == pytest.approx(amount_i, rel=0.02)
    # Footprint areas: one pair differs by the texel sampling of the disc's rim (2 % sd at
    # 1024^2); over 300 flat points the footprints that straddle seams and those inside one
    # chart cover the same mean area within 1 %.
    x, f, b = _flat_points(mesh, 300, SIZE, np.random.default_rng(5))
    k = len(x)
    fp = Depositor(mesh, atlas, "square", ["round"], SIZE).footprint(
        x, f, b, np.full(k, SIZE), np.zeros(k, int)
    )
    area = _areas(fp, atlas, k)
    chart = prop.face_chart[atlas.texel_face.ravel()[fp.texel]]
    pairs = np.unique(np.stack([fp.event, chart], 1), axis=0)
    straddles = np.bincount(pairs[:, 0], minlength=k) >= 2
    assert straddles.sum() >= 20 and (~straddles).sum() >= 20
    assert area[straddles].mean() == pytest.approx(area[~straddles].mean(), rel=0.01)


def test_square_footprint_is_the_texels_under_the_square(prop, atlas):
    """Brute force over every chart texel: on flat surface the kernel's footprint is exactly the
    texels whose world point lies in the square's box (|a|, |b|, |h| <= d/2 in the (e, v, n)
    frame of the hit face), seams included."""
    mesh = prop.skin
    x, face, bary = _flat_points(mesh, 40, SIZE, np.random.default_rng(11))
    x_seam, f_seam = _seam_point(prop)
    b_seam = np.linalg.lstsq(mesh.vertices[mesh.faces[f_seam]].T, x_seam, rcond=None)[0]
    x, face, bary = np.vstack([x, x_seam]), np.append(face, f_seam), np.vstack([bary, b_seam])
    size = np.random.default_rng(12).uniform(0.3, 1.0, len(x)) * SIZE
    dep = Depositor(mesh, atlas, "square", ["square"], SIZE)
    fp = dep.footprint(x, face, bary, size, np.zeros(len(x), int))
    covered = np.flatnonzero(atlas.texel_face.ravel() >= 0)
    p = atlas.texel_position.reshape(-1, 3)[covered]
    for i in range(len(x)):
        n, e = dep.normal[face[i]], dep.edge[face[i]]
        abh = (p - x[i]) @ np.stack([e, np.cross(n, e), n], axis=1)
        expected = covered[(np.abs(abh) <= 0.5 * size[i]).all(1)]
        got = np.sort(fp.texel[fp.event == i])
        assert len(expected) > 0
        np.testing.assert_array_equal(got, expected)


def _one(x, face, bary, i):
    """Event ``i`` as a batch of one square of edge SIZE."""
    return x[i : i + 1], face[i : i + 1], bary[i : i + 1], np.array([SIZE]), np.array([0])


def test_splats_builtin_and_from_image(tmp_path):
    for name in BUILTIN_SPLATS:
        s = builtin_splat(name)
        assert s.shape == (64, 64) and s.min() >= 0 and s.max() <= 1 and s.sum() > 0
    from decaysim.core.backend import mitsuba

    mi = mitsuba()
    image = np.zeros((32, 32, 1), np.float32)
    image[8:24, 8:24] = 1.0
    path = tmp_path / "stencil.exr"
    mi.Bitmap(image).write(str(path))
    s = load_splat(path)
    assert s.shape == (64, 64) and s[32, 32] == pytest.approx(1.0) and s[2, 2] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="neither built in"):
        load_splat("no-such-splat")


def test_exchange_conserves_material(prop, atlas):
    mesh = prop.skin
    rng = np.random.default_rng(5)
    x, face, bary = _flat_points(mesh, 200, SIZE, rng)
    k = len(x)
    dep = Depositor(mesh, atlas, "square", ["blurred", "splash"], SIZE)
    atlas.data[:] = 0.0
    atlas.fill("water", 0.01)
    before = atlas.totals()[0]
    fp = dep.footprint(x, face, bary, rng.uniform(0.005, SIZE, k), rng.integers(0, 2, k))
    give = rng.uniform(0, 1e-5, (k, 1))
    picked = dep.exchange(fp, give, np.full((k, 1), 0.4))
    assert (atlas.data >= 0).all()
    assert atlas.totals()[0] == pytest.approx(before + give.sum() - picked.sum(), rel=1e-9)
    # each event takes 0.4 S of the 0.01 kg/m^2 of each texel: 0.4 * 0.01 * norm, scaled down
    # only where overlapping events together ask for more than all of a texel
    asked = 0.4 * 0.01 * fp.norm
    crowded = np.bincount(fp.texel, 0.4 * fp.weight, minlength=atlas.flat.shape[1]) > 1.0
    alone = np.bincount(fp.event, crowded[fp.texel], minlength=k) == 0
    assert alone.sum() >= k // 2
    np.testing.assert_allclose(picked[alone, 0], asked[alone], rtol=1e-12)
    assert (picked[:, 0] <= asked * (1 + 1e-12)).all() and (picked[~alone, 0] < asked[~alone]).all()
