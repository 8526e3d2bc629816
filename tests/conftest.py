"""Shared fixtures: bodies are built once per session from fixed tet meshes.

fTetWild gives a different mesh on every run, so the tet meshes of the bodies the tests build
are stored in ``tests/data/tetmesh`` (named by the input hash of
:func:`decaysim.geometry.meshing.tetrahedralize_layers`): every session, and every subprocess
it starts, meshes from a fresh cache folder seeded with them, so each test sees the same mesh
in CI and locally and no test depends on a local cache. ``scripts/freeze_test_meshes.py``
adds to the store.
"""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

FIXED_MESHES = Path(__file__).resolve().parent / "data" / "tetmesh"

os.environ.setdefault("DECAYSIM_VARIANT", "llvm_ad_rgb")
# DECAYSIM_TEST_CACHE names the folder instead (to collect new meshes for the store).
_CACHE = os.environ.get("DECAYSIM_TEST_CACHE")
if not _CACHE:
    _CACHE = tempfile.mkdtemp(prefix="decaysim-test-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
shutil.copytree(FIXED_MESHES, Path(_CACHE) / "tetmesh", dirs_exist_ok=True)
os.environ["DECAYSIM_CACHE_DIR"] = _CACHE


# The suite runs on two workers (pytest-xdist, ``-n auto --dist loadfile`` in pyproject.toml:
# each file on one worker, so its module fixtures are built once). Files that take minutes are
# handed out first, so that no long file starts last and keeps one core busy alone.
LONG_FILES = (
    "test_validation.py",
    "test_scenario.py",
    "test_packaging.py",
    "test_inverse.py",
    "test_export.py",
    "test_render.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: k for k, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))

# A short scenario: the arm at the test preset, livor 1 h with a turn at 0.5 h; outputs at
# steps 60, 120, 180, checkpoints every 30 steps.
SHORT_SCENARIO = """
name = "short"
[body]
asset = "arm"
preset = "test"
[[phase]]
process = "livor"
duration_h = 1.0
dt_s = 20.0
[[event]]
at_h = 0.5
action = "turn"
axis = [1.0, 0.0, 0.0]
angle_deg = 180.0
[output]
every_steps = 60
checkpoint_every_steps = 30
texture_resolution = 64
"""


def ellipsoid(radii, centre=(0.0, 0.0, 0.0), resolution=40, name="ellipsoid"):
    """A closed, outward-facing UV-sphere triangulation of an ellipsoid [m]."""
    import pyvista as pv

    from decaysim.geometry.surface import SurfaceMesh

    sphere = (
        pv.Sphere(radius=1.0, theta_resolution=resolution, phi_resolution=resolution)
        .triangulate()
        .clean()
    )
    faces = sphere.faces.reshape(-1, 4)[:, 1:].copy()
    mesh = SurfaceMesh(np.asarray(sphere.points) * radii + centre, faces, name=name)
    if mesh.enclosed_volume() < 0:
        mesh = SurfaceMesh(mesh.vertices, faces[:, ::-1].copy(), name=name)
    return mesh


@pytest.fixture(scope="session")
def blob_body():
    """An ellipsoidal flesh body (0.1 x 0.1 x 0.3 m) with one ellipsoidal bone, no UVs."""
    from decaysim.core.body import LayeredBody
    from decaysim.geometry.meshing import MeshingParams, tetrahedralize_layers

    skin = ellipsoid((0.05, 0.05, 0.15), name="blob_skin")
    bone = ellipsoid((0.015, 0.015, 0.08), resolution=24, name="blob_bone")
    tet = tetrahedralize_layers(skin, [bone], MeshingParams(0.012, 0.0005))
    return LayeredBody.from_meshes(skin, tet, name="blob")


@pytest.fixture(scope="session")
def arm_asset():
    from decaysim.assets.build import build_asset

    return build_asset("arm", "test", seed=0)


@pytest.fixture(scope="session")
def arm_body(arm_asset):
    """The procedural arm at the ``test`` preset (about 3k tet nodes)."""
    from decaysim.core.body import LayeredBody
    from decaysim.geometry.meshing import MeshingParams, tetrahedralize_layers

    params = MeshingParams(arm_asset.tet_edge_length, arm_asset.tet_envelope)
    tet = tetrahedralize_layers(arm_asset.skin, arm_asset.bones, params, flesh=arm_asset.flesh)
    return LayeredBody.from_meshes(arm_asset.skin, tet, name="arm-test")
