"""Volume export: a run's chromophore grids per output step as Mitsuba 3 ``.vol`` files.

The grids are those the volumetric render draws
(:meth:`decaysim.optics.appearance.medium.MediumGrid.weights`): the dermal weight [1] of each
chromophore of :data:`~decaysim.optics.appearance.medium.CHROMOPHORES` (bilirubin in [umol/L])
per voxel of a fixed box around the body (rest frame, metres, +z up, the box the tet nodes and
skin fill, grown by 3 % of its diagonal), from the step's tet-node fields at the step's node
positions. Mitsuba 3's ``gridvolume`` reads them (``{"type": "gridvolume", "filename": ...,
"to_world": T}``); it maps the unit cube through ``to_world`` and does not read the box in the
header (Mitsuba 0.6 did), so ``volumes.json`` gives ``T`` as a row-major 4x4 matrix
(translate to the box's minimum, scale by its size), which :func:`to_world` builds.

``.vol`` layout (Mitsuba 3 ``gridvolume`` documentation, binary, little endian): the bytes
``VOL``, version 3 (uint8), encoding 1 (int32: float32 data), the sizes x, y, z and the channel
count (int32 each), the box (xmin, ymin, zmin, xmax, ymax, zmax as float32), then the values as
float32, x fastest, then y, then z, channels innermost.

Files: ``<chromophore>_NNNNNN.vol`` per step (frame-sequence names, digits last) and
``volumes.json`` (steps, times [s], chromophores, units, box, shape). OpenVDB is not written:
the one Python binding on PyPI, ``pyopenvdb`` 0.1.4, dates from 2020 and is unmaintained.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from decaysim.io.atomic import atomic_file
from decaysim.io.run_folder import RunFolder

VOL_HEADER = struct.Struct("<3sBiiiii6f")
"""``VOL``, version, encoding, x, y, z, channels, box: the 48-byte header of a ``.vol`` file."""

UNITS = {"bilirubin": "umol/L"}
"""Units of the chromophore weights that are not dimensionless ([1])."""


def write_vol(path, grid: np.ndarray, bbox_min, bbox_max) -> Path:
    """Write ``grid`` (nz, ny, nx) or (nz, ny, nx, channels) as a Mitsuba ``.vol`` file over the
    box ``bbox_min`` .. ``bbox_max`` [m], atomically. Returns the path."""
    data = np.asarray(grid, np.float32)
    if data.ndim == 3:
        data = data[..., None]
    if data.ndim != 4 or min(data.shape) < 1 or not np.isfinite(data).all():
        raise ValueError(
            f"{path}: a volume needs a finite (nz, ny, nx[, c]) grid, got {grid.shape}"
        )
    nz, ny, nx, channels = data.shape
    box = [*map(float, bbox_min), *map(float, bbox_max)]
    header = VOL_HEADER.pack(b"VOL", 3, 1, nx, ny, nz, channels, *box)
    with atomic_file(path) as fh:
        fh.write(header + np.ascontiguousarray(data).astype("<f4").tobytes())
    return Path(path)


def read_vol(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grid (nz, ny, nx, channels) float32, bbox_min (3,), bbox_max (3,)) of a ``.vol`` file;
    ``ValueError`` naming the file where it is not one."""
    raw = Path(path).read_bytes()
    if len(raw) < VOL_HEADER.size:
        raise ValueError(f"{path}: not a Mitsuba .vol file (shorter than its header)")
    tag, version, encoding, nx, ny, nz, channels, *box = VOL_HEADER.unpack_from(raw)
    if tag != b"VOL" or version != 3 or encoding != 1:
        raise ValueError(
            f"{path}: not a float32 Mitsuba .vol file (tag {tag!r}, version {version}, "
            f"encoding {encoding}; allowed: VOL, 3, 1)"
        )
    count = nx * ny * nz * channels
    if len(raw) != VOL_HEADER.size + 4 * count:
        raise ValueError(f"{path}: {len(raw)} bytes, the header announces {count} values")
    grid = np.frombuffer(raw, "<f4", count, VOL_HEADER.size).reshape(nz, ny, nx, channels)
    return grid, np.array(box[:3]), np.array(box[3:])


def to_world(bbox_min, bbox_max) -> np.ndarray:
    """Row-major (4, 4) transform [m] of the unit cube onto the box ``bbox_min`` ..
    ``bbox_max`` (Mitsuba 3's ``gridvolume`` ``to_world``)."""
    lo, hi = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    matrix = np.diag([*(hi - lo), 1.0])
    matrix[:3, 3] = lo
    return matrix


def export_volumes(run_dir, out_dir, *, steps=None, voxels: int = 96) -> Path:
    """Write the chromophore grids of a run's output steps (default all) into ``out_dir``
    (module docstring); ``voxels`` along the box's longest side, [8, 1024]. Returns the path of
    ``volumes.json``."""
    from decaysim.optics.appearance.medium import MediumGrid
    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.render.scene import Volumetric

    Volumetric(voxels=voxels)  # the range check of --medium-voxels
    run = RunFolder.open(run_dir)
    outputs = run.select(frames=steps)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    grid = MediumGrid(run.body, voxels)
    appearance = SkinAppearance()
    index = {"steps": [], "time_s": [], "files": {}}
    for output in outputs:
        frame = run.frame_inputs(output)
        weights = grid.weights(appearance, frame.node_fields, frame.node_positions)
        step = int(output["step"])
        index["steps"].append(step)
        index["time_s"].append(float(output["time_s"]))
        for name, weight in weights.items():
            path = write_vol(
                out_dir / f"{name}_{step:06d}.vol", weight, grid.bbox_min, grid.bbox_max
            )
            index["files"].setdefault(name, []).append(path.name)
    index.update(
        units={name: UNITS.get(name, "1") for name in index["files"]},
        bbox_min_m=grid.bbox_min.tolist(),
        bbox_max_m=grid.bbox_max.tolist(),
        shape_zyx=list(grid.shape),
        to_world=to_world(grid.bbox_min, grid.bbox_max).tolist(),
        scenario_hash=run.manifest.get("scenario_hash"),
    )
    path = out_dir / "volumes.json"
    with atomic_file(path, "w") as fh:
        json.dump(index, fh, indent=1)
    return path
