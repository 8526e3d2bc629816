"""File output that never leaves a half-written file behind."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def atomic_savez(path: str | os.PathLike, arrays: dict, compressed: bool = True) -> None:
    """Write ``arrays`` to an ``.npz`` so that ``path`` is either absent, the old file or complete.

    The data go to a temporary file in the same folder, are flushed to disk, then renamed over
    ``path`` (atomic on POSIX).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            (np.savez_compressed if compressed else np.savez)(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_tet_mesh(nodes: np.ndarray, tets: np.ndarray, path: str | os.PathLike,
                   point_data: dict | None = None, cell_data: dict | None = None) -> Path:
    """Write a tet mesh as VTK ``.vtu`` (ParaView, pyvista) with named point and cell fields."""
    import pyvista as pv

    cells = np.hstack([np.full((len(tets), 1), 4), tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(tets), pv.CellType.TETRA, dtype=np.uint8), nodes)
    for key, value in (point_data or {}).items():
        grid.point_data[key] = value
    for key, value in (cell_data or {}).items():
        grid.cell_data[key] = value
    grid.save(str(path))
    return Path(path)


def write_body_meshes(body, folder: str | os.PathLike) -> list[Path]:
    """Write the skin (OBJ with UVs) and the labelled tet volume (VTU) of a ``LayeredBody``."""
    from .surface import save_obj

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    skin_path = folder / "skin.obj"
    save_obj(body.skin, skin_path)
    volume_path = write_tet_mesh(
        body.tet_nodes, body.tets, folder / "volume.vtu",
        point_data={"node_is_bone": body.node_is_bone.astype(np.uint8),
                    "node_volume": body.node_volumes},
        cell_data={"tet_is_bone": body.tet_is_bone.astype(np.uint8)})
    return [skin_path, volume_path]
