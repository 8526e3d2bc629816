"""Every bad input of issue 19 through the command line (``decaysim.cli.main`` in-process):
the exit code, a one-line message naming the file, key or option, no traceback, and nothing
left behind in the folder the command was pointed at."""

import re
import shutil

import pytest
from test_faults import TINY, tiny_scene

from decaysim.cli import main


def files_under(folder) -> set:
    return {p.relative_to(folder) for p in folder.rglob("*")}


def cli(capsys, folder, *argv):
    """Run ``decaysim ARGV``; (exit code, stderr), checking that no traceback was printed and
    that the command created nothing under ``folder``."""
    before = files_under(folder)
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse errors
        code = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert files_under(folder) == before, files_under(folder) - before
    return code, err


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """The tiny body's OBJ and scenario, and one finished run of it."""
    folder = tmp_path_factory.mktemp("inputs")
    scene = tiny_scene(folder)
    assert main(["run", str(scene), "--out", str(folder / "run")]) == 0
    return folder


def scenario(folder, text, name="bad.toml"):
    path = folder / name
    path.write_text(text)
    return path


# name -> (scenario text from the tiny one, message naming the key)
BAD_SCENARIOS = {
    "zero orientation axis": (
        TINY.replace("[[phase]]", "orientation_axis = [0.0, 0.0, 0.0]\n[[phase]]", 1),
        r"body.orientation_axis = \[0, 0, 0\]: has no direction",
    ),
    "zero turn axis": (
        TINY.replace("axis = [1.0, 0.0, 0.0]", "axis = [0.0, 0.0, 0.0]"),
        r"event\[0\].axis = \[0, 0, 0\]: a turn needs a direction",
    ),
    "phase shorter than its step": (
        TINY.replace("duration_h = 0.06", "duration_h = 0.001").replace("at_h = 0.03", "at_h = 0"),
        r"phase\[0\].duration_h = 0.001: not a whole number of time steps dt_s = 36.0 s",
    ),
    "edge length too small for the tet limit": (
        TINY.replace("edge_length_m = 0.015", "edge_length_m = 1e-5"),
        r"body.edge_length_m = 1e-05: 1e-05 m gives about .* tets .* allowed: at least",
    ),
    "skin path is a folder": (
        TINY.replace('skin = "tiny.obj"', 'skin = "folder.obj"'),
        r"body.skin = 'folder.obj': is a folder",
    ),
    "skin path outside the scenario folder": (
        TINY.replace('skin = "tiny.obj"', 'skin = "../../../../../../etc/passwd"'),
        r"body.skin = '../../../../../../etc/passwd': outside the scenario's folder",
    ),
    "haematocrit not a number": (
        TINY.replace("dt_s = 36.0", 'dt_s = 36.0\n[phase.params]\nhaematocrit = "high"'),
        r"phase\[0\].params: haematocrit = 'high' is not a number; allowed: a number in",
    ),
    "dt outside the solver's range": (
        TINY.replace("dt_s = 36.0", "dt_s = 1e5")
        .replace("duration_h = 0.06", "duration_h = 1000.0")
        .replace("at_h = 0.03", "at_h = 0.0"),
        r"phase\[0\].dt_s = 100000.0 is outside the allowed range \[0.006, 60\] s "
        r"\(the step of LivorSolver\)",
    ),
    "zero gravity": (
        TINY.replace("[[phase]]", "[environment]\ngravity = [0.0, 0.0, 0.0]\n[[phase]]", 1),
        r"environment.gravity = \[0, 0, 0\]: has no direction",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENARIOS))
def test_bad_scenario(case, inputs, tmp_path, capsys):
    text, message = BAD_SCENARIOS[case]
    shutil.copy(inputs / "tiny.obj", tmp_path)
    (tmp_path / "folder.obj").mkdir()
    path = scenario(tmp_path, text)
    code, err = cli(capsys, tmp_path, "run", path, "--out", tmp_path / "out")
    assert code == 2 and str(path) in err, err
    assert re.search(message, err), err
    assert err.count("\n") == 1  # one line


def test_edge_length_of_one_metre_on_the_arm_is_refused_before_meshing(tmp_path, capsys):
    text = TINY.replace('skin = "tiny.obj"\nedge_length_m = 0.015', 'edge_length_m = 1.0')
    path = scenario(tmp_path, text.replace("[body]", '[body]\nasset = "arm"'))
    code, err = cli(capsys, tmp_path, "run", path, "--out", tmp_path / "out")
    assert code == 2 and "body.edge_length_m = 1.0: 1 m gives 0.11 tet edges across" in err
    assert "allowed: at most" in err and "--force" in err


def test_scenario_that_is_not_utf8(inputs, tmp_path, capsys):
    path = tmp_path / "latin1.toml"
    path.write_bytes(TINY.replace('name = "short"', 'name = "Kn\xf6chel"').encode("latin-1"))
    code, err = cli(capsys, tmp_path, "run", path, "--out", tmp_path / "out")
    assert code == 2 and f"{path}: not UTF-8 text (byte 0xf6" in err


@pytest.mark.parametrize("until", ["-1", "nan"])
def test_until_that_is_not_a_time(until, inputs, tmp_path, capsys):
    code, err = cli(
        capsys, tmp_path, "run", inputs / "scene.toml", "--out", tmp_path / "o", "--until", until
    )
    assert code == 2 and "argument --until" in err


def test_output_folder_that_is_a_file(inputs, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    code, err = cli(capsys, tmp_path, "run", inputs / "scene.toml", "--out", blocker)
    assert code == 2 and f"{blocker}: cannot write the run folder here" in err
    assert "choose another --out" in err


@pytest.mark.parametrize(
    "text, message",
    [
        ("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n", r"bad.obj:2: cannot parse 'v 1 0': a vertex needs"),
        (
            "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/9\n",
            r"bad.obj:5: face 0 references a texture coordinate \(vt\) outside 1..1",
        ),
    ],
)
def test_bad_obj(text, message, tmp_path, capsys):
    (tmp_path / "bad.obj").write_text(text)
    code, err = cli(
        capsys, tmp_path, "body", "build", "--skin", tmp_path / "bad.obj",
        "--edge-length", "0.01", "--out", tmp_path / "body.npz",
    )  # fmt: skip
    assert code == 2 and re.search(message, err), err


def test_skin_that_is_a_folder(tmp_path, capsys):
    (tmp_path / "skin.obj").mkdir()
    code, err = cli(
        capsys, tmp_path, "body", "build", "--skin", tmp_path / "skin.obj",
        "--edge-length", "0.01", "--out", tmp_path / "body.npz",
    )  # fmt: skip
    assert code == 2 and f"Is a directory: '{tmp_path / 'skin.obj'}'" in err


def truncated_copy(inputs, tmp_path, name):
    run = tmp_path / "run"
    shutil.copytree(inputs / "run", run)
    data = (run / name).read_bytes()
    (run / name).write_bytes(data[: len(data) // 2])
    return run


def export(capsys, folder, run):
    return cli(capsys, folder, "export", run, "--format", "gltf", "--out", folder / "a.glb")


def test_truncated_body_file(inputs, tmp_path, capsys):
    run = truncated_copy(inputs, tmp_path, "body.npz")
    code, err = cli(capsys, tmp_path, "body", "info", run / "body.npz")
    assert code == 2 and f"{run / 'body.npz'}: truncated or not an .npz file" in err
    code, err = export(capsys, tmp_path, run)
    assert code == 2 and f"{run / 'body.npz'}: truncated or not an .npz file" in err


def test_truncated_step_files(inputs, tmp_path, capsys):
    from decaysim.io.run_folder import RunFolder

    run = truncated_copy(inputs, tmp_path, "step_000006.exr")
    code, err = export(capsys, tmp_path, run)
    assert code == 2 and f"{run / 'step_000006.exr'}: truncated or not an EXR file" in err
    shutil.rmtree(run)
    run = truncated_copy(inputs, tmp_path, "step_000006.ply")
    code, err = export(capsys, tmp_path, run)
    assert code == 2 and f"{run / 'step_000006.ply'}: not a readable PLY file" in err
    shutil.rmtree(run)
    run = truncated_copy(inputs, tmp_path, "step_000006_nodes.npz")
    folder = RunFolder.open(run)
    with pytest.raises(ValueError, match=r"step_000006_nodes.npz: truncated or not an .npz"):
        folder.frame_inputs(folder.select(frames=[6])[0])  # what `render` reads for a frame


@pytest.mark.parametrize(
    "option, message",
    [
        (["--res", "0x0"], "argument --res: '0x0': allowed: sizes in [1, 65536] pixels"),
        (["--res", "64by48"], "argument --res: '64by48': allowed: WIDTHxHEIGHT"),
        (["--spp", "-1"], "argument --spp: '-1': allowed: 1 to"),
        (["--frames", "999"], "unknown output step 999; the run has 2 output steps"),
    ],
)
def test_bad_render_options(option, message, inputs, capsys):
    code, err = cli(capsys, inputs, "render", inputs / "run", *option)
    assert code == 2 and message in err, err


def test_garbage_weathering_texture_is_refused_before_the_simulation(inputs, tmp_path, capsys):
    (tmp_path / "garbage.png").write_bytes(b"not an image at all")
    config = tmp_path / "rain.toml"
    config.write_text(
        '[atlas]\nchannels = ["water"]\nresolution = 16\n[schedule]\npasses = 1\n'
        '[[source]]\ntype = "quad"\nposition = [0.0, 0.0, 0.2]\nedge_u = [0.1, 0.0, 0.0]\n'
        'edge_v = [0.0, 0.1, 0.0]\ncount = 10\nvelocity = "fixed"\n'
        "direction = [0.0, 0.0, -1.0]\nspeed = 2.0\ncarry = { water = 1e-5 }\n"
    )
    code, err = cli(
        capsys, tmp_path, "weather", "--mesh", inputs / "tiny.obj",
        "--texture", tmp_path / "garbage.png", "--config", config, "--out", tmp_path / "w",
    )  # fmt: skip
    assert code == 2 and f"--texture {tmp_path / 'garbage.png'}: not a readable image" in err
