"""A run killed at any write boundary resumes to the uninterrupted run's folder.

The fault hook of :mod:`decaysim.io.atomic` (``$DECAYSIM_FAULT_AT``) ends the process with
``os._exit`` at its k-th write boundary (a write's temporary complete but not renamed, or
renamed), as SIGKILL would: no cleanup runs and temporaries stay. Each kill runs in a forked
child of the test process (no interpreter start, no re-import), the resume in the test process.
"""

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from conftest import SHORT_SCENARIO, ellipsoid

from decaysim.io import atomic
from decaysim.io.files import read_exr
from decaysim.pipeline.scenario import Scenario, run_scenario

# A UV-mapped ellipsoid of 160 faces (about 280 tet nodes, stored in tests/data/tetmesh);
# 6 steps of 36 s with a turn after 3; outputs and checkpoints at steps 3 and 6: body, 2 x
# (PLY, nodes, EXR, manifest, checkpoint) and the final manifest, 12 writes, 24 boundaries.
TINY = (
    SHORT_SCENARIO.replace('asset = "arm"', 'skin = "tiny.obj"\nedge_length_m = 0.015')
    .replace("duration_h = 1.0", "duration_h = 0.06")
    .replace("dt_s = 20.0", "dt_s = 36.0")
    .replace("at_h = 0.5", "at_h = 0.03")
    .replace("every_steps = 60", "every_steps = 3")
    .replace("checkpoint_every_steps = 30", "checkpoint_every_steps = 3")
    .replace("texture_resolution = 64", "texture_resolution = 16")
)


@pytest.fixture
def fast_tmp(tmp_path):
    """A temporary folder in memory (/dev/shm) where there is one: each atomic write syncs to
    disk (fsync, about 12 ms each on the CI disk), and these tests write hundreds of files."""
    if not os.path.isdir("/dev/shm"):
        yield tmp_path
        return
    folder = Path(tempfile.mkdtemp(prefix="decaysim-test-", dir="/dev/shm"))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def tiny_scene(folder, text: str = TINY):
    """Write the tiny body's skin (``tiny.obj``) and the scenario ``text`` into ``folder``;
    the scenario's path."""
    from decaysim.geometry.surface import save_obj
    from decaysim.geometry.uv_atlas import build_atlas

    skin = ellipsoid((0.04, 0.035, 0.06), resolution=10, name="tiny")
    skin.uvs, skin.uv_faces, _ = build_atlas(skin.vertices, skin.faces, resolution=64)
    save_obj(skin, folder / "tiny.obj")
    (folder / "scene.toml").write_text(text)
    return folder / "scene.toml"


def killed_at(boundary: int, scene, out) -> int:
    """Run ``scene`` into ``out`` in a forked child that dies at its ``boundary``-th write
    boundary; its exit status (``atomic.FAULT_EXIT`` when it died there, 0 when it finished)."""
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 3
        try:
            atomic._boundaries = 0
            os.environ[atomic.FAULT_ENV] = str(boundary)
            run_scenario(Scenario.load(scene), out, show_progress=False)
            code = 0
        finally:
            os._exit(code)
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


def folder_contents(folder) -> dict:
    """Every file of a run folder by name: PLY and EXR bytes, npz arrays, the manifest without
    its wall-clock timings; the lock file (its owner's pid) left out."""
    out = {}
    for path in sorted(folder.iterdir()):
        if path.name == "run.lock":
            continue
        if path.suffix == ".npz":
            with np.load(path) as data:
                out[path.name] = {k: data[k] for k in data.files}
        elif path.name == "manifest.json":
            manifest = json.loads(path.read_text())
            manifest.pop("timings_s")
            out[path.name] = manifest
        else:
            out[path.name] = path.read_bytes()
    return out


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name, value in a.items():
        if isinstance(value, dict) and name.endswith(".npz"):
            assert value.keys() == b[name].keys(), name
            for key in value:
                assert np.array_equal(value[key], b[name][key]), (name, key)
        else:
            assert value == b[name], name


def test_a_kill_at_every_write_boundary_resumes_to_the_same_folder(fast_tmp):
    tmp_path = fast_tmp
    scene = tiny_scene(tmp_path)
    Scenario.load(scene).build_body()  # the tet mesh in the cache: no mesh writes below
    reference = tmp_path / "reference"
    before = atomic._boundaries
    run_scenario(Scenario.load(scene), reference, show_progress=False)
    boundaries = atomic._boundaries - before
    assert boundaries == 24
    expected = folder_contents(reference)
    assert {"step_000003.exr", "step_000006_nodes.npz", "checkpoint.npz"} <= expected.keys()
    exr = read_exr(reference / "step_000006.exr")
    assert exr and all(np.isfinite(v).all() for v in exr.values())

    for boundary in range(1, boundaries + 1):
        out = tmp_path / f"killed_{boundary}"
        assert killed_at(boundary, scene, out) == atomic.FAULT_EXIT, boundary
        if boundary % 2 == 1:  # died before a rename: the complete temporary is still there
            assert list(out.glob("*.tmp")), boundary
        run_scenario(Scenario.load(scene), out, resume=True, show_progress=False)
        assert not list(out.glob("*.tmp")), boundary
        assert_same(folder_contents(out), expected)
    # The control: one boundary past the last, the child is not killed and finishes.
    assert killed_at(boundaries + 1, scene, tmp_path / "not_killed") == 0
