"""Time since death from region colours over a family of runs (``analysis.photo.inverse``): a
synthetic livor family through the skin model, whose true run and times must be recovered."""

import json

import numpy as np
import pytest

from decaysim.analysis.photo.inverse import estimate_times
from decaysim.optics.appearance.skin import spectrum_to_rgb
from decaysim.optics.colour import linear_srgb_to_lab
from decaysim.optics.skin_fit import colour_grid, observed_reflectance
from decaysim.optics.skin_optics import SkinState

TIMES_H = np.arange(0.0, 12.01, 0.5)
TAUS_H = (1.0, 2.0, 3.0, 5.0)  # pooling time constants of the family's runs [h]


def livor_lab(t_h, tau_h):
    """Region colour of a livor-like trajectory: dermal blood pooling towards 0.15 with time
    constant tau, oxygen saturation falling with 4 h; CIE Lab through the skin model."""
    t = np.asarray(t_h, float)
    state = SkinState(
        melanosome_fraction=0.03,
        blood_fraction=0.02 + 0.13 * (1 - np.exp(-t / tau_h)),
        oxygen_saturation=0.75 * np.exp(-t / 4.0),
    )
    wl = colour_grid()
    return linear_srgb_to_lab(spectrum_to_rgb(observed_reflectance(state, wl), wl))


@pytest.fixture(scope="module")
def family():
    return np.stack([livor_lab(TIMES_H, tau) for tau in TAUS_H])


def test_true_times_lie_in_the_intervals_and_the_true_run_wins(family):
    rng = np.random.default_rng(6)
    true_times = (1.0, 3.0, 8.0)
    observations = [
        {"lab": livor_lab(t, 2.0) + rng.normal(0, 0.2, 3), "sigma_dE00": 0.5} for t in true_times
    ]
    result = estimate_times(
        observations, times_h=TIMES_H, lab=family, parameters=[{"tau_h": t} for t in TAUS_H]
    )
    assert result["runs"][result["best_run"]]["parameters"] == {"tau_h": 2.0}
    for truth, estimate in zip(true_times, result["observations"]):
        low, high = estimate["interval_95_h"]
        assert low <= truth <= high, (truth, estimate)
        assert estimate["interval_width_h"] == pytest.approx(high - low)
    assert all(estimate["informative"] for estimate in result["observations"])
    # the colour changes fast early and saturates: the later, the wider the interval
    widths = [estimate["interval_width_h"] for estimate in result["observations"]]
    assert widths[0] < widths[1] < widths[2]


def test_a_known_time_constrains_the_run(family):
    """Control: one observation at an unknown time cannot tell the runs apart as sharply as the
    same observation with its time known."""
    obs = {"lab": livor_lab(1.5, 3.0), "sigma_dE00": 0.5}
    unknown = estimate_times([obs], times_h=TIMES_H, lab=family)
    known = estimate_times([{**obs, "time_h": 1.5}], times_h=TIMES_H, lab=family)
    assert known["best_run"] == 2
    assert known["runs"][2]["posterior"] > unknown["runs"][2]["posterior"] + 0.2
    assert known["observations"][0] == {"time_h": 1.5, "best_dE00": pytest.approx(0, abs=0.05)}


def test_bad_family_or_observation_is_refused(family):
    obs = [{"lab": [50.0, 20.0, 15.0], "sigma_dE00": 0.5}]
    with pytest.raises(ValueError, match="lab must have shape"):
        estimate_times(obs, times_h=TIMES_H, lab=family[:, :-1])
    with pytest.raises(ValueError, match="sigma_dE00 must be > 0"):
        estimate_times([{**obs[0], "sigma_dE00": 0}], times_h=TIMES_H, lab=family)
    with pytest.raises(ValueError, match="outside the family's span"):
        estimate_times([{**obs[0], "time_h": 20.0}], times_h=TIMES_H, lab=family)


LIVOR_TOML = """
name = "livor-family"
[body]
asset = "arm"
preset = "test"
orientation_axis = [1.0, 0.0, 0.0]
orientation_deg = 180.0
[environment]
gravity = [0.0, 0.0, -9.81]
[[phase]]
process = "livor"
duration_h = 9.0
dt_s = 60.0
[phase.params]
sedimentation_velocity = {velocity}
[[event]]
at_h = 0.0
action = "lay_on_surface"
[output]
every_steps = 60
checkpoint_every_steps = 540
texture_resolution = 32
"""


@pytest.fixture(scope="module")
def livor_runs(tmp_path_factory):
    """Livor runs of the supine arm (test preset) at three sedimentation velocities [m/s]."""
    from decaysim.pipeline.scenario import Scenario, run_scenario

    folder = tmp_path_factory.mktemp("livor_family")
    runs = {}
    for velocity in (1.5e-7, 3e-7, 6e-7):
        scene = folder / f"v{velocity}.toml"
        scene.write_text(LIVOR_TOML.format(velocity=velocity))
        run_scenario(Scenario.load(scene), folder / f"v{velocity}", show_progress=False)
        runs[velocity] = folder / f"v{velocity}"
    return runs


REGION = "dependent forearm"
SECOND = {"position": (0.12, -0.1, 0.5), "fov": 40.0}  # a second camera [m], rest frame


@pytest.fixture(scope="module")
def truth_renders(livor_runs, tmp_path_factory):
    """Film renders (the ``render`` default) of the 3e-7 m/s run at 1, 3 and 8 h from a second
    camera (another position, distance and field of view than the family's dependent view), and
    at 3 h from the dependent view, under a uniform white environment (light like a chart's, so
    the linear render is what a chart-corrected photograph shows); each with the mask of the
    dependent forearm from the label pass."""
    from test_compare import write_png

    from decaysim.analysis.photo.regions import body_region_labels
    from decaysim.core.backend import mitsuba
    from decaysim.io.run_folder import RunFolder
    from decaysim.pipeline.pictures import render_run
    from decaysim.render.camera import Camera

    folder = tmp_path_factory.mktemp("truth_renders")
    white = folder / "white.exr"
    mitsuba().Bitmap(np.ones((8, 16, 3), np.float32)).write(str(white))
    run = RunFolder.open(livor_runs[3e-7])
    renders = {}
    for name, camera, times in (
        ("second", Camera(**SECOND), (1.0, 3.0, 8.0)),
        ("dependent", Camera(view="dependent"), (3.0,)),
    ):
        out = folder / name
        render_run(
            run.path,
            spp=16,
            resolution=(120, 90),
            times_h=list(times),
            camera=camera,
            envmap=white,
            out=out,
            progress=False,
        )
        labels = body_region_labels(run.path, [REGION], shape=(90, 120), camera=camera)
        write_png(folder / f"{name}_mask.png", labels.astype(np.uint8))
        for t, output in zip(times, run.select(times_h=list(times))):
            renders[name, t] = out / f"step_{output['step']:06d}.exr"
        renders[name, "mask"] = folder / f"{name}_mask.png"
    return renders


@pytest.fixture(scope="module")
def reference_family(livor_runs):
    """The family from reference renders: the runs at 1.5e-7 and 6e-7 m/s, every output from
    the dependent view (:func:`render_family`)."""
    from decaysim.analysis.photo.inverse import render_family

    return render_family(
        [livor_runs[v] for v in (1.5e-7, 6e-7)], body_region=REGION, camera="dependent"
    )


def test_renders_of_a_livor_run_give_time_intervals_that_contain_the_true_times(
    livor_runs, truth_renders, reference_family
):
    """Family: reference renders of the runs at 1.5e-7 and 6e-7 m/s from the dependent view.
    Observed: film renders of the 3e-7 m/s run (not in the family) at 1, 3 and 8 h from a second
    camera, the dependent forearm found on both by the label pass (not pixel-aligned).

    Control: the same observations against the family of the runs' field textures (the per-texel
    layered model, no light between neighbouring skin) fit worse: the film's subsurface light
    and the texture filtering lighten the patchy livid region by 1-2 dE00."""
    from decaysim.analysis.compare import read_label_mask, read_linear_rgb
    from decaysim.analysis.photo.inverse import family_from_runs
    from decaysim.optics.colour import linear_srgb_to_lab

    family = reference_family
    assert np.allclose(family["times_h"], np.arange(1.0, 9.01, 1.0))
    mask = read_label_mask(truth_renders["second", "mask"]) > 0
    true_times = (1.0, 3.0, 8.0)
    observations = [
        {
            "lab": linear_srgb_to_lab(read_linear_rgb(truth_renders["second", t])[mask].mean(0)),
            "sigma_dE00": 0.5,
        }
        for t in true_times
    ]
    result = estimate_times(observations, times_h=family["times_h"], lab=family["lab"])
    for t, estimate in zip(true_times, result["observations"]):
        low, high = estimate["interval_95_h"]
        assert low <= t <= high, (t, estimate)
        assert estimate["informative"]
    textures = family_from_runs([livor_runs[v] for v in (1.5e-7, 6e-7)], body_region=REGION)
    control = estimate_times(observations, times_h=textures["times_h"], lab=textures["lab"])
    fits = [[o["best_dE00"] for o in r["observations"]] for r in (result, control)]
    assert np.mean(fits[0]) < np.mean(fits[1])
    with pytest.raises(ValueError, match="do not match the UV region"):
        family_from_runs([livor_runs[3e-7]], uv_region=np.ones((16, 16), bool))


def test_measure_and_estimate_clis_resolve_the_named_region_on_renders(
    livor_runs, truth_renders, tmp_path, capsys
):
    """``decaysim measure --render-region``: the 3 h renders from two cameras compare at
    < 1 dE00 with the region found on the render by name; ``decaysim estimate --runs
    --body-region --family-view``: the second camera's 3 h render as the photograph against
    the family rendered from the dependent view gives an interval that holds 3 h."""
    from decaysim.cli import main

    run = str(livor_runs[3e-7])
    photo = [
        "--photo",
        str(truth_renders["second", 3.0]),
        "--mask",
        str(truth_renders["second", "mask"]),
        "--colorchecker",
        "off",
    ]
    measure = [
        "measure",
        *photo,
        "--render",
        str(truth_renders["dependent", 3.0]),
        "--render-region",
        REGION,
    ]
    assert main([*measure, "--out", str(tmp_path / "m")]) == 2  # no --run
    assert "--render-region needs --run" in capsys.readouterr().err
    assert (
        main([*measure, "--run", run, "--render-camera", "dependent", "--out", str(tmp_path / "m")])
        == 0
    )
    region = json.loads(capsys.readouterr().out)["regions"]["1"]
    assert region["dE00_of_means"] < 1 and region["render"]["n_pixels"] > 100
    bad = [*measure[:-1], "elbow", "--run", run, "--out", str(tmp_path / "b")]
    assert main(bad) == 2 and "body region 'elbow': allowed" in capsys.readouterr().err
    args = [
        "estimate",
        *photo,
        "--runs",
        str(livor_runs[1.5e-7]),
        str(livor_runs[6e-7]),
        "--out",
        str(tmp_path / "t"),
    ]
    assert main([*args, "--sigma-de", "0.5"]) == 2  # no region of the runs
    assert "--runs needs --uv-region" in capsys.readouterr().err
    assert main([*args, "--body-region", REGION, "--family-view", "dependent"]) == 2  # no sigma
    assert "give the colour uncertainty" in capsys.readouterr().err
    rendered = [*args, "--body-region", REGION, "--family-view", "dependent"]
    assert main([*rendered, "--sigma-de", "0.5"]) == 0
    printed = json.loads(capsys.readouterr().out)
    low, high = printed["observations"][0]["interval_95_h"]
    assert low <= 3.0 <= high
    assert (tmp_path / "t" / "time.png").stat().st_size > 1000
