"""The command line on user meshes: build, info, and clear errors for bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ellipsoid

from decaysim.cli import main
from decaysim.geometry.surface import SurfaceMesh, load_obj, save_obj

INFO_KEYS = {
    "skin_vertices",
    "skin_triangles",
    "tet_nodes",
    "tets",
    "edges",
    "flesh_nodes",
    "bone_nodes",
    "boundary_faces",
    "inverted_tets",
    "min_dihedral_deg",
    "volume_tets",
    "volume_skin",
}


def test_build_and_info_from_user_meshes(tmp_path, capsys):
    save_obj(ellipsoid((0.04, 0.04, 0.12), name="skin"), tmp_path / "skin.obj")
    save_obj(ellipsoid((0.01, 0.01, 0.06), resolution=16), tmp_path / "bone.obj")
    out = tmp_path / "body.npz"
    assert (
        main(
            [
                "body",
                "build",
                "--skin",
                str(tmp_path / "skin.obj"),
                "--bone",
                str(tmp_path / "bone.obj"),
                "--edge-length",
                "0.012",
                "--envelope",
                "0.0005",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert main(["body", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert INFO_KEYS <= info.keys()
    assert info["inverted_tets"] == 0 and info["bone_nodes"] > 0 and info["flesh_nodes"] > 0
    assert info["flesh_nodes"] + info["bone_nodes"] == info["tet_nodes"]
    assert abs(info["volume_tets"] / info["volume_skin"] - 1) < 0.01


def test_bad_mesh_error_names_file_and_element(tmp_path, capsys):
    skin = ellipsoid((0.04, 0.04, 0.12))
    broken = SurfaceMesh(skin.vertices, skin.faces[1:], name="x")
    save_obj(broken, tmp_path / "holey.obj")
    code = main(
        [
            "body",
            "build",
            "--skin",
            str(tmp_path / "holey.obj"),
            "--edge-length",
            "0.01",
            "--out",
            str(tmp_path / "b.npz"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "holey.obj: edge" in err and "not watertight" in err
    assert not (tmp_path / "b.npz").exists()


def test_obj_round_trip_keeps_uv_seams(arm_asset, tmp_path):
    save_obj(arm_asset.skin, tmp_path / "arm.obj")
    loaded = load_obj(tmp_path / "arm.obj")
    assert np.allclose(loaded.vertices, arm_asset.skin.vertices, atol=1e-8)
    assert np.array_equal(loaded.faces, arm_asset.skin.faces)
    assert np.array_equal(loaded.uv_faces, arm_asset.skin.uv_faces)
    assert len(loaded.render_layout().to_sim) == len(arm_asset.skin.render_layout().to_sim)


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "decaysim.cli", "--version"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert result.stdout.startswith("decaysim ")


def test_skin_spectra_without_reference_data_says_where_to_point(monkeypatch, capsys):
    """The measured spectra are not package data: without a CSV or $DECAYSIM_SHARED_DATA the
    command names both (no path next to the source tree is guessed)."""
    monkeypatch.delenv("DECAYSIM_SHARED_DATA", raising=False)
    assert main(["validate", "skin-spectra", "--json"]) == 2
    err = capsys.readouterr().err
    assert "DECAYSIM_SHARED_DATA is not set" in err and "CSV" in err


def build(tmp_path, capsys, *args):
    """(exit code, stdout JSON or None, stderr) of ``decaysim body build ARGS --out tmp``."""
    out = tmp_path / f"body{len(list(tmp_path.glob('body*.npz')))}.npz"
    code = main(["body", "build", *map(str, args), "--out", str(out)])
    captured = capsys.readouterr()
    return code, (json.loads(captured.out) if code == 0 else None), captured.err, out


def test_cm_y_up_mesh_builds_the_same_body_as_its_metre_z_up_twin(tmp_path, capsys):
    """A mesh in centimetres with +y up (OBJ/glTF convention) builds the body (skin and tet
    nodes, in metres, +z up) of its twin in metres with +z up; read as metres it does not."""
    from decaysim.core.body import LayeredBody
    from decaysim.geometry.surface import UP_AXES

    skin = ellipsoid((0.04, 0.035, 0.10), name="skin")
    # Whole micrometres: both text files hold their positions exactly (9 digits).
    skin = SurfaceMesh(np.round(skin.vertices * 1e6) / 1e6, skin.faces, name="skin")
    save_obj(skin, tmp_path / "metre.obj")
    # The file of a +y-up tool: (x, y, z)_body = R (x, y, z)_file, so file = R^T body, in cm.
    twin = SurfaceMesh(skin.vertices @ UP_AXES["+y"] * 100.0, skin.faces, name="skin")
    save_obj(twin, tmp_path / "centi.obj")
    options = ["--edge-length", "0.012", "--envelope", "0.0005"]
    code, _, _, metre = build(tmp_path, capsys, "--skin", tmp_path / "metre.obj", *options)
    assert code == 0
    code, _, _, centi = build(
        tmp_path, capsys, "--skin", tmp_path / "centi.obj", "--units", "cm", "--up", "+y", *options
    )
    assert code == 0
    a, b = LayeredBody.load(metre), LayeredBody.load(centi)
    assert np.abs(a.skin.vertices - b.skin.vertices).max() < 1e-9
    assert a.tet_nodes.shape == b.tet_nodes.shape
    assert np.abs(a.tet_nodes - b.tet_nodes).max() < 1e-9
    assert np.array_equal(a.tets, b.tets)
    # Control: read as metres, +z up, the same file is 100 times too big and lies on its side.
    as_metres = load_obj(tmp_path / "centi.obj").vertices
    extent = as_metres.max(0) - as_metres.min(0)
    assert extent[1] > 5.0 and extent[2] < extent[1]


def test_repair_closes_holes_and_removes_degenerate_faces(tmp_path, capsys):
    """A skin with holes and degenerate faces is refused without --repair (exit 2, the defect
    named) and builds with it; the report says what MeshFix changed."""
    skin = ellipsoid((0.04, 0.04, 0.10), resolution=24)
    faces = np.delete(skin.faces, [10, 11, 200], axis=0)  # two holes
    faces = np.vstack([faces, [faces[0][[0, 0, 1]]]])  # a face with a repeated vertex
    save_obj(SurfaceMesh(skin.vertices, faces, name="scan"), tmp_path / "scan.obj")
    options = ["--skin", tmp_path / "scan.obj", "--edge-length", "0.012", "--envelope", "0.0005"]
    code, _, err, out = build(tmp_path, capsys, *options)
    assert code == 2 and "scan.obj: face" in err and "degenerate" in err and not out.exists()
    code, summary, err, out = build(tmp_path, capsys, *options, "--repair")
    assert code == 0 and out.exists()
    (report,) = summary["repairs"]
    assert report["changed"] and report["mesh"] == "scan.obj"
    assert report["open_edges"][0] > 0 and report["open_edges"][1] == 0
    assert report["degenerate_faces"] == [1, 0]
    assert "scan.obj: repaired (open edges" in err
    assert (
        summary["inverted_tets"] == 0
        and abs(summary["volume_tets"] / summary["volume_skin"] - 1) < 0.02
    )


def test_bad_units_and_axis_name_the_option(tmp_path, capsys):
    save_obj(ellipsoid((0.04, 0.04, 0.1), resolution=12), tmp_path / "s.obj")
    for option, value in (("--units", "ft"), ("--up", "-x")):
        with pytest.raises(SystemExit) as exit_:
            main(["body", "build", "--skin", str(tmp_path / "s.obj"), f"{option}={value}"])
        assert exit_.value.code == 2
        assert f"argument {option}: invalid choice: '{value}'" in capsys.readouterr().err
    from decaysim.geometry.surface import to_body_frame

    for key, value in (("units", "ft"), ("up", "-x")):
        with pytest.raises(ValueError, match=f"{key} = '{value}'; allowed: "):
            to_body_frame(ellipsoid((1, 1, 1), resolution=8), **{key: value})


SCENE = """
name = "prebuilt"
[body]
{body}
[[phase]]
process = "livor"
duration_h = 0.01
dt_s = 18.0
[output]
every_steps = 1
texture_resolution = 16
"""


def test_scenario_runs_on_a_prebuilt_body_file(tmp_path, capsys):
    """``[body] file`` reuses a body of ``decaysim body build``: the run's body is that body."""
    from decaysim.core.body import LayeredBody

    save_obj(ellipsoid((0.04, 0.04, 0.12), name="skin"), tmp_path / "skin.obj")
    code, _, _, body = build(
        tmp_path, capsys, "--skin", tmp_path / "skin.obj", "--edge-length", "0.012"
    )
    assert code == 0
    (tmp_path / "scene.toml").write_text(SCENE.format(body=f'file = "{body.name}"'))
    assert main(["run", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "run")]) == 0
    built, used = LayeredBody.load(body), LayeredBody.load(tmp_path / "run" / "body.npz")
    assert np.array_equal(built.tet_nodes, used.tet_nodes) and np.array_equal(built.tets, used.tets)


def test_scenario_mesh_options_are_checked(tmp_path, capsys):
    from decaysim.pipeline.scenario import Scenario

    save_obj(ellipsoid((0.04, 0.04, 0.12), resolution=12), tmp_path / "skin.obj")
    cases = {
        'skin = "skin.obj"\nedge_length_m = 0.01\nunits = "ft"': "body.units = 'ft'",
        'skin = "skin.obj"\nedge_length_m = 0.01\nup = "+x"': "body.up = '+x'",
        'units = "cm"': "body.units = 'cm': describes user meshes; needs body.skin",
        'file = "none.npz"': "body.file = 'none.npz': no such file",
        'file = "skin.obj"\nskin = "skin.obj"\nedge_length_m = 0.01': "give one body source",
    }
    for body, message in cases.items():
        (tmp_path / "scene.toml").write_text(SCENE.format(body=body))
        assert main(["run", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "r")]) == 2
        assert message in capsys.readouterr().err, body
    (tmp_path / "scene.toml").write_text(SCENE.format(body='units = "ft"'))
    with pytest.raises(
        ValueError, match="body.units = 'ft'.* allowed: one of 'm', 'cm', 'mm', 'in'"
    ):
        Scenario.load(tmp_path / "scene.toml")


def test_run_seed_reaches_every_gamma_ton_tracing_and_the_run_hash(tmp_path):
    """``run --seed`` sets ``tracing.seed`` of each weathering phase (alone or with
    mummification) and so changes the run's hash; a scenario without sampling is left as is."""
    from decaysim.cli import _seed_overrides
    from decaysim.io.package_data import scene_path
    from decaysim.pipeline.scenario import Scenario

    for name in ("prop_rain_rust", "body_outdoors_moss"):
        scene = scene_path(name)
        seeded = Scenario.load(scene, overrides=_seed_overrides(scene, 12345))
        plain = Scenario.load(scene)
        tables = []
        for phase in seeded.config["phase"]:
            params = phase["params"]
            if phase["process"] == "mummification+weathering":
                params = params["weathering"]
            if "weathering" in phase["process"]:
                tables.append(params["tracing"]["seed"])
        assert tables and all(seed == 12345 for seed in tables)
        assert seeded.text_hash != plain.text_hash
    assert _seed_overrides(scene_path("demo"), 3) == {}
