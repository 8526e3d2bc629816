"""The package layout follows the data flow: a stage imports only from the stages before it
(CONTRIBUTING.md), solvers never render or write files, plugins never simulate."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "decaysim"

# Stage order of the data flow; the first group serves every stage.
RANK = {
    "core.config": -1,
    "core.units": -1,
    "core.backend": -1,
    "io.atomic": -1,
    "io.cache": -1,
    "geometry": 0,
    "assets": 1,
    "core": 2,
    "solvers": 3,
    "optics": 4,
    "mitsuba_plugins": 5,
    "render": 5,
    "io": 6,
    "pipeline": 7,
    "analysis": 8,
    "cli": 9,
}


def stage(module: str) -> str | None:
    parts = module.split(".")[1:]
    for k in (2, 1):
        key = ".".join(parts[:k])
        if key in RANK:
            return key
    return None


def imports():
    """(file, line, importing stage, imported module) for every decaysim import in the package."""
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        here = stage(module.removesuffix(".__init__"))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("decaysim."):
                yield path.name, node.lineno, here, node.module


def test_stages_import_only_earlier_stages():
    seen, wrong = 0, []
    for name, line, here, target in imports():
        there = stage(target)
        if here is None or there is None:
            continue
        seen += 1
        if there != here and RANK[there] > RANK[here]:
            wrong.append(f"{name}:{line} {here} imports {target}")
    assert seen > 100  # the check sees the package's imports
    assert not wrong, "\n".join(wrong)


def test_solvers_and_plugins_stay_in_their_stage():
    for name, line, here, target in imports():
        if here == "solvers":
            assert stage(target) not in ("render", "io", "mitsuba_plugins"), (
                f"{name}:{line} {target}"
            )
        if here == "mitsuba_plugins":
            assert not target.startswith("decaysim.solvers"), f"{name}:{line} {target}"
