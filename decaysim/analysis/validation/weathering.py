"""Surface weathering claims of F17 4.5 (Figs. 15-19) on the ``test`` prop.

* Uniform deposit size (Fig. 15): depositing squares of one world-space size are dropped at
  random flat points of the prop, whose UV atlas is deliberately non-uniform (charts at least
  4x apart in texel density); the world area each deposit writes should not depend on the
  atlas, unlike Guenther et al.'s (2012) one-texel deposits (the control run: the same points
  without the depositing square).
* Rust below the top (Figs. 16-19): the scenario ``validation/weathering_rain_rust.toml``
  rains on the prop; the water flows down and settles, so the rust it makes should lie lower
  than the rust the same rain makes with flow switched off (the control run, "rain alone":
  drops settle where they land): its centroid below the control's by :data:`RUST_DROP` of the
  prop's height. The control run measured the same way (against itself) gives 0 and fails.
  The drop below evenly spread rust is reported as context: vertical rain never reaches part
  of the prop (the flange underside, the body below the ring), so evenly spread rust is not
  what any rain makes with flow off, and is no control run of the flow.
"""

from __future__ import annotations

import copy

import numpy as np

from decaysim.analysis.validation.common import claim, figure, load_scenario, save_figure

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
"""Least drop [1] of the rust centroid with flow below the centroid of the rust the same rain
makes with flow off, as a share of the prop's height (a twentieth of the height, 3 cm on the
0.64 m prop, well above the run-to-run scatter of a centroid over thousands of deposits)."""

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


def rust_height(atlas, z: np.ndarray) -> float:
    """Height [1] of the atlas' rust centroid above the prop's lowest point, over the prop's
    height ``z`` (vertex heights [m])."""
    return float((atlas.centroid("rust")[2] - z.min()) / np.ptp(z))


def even_height(atlas, z: np.ndarray) -> float:
    """Height [1] of the centroid of evenly spread rust (every chart texel by its area), as
    :func:`rust_height`."""
    w = atlas.texel_area.ravel()
    even = (atlas.texel_position.reshape(-1, 3)[:, 2] * w).sum() / w.sum()
    return float((even - z.min()) / np.ptp(z))


def rust_drop(atlas, reference, z: np.ndarray) -> float:
    """Drop [1] of the rust centroid of ``atlas`` below that of ``reference`` (an atlas), over
    the prop's height ``z`` (vertex heights [m]): 0 for the same rust, > 0 where it lies lower."""
    return rust_height(reference, z) - rust_height(atlas, z)


def rain_alone(params):
    """The weathering parameters with flow switched off: every source's k_f = 0 (its drops
    reflect, bounce or settle where they land; nothing flows)."""
    params = copy.deepcopy(params)
    for source in params.sources:
        source.motion = source.motion * np.array([1.0, 1.0, 0.0])
    return params


def rust_claim(value: float, control: float, picture=None, **details) -> dict:
    """The ``weathering.rust_below_top`` record: ``value`` is the :func:`rust_drop` of the rust
    with flow below the control run's (rain alone), ``control`` that of the control run below
    itself (0: the claim fails on it by its margin)."""
    return claim(
        "weathering.rust_below_top",
        "rain water flows down the surface and settles; rust grows where metal and water "
        "meet (F17 4.2, 4.16-4.18, Figs. 16-19): the rust lies lower than the same rain "
        "leaves it without flow",
        value,
        RUST_THRESHOLD,
        "1 (centroid of rust with flow off - centroid of rust with flow, / prop height)",
        picture,
        control=control,
        control_run="rain alone: flow off (k_f = 0), drops settle where they land",
        **details,
    )


def rust_below_top(scenario, prop, out_dir=None) -> dict:
    """Rust centroid with flow below that of the same rain with flow off [1 of the prop's
    height]; the control run (flow off) is measured against itself. Evenly spread rust is
    reported as context (``below_even_rust``, ``rain_alone_below_even_rust``)."""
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
    fig, axes = figure(1, 2, size=(3.4, 3.2))
    for ax, name in zip(axes[0], atlases):
        ax.imshow(atlases[name]["rust"], origin="lower", cmap="copper")
        ax.set_title(f"rust: {name.replace('_', ' ')}")
        ax.axis("off")
    picture = save_figure(fig, out_dir, "weathering_rust_atlas.png")
    rain, alone = atlases["rain"], atlases["rain_alone"]
    even = even_height(rain, z)
    return rust_claim(
        rust_drop(rain, alone, z),
        rust_drop(alone, alone, z),
        picture,
        rust_centroid_height=rust_height(rain, z),
        rain_alone_centroid_height=rust_height(alone, z),
        even_rust_centroid_height=even,
        below_even_rust=even - rust_height(rain, z),
        rain_alone_below_even_rust=even - rust_height(alone, z),
    )


def metrics(scenario_dir=None, out_dir=None) -> list[dict]:
    """Every weathering claim, in report order."""
    scenario = load_scenario("weathering_rain_rust", scenario_dir)
    prop = _prop(scenario)
    return [uniform_deposit_size(prop, out_dir), rust_below_top(scenario, prop, out_dir)]
