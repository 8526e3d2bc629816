"""Surface weathering claims of F17 4.5 (Figs. 15-19) on the ``test`` prop.

* Uniform deposit size (Fig. 15): depositing squares of one world-space size are dropped at
  random flat points of the prop, whose UV atlas is deliberately non-uniform (charts at least
  4x apart in texel density); the world area each deposit writes should not depend on the
  atlas, unlike Guenther et al.'s (2012) one-texel deposits (the control run: the same points
  without the depositing square).
* Rust below the top (Figs. 16-19): the scenario ``validation/weathering_rain_rust.toml``
  rains on the prop; the water flows down and settles, so the rust it makes should lie low:
  its centroid below that of evenly spread rust by :data:`RUST_DROP` of the prop's height. Two
  controls fail by construction or by run: evenly spread rust (drop 0) and rain alone (the
  same rain with flow switched off, so drops settle where they land).
"""

from __future__ import annotations

import copy

import numpy as np

from decaysim.analysis.validation.common import OPERATORS, claim, figure, load_scenario, save_figure

DEPOSIT_SIZE = 0.02
"""Edge of the depositing square [m]."""

DEPOSIT_ATLAS = 1024
"""Atlas resolution of the deposit-size experiment [texels]."""

DEPOSIT_POINTS = 400
"""Number of deposits dropped [1]."""

FLAT_COSINE = 0.95
"""Least normal cosine between a deposit's face and every face within DEPOSIT_SIZE [1]: the
claim concerns flat surface (F17 4.5.4: squares bend over curvature)."""


RUST_DROP = 0.05
"""Least drop [1] of the rust centroid below the centroid of evenly spread rust, as a share of
the prop's height: "below the top" means lower than rust with no preference for any height (a
twentieth of the height, 3 cm on the 0.64 m prop, well above the run-to-run scatter of a
centroid over thousands of deposits)."""

RUST_THRESHOLD = (">=", RUST_DROP)


def _prop(scenario):
    """The scenario's built-in asset (surface, UV charts), without a tet mesh."""
    from decaysim.assets.build import build_asset

    b = scenario.config["body"]
    return build_asset(b["asset"], b["preset"], seed=b["seed"])


def flat_points(mesh, count: int, radius: float, rng):
    """(points, faces, barycentrics) of random surface points (area-uniform) around which the
    surface is flat within ``radius`` [m] (normals within :data:`FLAT_COSINE`)."""
    from scipy.spatial import cKDTree

    tri = mesh.vertices[mesh.faces]
    centroid = tri.mean(1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    area = mesh.face_areas()
    face = rng.choice(len(mesh.faces), 20 * count, p=area / area.sum())
    bary = rng.dirichlet([1, 1, 1], len(face))
    x = np.einsum("kc,kcd->kd", bary, tri[face])
    near = cKDTree(centroid).query_ball_point(x, radius)
    flat = np.array([(normal[nb] @ normal[f]).min() >= FLAT_COSINE for nb, f in zip(near, face)])
    return x[flat][:count], face[flat][:count], bary[flat][:count]


def deposit_areas(prop, mode: str, seed: int = 0) -> np.ndarray:
    """World area [m^2] of the texels each deposit writes, for :class:`Depositor` ``mode``
    (``square`` or ``texel``) at :data:`DEPOSIT_POINTS` random flat points."""
    from decaysim.core.atlas import MaterialAtlas
    from decaysim.solvers.weathering.deposit import Depositor

    mesh = prop.skin
    atlas = MaterialAtlas.for_surface(mesh, ["water"], DEPOSIT_ATLAS)
    x, face, bary = flat_points(mesh, DEPOSIT_POINTS, DEPOSIT_SIZE, np.random.default_rng(seed))
    k = len(x)
    footprint = Depositor(mesh, atlas, mode, ["square"], DEPOSIT_SIZE).footprint(
        x, face, bary, np.full(k, DEPOSIT_SIZE), np.zeros(k, int)
    )
    written = atlas.texel_area.ravel()[footprint.texel] * (footprint.weight > 0)
    return np.bincount(footprint.event, written, minlength=k)


def uniform_deposit_size(prop, out_dir=None) -> dict:
    """Coefficient of variation [1] of the world area written by equal depositing squares."""
    square, texel = deposit_areas(prop, "square"), deposit_areas(prop, "texel")
    cov = {name: float(a.std() / a.mean()) for name, a in (("square", square), ("texel", texel))}
    fig, axes = figure(size=(4.2, 3.0))
    ax = axes[0, 0]
    ax.hist(square / DEPOSIT_SIZE**2, bins=30, alpha=0.7, label=f"square (CoV {cov['square']:.3f})")
    ax.hist(texel / texel.mean(), bins=30, alpha=0.7, label=f"one texel (CoV {cov['texel']:.2f})")
    ax.set_xlabel("deposit area / mean (square: / size^2)")
    ax.legend(fontsize=8)
    picture = save_figure(fig, out_dir, "weathering_deposits.png")
    return claim(
        "weathering.uniform_deposit_size",
        "\"all deposits have a uniform size over the bunny's surface. This also results in a "
        "more even rusting\" (F17 4.5.1, Fig. 15b; one-texel baseline Fig. 15a)",
        cov["square"],
        ("<=", 0.05),
        "1 (coefficient of variation of deposit area)",
        picture,
        control=cov["texel"],
        control_run="one texel per deposit (Guenther et al. 2012): no depositing square",
        mean_area_over_size2=float(square.mean() / DEPOSIT_SIZE**2),
    )


def rust_drop(atlas, z: np.ndarray) -> float:
    """Height [1] of the centroid of evenly spread rust minus that of the atlas' rust, over
    the prop's height ``z`` (vertex heights [m]): 0 for uniform rust, > 0 for rust lying low."""
    w = atlas.texel_area.ravel()
    even = (atlas.texel_position.reshape(-1, 3)[:, 2] * w).sum() / w.sum()
    return float((even - atlas.centroid("rust")[2]) / np.ptp(z))


def rain_alone(params):
    """The weathering parameters with flow switched off: every source's k_f = 0 (its drops
    reflect, bounce or settle where they land; nothing flows)."""
    params = copy.deepcopy(params)
    for source in params.sources:
        source.motion = source.motion * np.array([1.0, 1.0, 0.0])
    return params


def rust_claim(value: float, control: float, picture=None, **details) -> dict:
    """The ``weathering.rust_below_top`` record for drops ``value`` (rain that flows) and
    ``control`` (rain alone) from :func:`rust_drop`."""
    return claim(
        "weathering.rust_below_top",
        "rain water flows down the surface and settles; rust grows where metal and water "
        "meet (F17 4.2, 4.16-4.18, Figs. 16-19): the rust lies lower than evenly spread rust",
        value,
        RUST_THRESHOLD,
        "1 (centroid of even rust - centroid of rust, / prop height)",
        picture,
        control=control,
        control_run="rain alone: flow off (k_f = 0), drops settle where they land",
        **details,
    )


def rust_below_top(scenario, prop, out_dir=None) -> dict:
    """Rust centroid below that of evenly spread rust [1 of the prop's height] after the rain,
    against the same rain with flow off, and against evenly spread rust."""
    from decaysim.solvers.weathering import WeatheringSolver, run_schedule

    phase = scenario.config["phase"][0]
    (params,) = scenario.solver_params()[0]
    steps = int(round(phase["duration_h"] * 3600.0 / phase["dt_s"]))
    z = prop.skin.vertices[:, 2]
    atlases = {}
    for name, p in (("rain", params), ("rain_alone", rain_alone(params))):
        solver = WeatheringSolver(prop.skin, params=p)
        run_schedule(solver, steps, phase["dt_s"])
        atlases[name] = solver.atlas
    even = copy.deepcopy(atlases["rain"])
    even.fill("rust", 1.0)
    fig, axes = figure(1, 2, size=(3.4, 3.2))
    for ax, name in zip(axes[0], atlases):
        ax.imshow(atlases[name]["rust"], origin="lower", cmap="copper")
        ax.set_title(f"rust: {name.replace('_', ' ')}")
        ax.axis("off")
    picture = save_figure(fig, out_dir, "weathering_rust_atlas.png")
    value, control = rust_drop(atlases["rain"], z), rust_drop(atlases["rain_alone"], z)
    return rust_claim(
        value,
        control,
        picture,
        below_rain_alone=value - control,
        even_rust=rust_drop(even, z),
        even_rust_passes=bool(OPERATORS[RUST_THRESHOLD[0]](rust_drop(even, z), RUST_DROP)),
        rust_centroid_height=float((atlases["rain"].centroid("rust")[2] - z.min()) / np.ptp(z)),
    )


def metrics(scenario_dir=None, out_dir=None) -> list[dict]:
    """Every weathering claim, in report order."""
    scenario = load_scenario("weathering_rain_rust", scenario_dir)
    prop = _prop(scenario)
    return [uniform_deposit_size(prop, out_dir), rust_below_top(scenario, prop, out_dir)]
