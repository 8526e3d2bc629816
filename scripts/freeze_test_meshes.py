"""Store the tet meshes the test suite builds, so every test run sees the same meshes.

fTetWild (pytetwild) gives a different tet mesh for the same input on every run. The tests
mesh from a cache folder seeded with ``tests/data/tetmesh`` (see ``tests/conftest.py``); this
script fills that store from the meshes one test run produced:

    DECAYSIM_TEST_CACHE=/tmp/meshes .venv/bin/python -m pytest -q
    .venv/bin/python scripts/freeze_test_meshes.py /tmp/meshes

It copies every ``CACHE_DIR/tetmesh/*.npz`` (compressed) that the store does not hold yet.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

STORE = Path(__file__).resolve().parent.parent / "tests" / "data" / "tetmesh"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cache", type=Path, help="a DECAYSIM_CACHE_DIR a test run meshed into")
    args = parser.parse_args()
    source = args.cache / "tetmesh"
    if not source.is_dir():
        parser.error(f"{source}: no such folder")
    STORE.mkdir(parents=True, exist_ok=True)
    added = 0
    for path in sorted(source.glob("*.npz")):
        target = STORE / path.name
        if target.exists():
            continue
        with np.load(path) as data:
            np.savez_compressed(target, **{k: data[k] for k in ("nodes", "tets", "tet_is_bone")})
        added += 1
        print(f"{target.name}: {target.stat().st_size / 1e6:.2f} MB")
    print(f"{added} new meshes in {STORE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
