"""A Blender import script beside a glTF export (``decaysim export ... --format gltf
--blender``): the package's ``data/blender/import_decaysim.py`` with the export's file name
filled in (run it in Blender, or with the ``bpy`` module, to load the run with its colour per
step; its docstring says how)."""

from __future__ import annotations

from pathlib import Path

from decaysim.io.atomic import atomic_file
from decaysim.io.package_data import data_file

SCRIPT = ("blender", "import_decaysim.py")
"""The script's place in the package data."""


def write_blender_script(glb_path) -> Path:
    """Write ``<stem>_blender.py`` beside the ``.glb`` at ``glb_path``, loading that file (by
    name, from the script's folder). Returns the script's path."""
    glb_path = Path(glb_path)
    text = data_file(*SCRIPT).read_text(encoding="utf-8")
    marker = "GLB = None"
    if marker not in text:
        raise RuntimeError(f"{'/'.join(SCRIPT)}: the line {marker!r} is missing")
    text = text.replace(marker, f"GLB = Path(__file__).resolve().with_name({glb_path.name!r})", 1)
    path = glb_path.with_name(f"{glb_path.stem}_blender.py")
    with atomic_file(path, "w") as fh:
        fh.write(text)
    return path
