"""Gamma-ton weathering (F17 4.2): conservation, probabilities, rules, flow, rain-and-rust
render."""

import numpy as np
import pytest

from decaysim.core.config import ConfigError
from decaysim.geometry.surface import SurfaceMesh, save_obj
from decaysim.pipeline.weather import load_config, render_weathered, weather_mesh
from decaysim.solvers.weathering import AgeingRule, WeatheringParams, WeatheringSolver, run_schedule
from decaysim.solvers.weathering.gammatons import DEAD, FLOW, update_probabilities


@pytest.fixture(scope="module")
def prop():
    from decaysim.assets.build import build_asset

    return build_asset("prop", "test")


def plane(size=0.4, n=20, tilt_deg=30.0):
    """A square grid plane [m] tilted about the x axis (rising towards +y), UV = its grid."""
    t = np.linspace(0, 1, n + 1)
    u, v = np.meshgrid(t, t)
    ang = np.radians(tilt_deg)
    y = (v - 0.5) * size
    verts = np.stack([(u - 0.5) * size, y * np.cos(ang), y * np.sin(ang)], -1).reshape(-1, 3)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    uvs = np.stack([u, v], -1).reshape(-1, 2) * 0.98 + 0.01
    return SurfaceMesh(verts, faces, uvs, faces.copy(), name="plane")


RAIN = {
    "atlas": {"channels": ["metal", "rust", "water"], "resolution": 128, "initial": {"metal": 1.0}},
    "transport": {"deposit": {"water": 0.02, "rust": 0.2}, "pickup": {"rust": 0.05}},
    "surface": {"delta": [0.0, 0.4, 0.0005], "gain": {"water": [0.0, 0.0, -0.01]}},
    "tracing": {"segment_length": 0.01, "max_steps": 300, "seed": 1},
    "source": [
        {
            "type": "environment",
            "count": 3000,
            "direction": [0, 0, -1],
            "speed": 3.0,
            "motion": [0.0, 0.02, 0.98],
            "carry": {"water": 1e-5},
            "size": 0.01,
            "splat": "blurred",
        }
    ],
    "rule": [
        {"product": "rust", "rate": 2e-4, "requires": ["metal", "water"], "consume": ["metal"]},
        {"product": "water", "rate": -1e-4, "requires": ["water"]},
    ],
    "render": {"base_channel": "metal", "spp": 4, "width": 48, "height_px": 48},
}


def test_material_conservation_and_probabilities_every_step(prop):
    cfg = {
        **RAIN,
        "source": [
            {
                "type": "disk",
                "position": [0.0, 0.0, 0.75],
                "normal": [0.0, 0.0, -1.0],
                "radius": 0.12,
                "count": 1500,
                "velocity": "normal",
                "speed": 3.0,
                "motion": [0.2, 0.3, 0.5],
                "carry": {"water": 1e-5, "rust": 2e-6},
                "size": 0.01,
            },
            {
                "type": "sphere",
                "position": [0.0, 0.0, 0.8],
                "radius": 0.05,
                "count": 500,
                "velocity": "normal",
                "speed": 2.0,
                "motion": [0.5, 0.3, 0.1],
                "carry": {"water": 3e-6},
                "size": [0.005, 0.02],
                "splat": "splash",
            },
        ],
    }
    solver = WeatheringSolver(prop.skin, params=WeatheringParams.from_dict(cfg))
    checked = []

    def check(s, g):
        L = s.ledger
        live = g.state != DEAD
        carried = g.s[live].sum(0)
        scale = L.emitted.sum()
        assert np.allclose(carried, L.carried, rtol=0, atol=1e-6 * scale)
        assert np.allclose(
            L.emitted, L.carried + L.deposited + L.escaped, rtol=0, atol=1e-6 * scale
        )
        assert np.allclose(
            s.atlas.totals(), L.initial + L.deposited + L.rules, rtol=1e-6, atol=1e-6 * scale
        )
        k = g.k[live]
        assert (k >= 0).all() and (k <= 1).all() and (k.sum(1) <= 1 + 1e-12).all()
        checked.append(len(g))

    stats = solver.trace_pass(on_step=check)
    assert stats.contacts > 500 and stats.deposits > 0 and len(checked) == stats.steps
    L = solver.ledger
    assert np.allclose(L.carried, 0.0, atol=1e-12)
    # the rules over an hour against their closed form (RK4 truncation ~1e-8 at 8 substeps):
    # water decays as exp(-lam_w t); rust grows at lam_r min(metal, water), i.e. lam_r water on
    # every texel where metal stays above the water (metal - water falls to m0 - w0 (r (1 - e)
    # + e), r = lam_r / lam_w, e = exp(-lam_w t)); elsewhere less
    m, area = solver.atlas.flat.copy(), solver.atlas.texel_area.ravel()
    covered = solver.atlas.texel_face.ravel() >= 0
    lam_r, lam_w, t = 2e-4, 1e-4, 3600.0  # RAIN's rules [1/s]
    e, r = np.exp(-lam_w * t), lam_r / lam_w
    solver.apply_rules(t)
    assert L.rules[2] == pytest.approx(-(m[2] * area).sum() * (1.0 - e), rel=1e-6)  # evaporated
    made, expected = solver.atlas.flat[1] - m[1], r * m[2] * (1.0 - e)
    water_below = covered & (m[0] - m[2] * (r * (1.0 - e) + e) > 0)
    assert water_below.sum() > 0.99 * covered.sum() and (m[2, water_below] > 0).sum() > 100
    np.testing.assert_allclose(made[water_below], expected[water_below], rtol=1e-6, atol=1e-15)
    assert (made[covered] <= expected[covered] * (1 + 1e-6) + 1e-15).all()
    assert np.allclose(solver.atlas.totals(), L.initial + L.deposited + L.rules, rtol=1e-6)
    assert L.rules[0] + L.rules[1] == pytest.approx(0.0, abs=1e-9 * L.initial[0])  # metal -> rust


def test_probability_update_bounds():
    rng = np.random.default_rng(0)
    k = rng.dirichlet([1, 1, 1, 1], 10000)[:, :3]
    delta = rng.random((10000, 3))
    new = update_probabilities(k, delta)
    assert (new >= 0).all() and (new <= 1).all() and (new.sum(1) <= 1 + 1e-12).all()
    # eqs. 4.2-4.4 as printed where they keep the sum <= 1 (the thesis' Table 4.5/4.6 values)
    k = np.array([[0.0, 0.2, 0.8]])
    d = np.array([[0.0, 0.4, 0.005]])
    assert np.allclose(update_probabilities(k, d), [[0.0, 0.0, 0.795]])


def test_rust_rule_follows_equations_4_16_to_4_18():
    lam_r, lam_w, w0 = 3e-4, 2e-6, 0.02  # [1/s], [kg/m^2/s], [kg/m^2]
    params = WeatheringParams(
        channels=("metal", "rust", "water"),
        resolution=16,
        initial=np.array([1.0, 0.0, w0]),
        rule_substeps=4,
        rules=[AgeingRule(1, lam_r, (0, 2), (0,)), AgeingRule(2, -lam_w)],
    )
    solver = WeatheringSolver(plane(n=1), params=params)
    texel = np.argwhere(solver.atlas.texel_face >= 0)[0]
    dt, t = 600.0, 0.0
    t_dry = w0 / lam_w
    for _ in range(25):
        solver.apply_rules(dt)
        t += dt
        te = min(t, t_dry)
        rust = lam_r * (w0 * te - 0.5 * lam_w * te**2)
        metal, r, water = solver.atlas.data[:, texel[0], texel[1]]
        assert r == pytest.approx(rust, rel=1e-9)
        assert metal == pytest.approx(1.0 - rust, rel=1e-9)
        assert water == pytest.approx(max(w0 - lam_w * t, 0.0), rel=1e-9, abs=1e-15)


def test_water_flows_down_an_incline_and_settles_below_release():
    release = np.array([0.0, 0.05, 0.3])
    cfg = {
        "atlas": {"channels": ["water"], "resolution": 128},
        "transport": {"deposit": {"water": 0.02}},
        "surface": {"delta": [0.0, 0.4, 0.001]},
        "tracing": {"segment_length": 0.004, "max_steps": 600},
        "source": [
            {
                "type": "point",
                "position": release.tolist(),
                "count": 400,
                "velocity": "fixed",
                "direction": [0, 0, -1],
                "speed": 0.5,
                "motion": [0.0, 0.0, 1.0],
                "carry": {"water": 1e-6},
                "size": 0.008,
            }
        ],
    }
    solver = WeatheringSolver(plane(), params=WeatheringParams.from_dict(cfg))
    solver.trace_pass()
    L = solver.ledger
    assert L.escaped[0] == pytest.approx(0.0, abs=1e-12)  # all of it landed and settled
    assert L.deposited[0] == pytest.approx(L.emitted[0], rel=1e-9)
    assert solver.tracer.records_deposits  # deposits booked by the kernel, recorded in a batch
    assert solver.atlas.totals()[0] == pytest.approx(L.deposited[0], rel=1e-9)
    landing_z = release[1] * np.tan(np.radians(30.0))
    centroid = solver.atlas.centroid("water")
    assert centroid[2] < landing_z - 0.01  # settled well below the landing
    assert centroid[1] < release[1] - 0.02  # moved downhill (-y)
    assert abs(centroid[0]) < 0.01  # straight down the slope


def tube(radius=0.015, length=0.12, n_around=48, n_along=12):
    """A horizontal open tube [m] along x, axis at z = 0; UV = (angle, x) with the seam at
    the bottom (the angle from the top runs from -pi to pi)."""
    t = np.linspace(-np.pi, np.pi, n_around + 1)
    x = np.linspace(-0.5, 0.5, n_along + 1) * length
    theta, xx = np.meshgrid(t, x)
    verts = np.stack([xx, radius * np.sin(theta), radius * np.cos(theta)], -1).reshape(-1, 3)
    idx = np.arange(theta.size).reshape(theta.shape)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    uv = np.stack([(theta + np.pi) / (2 * np.pi), xx / length + 0.5], -1).reshape(-1, 2)
    return SurfaceMesh(verts, faces, uv * 0.98 + 0.01, faces.copy(), name="tube")


def test_water_runs_round_a_pipe_and_drips_off_its_underside():
    """A film on a pipe of radius 1.5 cm (tighter than the flow ray alone can follow,
    h^2 / (2 eps) = 2 cm) runs round its side and drips where the surface faces down
    (``gammatons.DRIP_COSINE``): water lies below the equator down to the drip line, none on the
    underside past it, and what dripped left the scene."""
    cfg = {
        "atlas": {"channels": ["water"], "resolution": 256},
        "transport": {"deposit": {"water": 0.02}},
        "surface": {"delta": [0.0, 0.4, 0.001]},
        "tracing": {"segment_length": 0.004, "max_steps": 400},
        "source": [
            {
                "type": "point",
                "position": [0.0, 0.004, 0.05],
                "count": 300,
                "velocity": "fixed",
                "direction": [0, 0, -1],
                "speed": 0.5,
                "motion": [0.0, 0.0, 1.0],
                "carry": {"water": 1e-6},
                "size": 0.004,
            }
        ],
    }
    solver = WeatheringSolver(tube(), params=WeatheringParams.from_dict(cfg))
    solver.trace_pass()
    atlas = solver.atlas
    p = atlas.texel_position.reshape(-1, 3)
    angle = np.degrees(np.abs(np.arctan2(p[:, 1], p[:, 2])))  # from the top
    water = atlas["water"].ravel() * atlas.texel_area.ravel()
    share = water / water.sum()
    # below the equator down to the drip line (101.5 deg, plus the 2 mm half square): falling
    # off the surface instead (a vertical fall from a point on the upper half lands on the
    # pipe again, so that could wet only the upper half) leaves this dry
    assert share[(angle > 95) & (angle < 125)].sum() > 0.1
    assert share[angle > 135].sum() < 1e-3  # the underside past the drip line stays dry
    assert solver.ledger.escaped[0] > 0.5 * solver.ledger.emitted[0]  # it dripped off


def test_config_errors_name_key_and_range(tmp_path):
    with pytest.raises(
        ConfigError,
        match=r"source\[0\]\.motion = \[0\.4, 0\.4, 0\.4\]: "
        r"k_s \+ k_p \+ k_f = 1\.2 must be <= 1",
    ):
        WeatheringParams.from_dict(
            {**RAIN, "source": [{**RAIN["source"][0], "motion": [0.4, 0.4, 0.4]}]}
        )
    with pytest.raises(
        ConfigError,
        match=r"tracing\.segment_length = -1\.0: out of range; "
        r"allowed: float in \(0, 10\]",
    ):
        WeatheringParams.from_dict({**RAIN, "tracing": {"segment_length": -1}})
    with pytest.raises(
        ConfigError,
        match=r"transport\.deposit\.mud: unknown key; "
        r"allowed keys here: metal, rust, water",
    ):
        WeatheringParams.from_dict({**RAIN, "transport": {"deposit": {"mud": 0.1}}})
    with pytest.raises(
        ConfigError,
        match=r"rule\[0\]\.product = 'iron': unknown choice; "
        r"allowed: one of 'metal', 'rust', 'water'",
    ):
        WeatheringParams.from_dict({**RAIN, "rule": [{"product": "iron", "rate": 1.0}]})
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[atlas]\nchannels = ['water']\nresolution = 4\n[[source]]\ntype = 'point'\ncount = 1\n"
    )
    with pytest.raises(
        ConfigError,
        match=r"bad\.toml: atlas\.resolution = 4: out of range; "
        r"allowed: int in \[16, 8192\]",
    ):
        load_config(bad)


def test_rain_and_rust_on_the_prop_renders_with_rust_below_rain_alone(prop, tmp_path):
    """Flow carries the water, and the rust it makes, down: the rust centroid lies lower than
    with the same rain and flow off (drops settle where they land) by a twentieth of the
    prop's height."""
    from decaysim.analysis.validation.weathering import rain_alone

    params = WeatheringParams.from_dict(RAIN)
    rust = {}
    for name, p in (("rain_alone", rain_alone(params)), ("rain", params)):
        solver = WeatheringSolver(prop.skin, params=p)
        run_schedule(solver, 2, 3600.0)
        rust[name] = solver.atlas.centroid("rust")[2]
    z = prop.skin.vertices[:, 2]
    assert rust["rain_alone"] - rust["rain"] > 0.05 * np.ptp(z)
    paths, image = render_weathered(prop.skin, solver.atlas, params.render, tmp_path)
    assert image.shape == (48, 48, 3) and np.isfinite(image).all() and image.mean() > 0.005
    for key in ("weathered_colour", "normal_map", "coverage", "render"):
        assert (tmp_path / f"{key}.png").exists()


def test_weather_mesh_on_a_user_obj(tmp_path):
    mesh_path = tmp_path / "slab.obj"
    save_obj(plane(n=8), mesh_path)
    config = tmp_path / "rain.toml"
    config.write_text("""
[atlas]
channels = ["water", "moss", "dirt"]
resolution = 64
[transport]
deposit = { water = 0.3, dirt = 0.5 }
[schedule]
passes = 2
dt = 86400.0
[[source]]
type = "quad"
position = [0.0, 0.0, 0.4]
edge_u = [0.3, 0.0, 0.0]
edge_v = [0.0, 0.3, 0.0]
count = 300
velocity = "fixed"
direction = [0.0, 0.0, -1.0]
speed = 2.0
motion = [0.0, 0.3, 0.6]
carry = { water = 1e-5, dirt = 2e-6 }
size = 0.03
splat = "splash"
[[rule]]
product = "moss"
rate = 1e-5
requires = ["water"]
capacity = 0.01
[[rule]]
product = "water"
rate = -1e-5
requires = ["water"]
[render]
spp = 2
width = 32
height_px = 32
""")
    summary = weather_mesh(mesh_path, None, config, tmp_path / "out")
    assert (
        summary["deposits"] > 0 and summary["totals"]["moss"] > 0 and summary["totals"]["dirt"] > 0
    )
    for key in ("atlas", "weathered_colour", "normal_map", "render"):
        assert (tmp_path / "out").joinpath(summary[key].split("/")[-1]).exists()


def test_solver_step_reads_and_writes_state_atlas():
    from decaysim.core.body import BodyState

    cfg = {
        "atlas": {"channels": ["water", "moss"], "resolution": 32},
        "transport": {"deposit": {"water": 0.5}},
        "source": [
            {
                "type": "point",
                "position": [0.0, 0.0, 0.3],
                "count": 50,
                "velocity": "fixed",
                "direction": [0, 0, -1],
                "motion": [0.0, 0.5, 0.5],
                "carry": {"water": 1e-6},
            }
        ],
        "rule": [{"product": "moss", "rate": 1e-3, "requires": ["water"]}],
    }
    solver = WeatheringSolver(plane(), params=WeatheringParams.from_dict(cfg))
    state = BodyState()
    solver.step(state, 60.0)
    assert set(state.atlas_material) == {"water", "moss"}
    moss, water = state.atlas_material["moss"], state.atlas_material["water"]
    area = solver.atlas.texel_area
    assert moss.shape == (32, 32) and (water * area).sum() > 0
    # moss grows at 1e-3 / s times the water (constant over the step: no rule removes it)
    assert (moss * area).sum() == pytest.approx(1e-3 * 60.0 * (water * area).sum(), rel=1e-9)
    state.atlas_material["water"][:] = 0.0  # the state is the source of truth
    deposited = solver.ledger.deposited[0]
    solver.step(state, 0.0)
    added = solver.ledger.deposited[0] - deposited
    assert added > 0
    assert solver.atlas.totals()[0] == pytest.approx(added, rel=1e-9)


def test_deposit_relief_tilts_the_shading_normal():
    """A flat relief leaves the weathered surface's shading unchanged; a sloped one changes it."""
    from decaysim.core.backend import mitsuba

    mi = mitsuba()  # the plugin modules bind to the variant: set it before importing them
    from decaysim.render.scene import surface_mesh, weathered_bsdf

    R = 32
    surface = plane(tilt_deg=0.0)
    flat = np.zeros((R, R, 3))
    flat[..., 2] = 1.0
    sloped = np.zeros((R, R, 3))
    sloped[..., 0], sloped[..., 2] = np.sin(0.6), np.cos(0.6)
    maps = {
        "albedo": np.full((R, R, 3), 0.5),
        "deposit": np.full((R, R, 3), 0.4),
        "coverage": np.full((R, R), 0.7),
        "wetness": np.zeros((R, R)),
    }

    def render(bsdf):
        scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "direct"},
                "sensor": {
                    "type": "perspective",
                    "fov": 30,
                    "to_world": mi.ScalarTransform4f().look_at(
                        origin=[0, 0, 1.2], target=[0, 0, 0], up=[0, 1, 0]
                    ),
                    "film": {
                        "type": "hdrfilm",
                        "width": 24,
                        "height": 24,
                        "rfilter": {"type": "box"},
                    },
                    "sampler": {"type": "independent", "sample_count": 16},
                },
                "light": {
                    "type": "directional",
                    "direction": [0.6, 0.0, -0.8],
                    "irradiance": {"type": "rgb", "value": 3.0},
                },
                "surface": surface_mesh(surface, bsdf=bsdf, name="surface"),
            }
        )
        return np.asarray(mi.render(scene, seed=0))

    with_flat = weathered_bsdf({**maps, "normal": flat}, base="dielectric")
    plain = render(with_flat["bsdf"])
    assert with_flat["type"] == "normalmap"
    assert np.allclose(render(with_flat), plain, rtol=1e-3, atol=1e-4)
    tilted = render(weathered_bsdf({**maps, "normal": sloped}, base="dielectric"))
    assert abs(tilted.mean() - plain.mean()) > 0.05 * plain.mean()


def test_tracing_follows_the_deformed_skin():
    """Moving the skin (``state.skin_vertex_position``) moves contacts and deposits with it."""
    from decaysim.core.body import BodyState

    offset = np.array([0.053, 0.0, -0.05])  # [m], off the grid lines
    cfg = {
        "atlas": {"channels": ["water"], "resolution": 128},
        "transport": {"deposit": {"water": 0.02}},
        "surface": {"delta": [0.0, 0.4, 0.001]},
        "tracing": {"segment_length": 0.004, "max_steps": 200},
        "source": [
            {
                "type": "point",
                "position": [0.0, 0.05, 0.3],
                "count": 200,
                "velocity": "fixed",
                "direction": [0, 0, -1],
                "speed": 0.5,
                "motion": [0.0, 0.0, 1.0],
                "carry": {"water": 1e-6},
                "size": 0.008,
            }
        ],
    }
    surface = plane()
    centroids, contacts = [], []
    for shift in (np.zeros(3), offset):
        solver = WeatheringSolver(surface, params=WeatheringParams.from_dict(cfg))
        scene = solver.tracer.scene
        state = BodyState(skin_vertex_position=surface.vertices + shift)
        solver.step(state, 0.0)
        assert solver.tracer.scene is scene  # vertices moved, scene kept
        centroids.append(solver.atlas.centroid("water"))  # rest-skin (material) coordinates
        flowing = []
        solver.trace_pass(
            on_step=lambda s, g, flowing=flowing: flowing.append(g.p[g.state == FLOW])
        )
        contacts.append(np.concatenate(flowing))
    # the particles land where the moved plane is: x - dx on the rest skin
    assert centroids[1][0] == pytest.approx(centroids[0][0] - offset[0], abs=0.01)
    # flowing particles lie on the moved plane z = y tan(30 deg) + dz
    for shift, p in zip((np.zeros(3), offset), contacts):
        assert len(p) > 100
        assert (
            np.abs(p[:, 2] - (p[:, 1] - shift[1]) * np.tan(np.radians(30.0)) - shift[2]).max()
            < 1e-3
        )
