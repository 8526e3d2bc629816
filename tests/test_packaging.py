"""The wheel carries what the package needs at run time: installed into a fresh virtual
environment outside the repository, ``decaysim demo --preset test`` runs there."""

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_installs_and_runs_the_demo_outside_the_repository(tmp_path):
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
    assert (work / "demo" / "contact_sheet.png").stat().st_size > 0
    assert (work / "demo" / "run" / "manifest.json").exists()


def test_the_public_api_resolves():
    import decaysim

    for name in decaysim.__all__:
        assert getattr(decaysim, name) is not None, name
