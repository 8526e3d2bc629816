"""The wheel carries what the package needs at run time: installed into a fresh virtual
environment outside the repository, ``decaysim demo --preset test`` runs there; with an
optional extra's modules missing, the commands that need it name the extra."""

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv, work folder, environment) of the wheel installed outside the repository, after
    ``decaysim demo --preset test`` ran there (checked)."""
    tmp_path = tmp_path_factory.mktemp("wheel")
    wheels = tmp_path / "wheels"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(wheels),
            str(ROOT),
        ],
        check=True,
        cwd=tmp_path,
    )
    (wheel,) = wheels.glob("decaysim-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    scenes = {f"decaysim/data/scenes/{p.name}" for p in (ROOT / "scenes").glob("*.toml")}
    checks = {f"decaysim/data/validation/{p.name}" for p in (ROOT / "validation").glob("*.toml")}
    tables = {f"decaysim/data/{p.name}" for p in (ROOT / "decaysim" / "data").glob("*.csv")}
    assert scenes and checks and tables
    assert scenes | checks | tables <= names, sorted(scenes | checks | tables - names)

    # A fresh environment: the wheel's decaysim, the dependencies of this environment (through
    # a .pth; .pth files inside that folder, such as the editable install's, are not read).
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(site, "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "-q",
            "--no-deps",
            "--no-index",
            str(wheel),
        ],
        check=True,
        cwd=tmp_path,
    )

    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": "", "PYTHONNOUSERSITE": "1"}
    where = subprocess.run(
        [str(python), "-c", "import decaysim; print(decaysim.__file__)"],
        check=True,
        capture_output=True,
        text=True,
        cwd=work,
        env=env,
    )
    assert Path(where.stdout.strip()).is_relative_to(venv), where.stdout
    demo = subprocess.run(
        [
            str(venv / "bin" / "decaysim"),
            "demo",
            "--preset",
            "test",
            "--out",
            str(work / "demo"),
            "--width",
            "96",
            "--height",
            "72",
            "--spp",
            "4",
        ],
        capture_output=True,
        text=True,
        cwd=work,
        env=env,
        timeout=900,
    )
    assert demo.returncode == 0, demo.stderr[-3000:]
    return venv, work, env


def test_wheel_installs_and_runs_the_demo_outside_the_repository(installed):
    _, work, _ = installed
    assert (work / "demo" / "contact_sheet.png").stat().st_size > 0
    assert (work / "demo" / "run" / "manifest.json").exists()
    csv = (work / "demo" / "time_series.csv").read_text().splitlines()
    assert csv[0].startswith("time_h,") and len(csv) > 2


# Per optional extra: the modules it installs, and a command that needs them.
EXTRAS = {
    "usd": (["pxr"], ["export", "demo/run", "--format", "usd", "--out", "x.usda"]),
    "dask": (["dask", "distributed"], ["sweep", "s.toml", "--param", "a=1", "--out", "sw"]),
    "compare": (
        ["OpenImageIO", "colour_checker_detection", "cv2"],
        ["compare", "--photo", "demo/arm.png", "--render", "demo/arm.png", "--out", "cmp"],
    ),
}


@pytest.mark.parametrize("extra", sorted(EXTRAS))
def test_a_missing_extra_is_named(installed, extra, tmp_path):
    """The installed package with one extra's modules missing (stubs that fail to import, first
    on the path): the command exits 1 with one line naming the extra, no traceback."""
    venv, work, env = installed
    modules, command = EXTRAS[extra]
    for module in modules:
        (tmp_path / f"{module}.py").write_text(
            f"raise ModuleNotFoundError({f'No module named {module!r}'!r}, name={module!r})\n"
        )
    result = subprocess.run(
        [str(venv / "bin" / "decaysim"), *command],
        capture_output=True,
        text=True,
        cwd=work,
        env={**env, "PYTHONPATH": str(tmp_path)},
        timeout=600,
    )
    assert result.returncode == 1, result.stderr[-2000:]
    assert f"needs the optional extra [{extra}]" in result.stderr
    assert f"pip install 'decaysim[{extra}]'" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_public_api_resolves():
    import decaysim

    for name in decaysim.__all__:
        assert getattr(decaysim, name) is not None, name
