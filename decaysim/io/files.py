"""File formats of the project (npz, EXR, PLY, VTU, JSON); the writes never leave a
half-written file behind."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from decaysim.io.atomic import atomic_file, atomic_savez


def write_tet_mesh(
    nodes: np.ndarray,
    tets: np.ndarray,
    path: str | os.PathLike,
    point_data: dict | None = None,
    cell_data: dict | None = None,
) -> Path:
    """Write a tet mesh as VTK ``.vtu`` (ParaView) with named point and cell fields (meshio),
    atomically."""
    import meshio

    mesh = meshio.Mesh(
        np.asarray(nodes, dtype=np.float64),
        [("tetra", np.asarray(tets, dtype=np.int64))],
        point_data=dict(point_data or {}),
        cell_data={key: [np.asarray(value)] for key, value in (cell_data or {}).items()},
    )
    with tempfile.TemporaryDirectory() as folder:  # meshio's VTU writer takes a file name
        staged = Path(folder) / "mesh.vtu"
        meshio.write(staged, mesh, file_format="vtu")
        with atomic_file(path) as fh:
            fh.write(staged.read_bytes())
    return Path(path)


def write_body_meshes(body, folder: str | os.PathLike) -> list[Path]:
    """Write the skin (OBJ with UVs) and the labelled tet volume (VTU) of a ``LayeredBody``."""
    from decaysim.geometry.surface import save_obj

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    skin_path = folder / "skin.obj"
    save_obj(body.skin, skin_path)
    volume_path = write_tet_mesh(
        body.tet_nodes,
        body.tets,
        folder / "volume.vtu",
        point_data={
            "node_is_bone": body.node_is_bone.astype(np.uint8),
            "node_volume": body.node_volumes,
        },
        cell_data={"tet_is_bone": body.tet_is_bone.astype(np.uint8)},
    )
    return [skin_path, volume_path]


def write_exr(path, channels: dict[str, np.ndarray], header: dict | None = None) -> None:
    """Write (R, C) images as float32 channels of one scanline EXR (ZIP compressed), atomically
    (:func:`atomic_file`). ``header``: extra attributes (str, int or float values), e.g. the
    ``decaysim:*`` metadata of :class:`~decaysim.io.run_folder.RunFolder`."""
    import OpenEXR

    data = {name: np.ascontiguousarray(image, dtype=np.float32) for name, image in channels.items()}
    attributes = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_file(path) as fh:
        OpenEXR.File({**attributes, **(header or {})}, data).write(fh)


def read_exr(path, layer: str | None = None) -> dict[str, np.ndarray]:
    """Channels of an EXR file (name -> (R, C) float32); with ``layer``, only the channels
    ``<layer>.<name>``, keyed by ``name``."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as exr:
            channels = {name: np.array(ch.pixels) for name, ch in exr.channels().items()}
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001 - OpenEXR raises bare RuntimeErrors
        raise ValueError(f"{path}: truncated or not an EXR file ({exc})") from None
    if layer is None:
        return channels
    prefix = f"{layer}."
    return {k[len(prefix) :]: v for k, v in channels.items() if k.startswith(prefix)}


def read_exr_header(path) -> dict:
    """The header attributes of an EXR file (name -> value)."""
    import OpenEXR

    with OpenEXR.File(str(path), header_only=True) as exr:
        return dict(exr.header())


def write_csv(path: str | os.PathLike, columns: dict[str, np.ndarray]) -> Path:
    """Write equal-length columns (name -> (n,) numbers) as a CSV table with a header row,
    atomically; NaN stays ``nan``."""
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], dtype=np.float64) for n in names])
    with atomic_file(path, "w") as fh:
        np.savetxt(fh, table, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
    return Path(path)


CHECKPOINT_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint is unreadable, incomplete or belongs to another scenario."""


def save_checkpoint(path: str | os.PathLike, state, step: int, scenario_hash: str) -> None:
    """Atomically write ``state`` after global step ``step`` of the scenario ``scenario_hash``."""
    import json

    meta = {"format": CHECKPOINT_FORMAT, "step": int(step), "scenario_hash": scenario_hash}
    atomic_savez(
        path,
        {
            "checkpoint_meta": np.array(json.dumps(meta)),
            "time": np.float64(state.time),
            **state.arrays(),
        },
        compressed=False,
    )


def load_checkpoint(path: str | os.PathLike, scenario_hash: str):
    """Return ``(state, step)`` from a checkpoint; :class:`CheckpointError` when it cannot be
    used."""
    import json
    import zipfile

    from decaysim.core.body import BodyState

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["checkpoint_meta"]))
            arrays = {k: data[k] for k in data.files if k != "checkpoint_meta"}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise CheckpointError(
            f"{path}: corrupted or not a decaysim checkpoint ({exc}); delete it to start over"
        ) from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: checkpoint format {meta.get('format')}, expected {CHECKPOINT_FORMAT}"
        )
    if meta.get("scenario_hash") != scenario_hash:
        raise CheckpointError(
            f"{path}: written for another scenario (hash {meta.get('scenario_hash')}, this one "
            f"{scenario_hash}); resume only with the unchanged scenario file, or start a new run"
        )
    return BodyState.from_arrays(arrays), int(meta["step"])


def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_fields: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write a binary little-endian PLY triangle mesh with float32 per-vertex scalar fields."""
    vertex_fields = vertex_fields or {}
    n = len(vertices)
    columns = [("x", vertices[:, 0]), ("y", vertices[:, 1]), ("z", vertices[:, 2])]
    for name, values in vertex_fields.items():
        values = np.asarray(values)
        if values.shape != (n,):
            raise ValueError(f"PLY field {name!r} has shape {values.shape}, expected ({n},)")
        columns.append((name, values))
    vertex = np.empty(n, dtype=[(name, "<f4") for name, _ in columns])
    for name, values in columns:
        vertex[name] = values
    face = np.empty(len(faces), dtype=[("count", "u1"), ("index", "<i4", (3,))])
    face["count"], face["index"] = 3, faces
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name, _ in columns]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    with atomic_file(path) as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vertex.tobytes())
        fh.write(face.tobytes())
    return Path(path)


def read_ply_vertices(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Vertex properties of a PLY file (any format and scalar property types, plyfile):
    name -> (n,) array (float32 for the files of :func:`write_ply`). Faces are read as the
    triangles :func:`write_ply` writes (plyfile's vectorised ``known_list_len`` path)."""
    from plyfile import PlyData, PlyParseError

    triangles = {"face": {"vertex_indices": 3}}
    try:
        vertex = PlyData.read(os.fspath(path), known_list_len=triangles)["vertex"].data
    except (PlyParseError, KeyError, ValueError, OSError) as exc:
        raise ValueError(f"{path}: not a readable PLY file with vertices ({exc})") from None
    return {name: np.array(vertex[name]) for name in vertex.dtype.names}
