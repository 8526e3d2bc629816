"""Run-time data shipped inside the package, found through :mod:`importlib.resources`.

The wheel carries the default scenes (``scenes/*.toml``), the validation scenarios
(``validation/*.toml``) and the derived spectral tables (``data/*.csv``); in a source checkout
``decaysim/data/scenes`` and ``decaysim/data/validation`` link to the top-level folders that
users browse. Nothing here reads paths next to the source tree.
"""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path


def data_file(*parts: str) -> Traversable:
    """The packaged file ``decaysim/data/<parts...>``; FileNotFoundError names what is missing."""
    item = resources.files("decaysim").joinpath("data", *parts)
    if not item.is_file():
        raise FileNotFoundError(
            f"decaysim package data {'/'.join(parts)!r} is missing (a broken install?)"
        )
    return item


def scene_path(name: str, *, folder: str = "scenes") -> Path:
    """Path of the packaged scenario ``<folder>/<name>.toml`` (``folder``: scenes, validation).

    The installed package is a plain folder (wheel or editable install), so the file has a real
    path, which :class:`~decaysim.pipeline.scenario.Scenario` needs to resolve relative meshes.
    """
    item = data_file(folder, f"{name}.toml")
    if not isinstance(item, Path):
        raise RuntimeError(f"decaysim is installed as an archive ({item}); install it as files")
    return item


def scene_names(*, folder: str = "scenes") -> list[str]:
    """Names of the packaged scenarios in ``folder`` (sorted)."""
    root = resources.files("decaysim").joinpath("data", folder)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))
