"""The command line on user meshes: build, info, and clear errors for bad input."""

import json
import subprocess
import sys

import numpy as np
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
