"""Automatic UV atlas for closed triangle meshes through xatlas (Young 2018-2024, the C++ library
behind Blender's and Godot's lightmap unwrapping; ``pip install xatlas``), plus the checks on it.

xatlas splits the surface into charts (LSCM-parametrised, or planar where a chart is flat) and
packs them with a gutter. Added here: a per-face texel-density multiplier (faces with different
multipliers are given to xatlas as separate meshes scaled by their multiplier, so they never
share a chart and pack at proportionally finer texels); consistent winding (xatlas' planar
charts may come out mirrored: they are mirrored back); one exact density (each chart is scaled
to UV area = surface area times the multiplier squared before it is packed, and is placed in
double precision where xatlas put it); and a square atlas whose gutter is counted in texels of
the texture side ``resolution`` (the upright charts are packed again, with xatlas' packer, at
the highest density at which they fit one ``resolution``^2 atlas unshrunk).

Measured on the procedural arm (test preset, 6404 faces, 1024^2, gutter 4 texels; the
hand-written box charts and shelf packing this replaced in brackets, same run): texels inside a
chart 52 % (24 %), p95 of the per-face stretch (singular value ratio of the surface -> UV map)
1.06 (1.42), 22 charts (70); about 6 s (0.6 s) on a loaded 2-core machine.
"""

from __future__ import annotations

import numpy as np

from decaysim.geometry.raster import rasterize_uv


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z component of the cross product of 2-D vectors (..., 2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (m, 3) and face areas (m,) [m^2]."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(double_area, 1e-300)[:, None], 0.5 * double_area


def face_neighbours(faces: np.ndarray) -> np.ndarray:
    """(m, 3) face across each edge (corner k -> k+1) of a closed, manifold, oriented mesh."""
    m = len(faces)
    heads = faces.ravel()
    tails = np.roll(faces, -1, axis=1).ravel()
    n = int(faces.max()) + 1
    key = heads * n + tails
    twin_key = tails * n + heads
    order = np.argsort(key)
    pos = np.searchsorted(key[order], twin_key)
    pos = np.minimum(pos, len(key) - 1)
    twin = order[pos]
    if not np.array_equal(key[twin], twin_key):
        raise ValueError("mesh is not closed, manifold and consistently oriented")
    return (twin // 3).reshape(m, 3)


FILL_START = 0.8
"""Share of the atlas the charts' area covers at the first packing attempt [1]."""
FILL_STEP = 0.97
"""Texel density factor between packing attempts [1]."""


def _mesh_charts(atlas, mesh: int) -> np.ndarray:
    """(faces of the mesh,) chart id of each face of xatlas mesh ``mesh``."""
    count = atlas.get_mesh_chart_count(mesh)
    charts = [np.asarray(atlas.get_mesh_chart(mesh, c).faces, np.int64) for c in range(count)]
    chart = np.empty(sum(len(c) for c in charts), np.int64)
    for c, members in enumerate(charts):
        chart[members] = c
    return chart


def _pack_options(xatlas, *, resolution: int, padding: int, texels_per_unit: float = 0.0):
    options = xatlas.PackOptions()
    options.resolution = int(resolution)
    options.padding = int(padding)
    options.texels_per_unit = float(texels_per_unit)
    options.bruteForce = False
    options.rotate_charts = False  # xatlas turns a chart by 90 degrees by transposing: a mirror
    return options


def build_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    density_scale: np.ndarray | None = None,
    gutter_texels: float = 4.0,
    resolution: int = 1024,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UV atlas of a closed, outward-oriented triangle mesh (module docstring).

    Args:
        vertices: (n, 3) positions [m].
        faces: (m, 3) vertex indices, counter-clockwise seen from outside.
        density_scale: optional (m,) per-face texel-density multiplier [1]; faces with different
            multipliers never share a chart. None: uniform density.
        gutter_texels: minimum gap between charts [texels at ``resolution``].
        resolution: texture side the gutter refers to [texels].

    Returns:
        uvs (k, 2) in [0, 1]^2, uv_faces (m, 3) indices into uvs (counter-clockwise in UV
        too), face_chart (m,) chart ids. Texel density sqrt(UV area / world area) is the same
        for every chart up to ``density_scale`` (to rounding: each chart is scaled to it).
    """
    import xatlas

    vertices = np.asarray(vertices, float)
    faces = np.asarray(faces, np.int64)
    m = len(faces)
    scale_face = (
        np.ones(m)
        if density_scale is None
        else np.broadcast_to(np.asarray(density_scale, float), (m,)).copy()
    )
    if not np.all(np.isfinite(scale_face) & (scale_face > 0)):
        raise ValueError("density_scale must be finite and positive")
    padding = max(int(np.ceil(gutter_texels / 2)), 1)  # xatlas pads each chart: gap 2 x padding
    # 1. charts: one xatlas mesh per density multiplier, scaled by it (packed coarsely: only
    # their parametrisation is kept, in metres of the scaled surface)
    groups = [np.flatnonzero(scale_face == s) for s in np.unique(scale_face)]
    _, areas = face_normals(vertices, faces)
    scaled_area = float((areas * scale_face**2).sum())
    coarse = 256.0 / np.sqrt(scaled_area)  # texels per metre of the first packing
    charting = xatlas.Atlas()
    for members in groups:
        used, local = np.unique(faces[members], return_inverse=True)
        positions = vertices[used] * scale_face[members[0]]
        charting.add_mesh(positions.astype(np.float32), local.reshape(-1, 3).astype(np.uint32))
    first = _pack_options(xatlas, resolution=0, padding=1, texels_per_unit=coarse)
    charting.generate(xatlas.ChartOptions(), first)
    size = np.array([charting.width, charting.height], float) / coarse
    uv_parts, face_parts, offset = [], [], 0
    for g in range(len(groups)):
        _, corner, uv = charting[g]
        uv = uv.astype(float) * size  # metres of the scaled surface, the same for every mesh
        chart = _mesh_charts(charting, g)
        t = uv[corner]
        signed = _cross2(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        mirrored = np.bincount(chart, signed) < 0  # planar charts may come out mirrored
        vertex_chart = np.empty(len(uv), np.int64)
        vertex_chart[corner.ravel()] = np.repeat(chart, 3)
        uv[mirrored[vertex_chart], 0] *= -1.0
        # each chart scaled to the exact density: UV area = scaled surface area
        t = uv[corner]
        uv_area = np.bincount(chart, 0.5 * np.abs(_cross2(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])))
        world = np.bincount(chart, areas[groups[g]]) * scale_face[groups[g][0]] ** 2
        uv *= np.sqrt(world / np.maximum(uv_area, 1e-300))[vertex_chart][:, None]
        uv_parts.append(uv)
        face_parts.append(corner.astype(np.int64) + offset)
        offset += len(uv)
    order = np.concatenate(groups)
    uv_faces = np.empty((m, 3), np.int64)
    uv_faces[order] = np.concatenate(face_parts)
    # 2. pack the upright charts into resolution^2: the densest packing xatlas fits in one
    # atlas with every chart at the one density (xatlas shrinks charts it cannot place), from
    # charts covering FILL_START of it down in steps of FILL_STEP
    uv = np.concatenate(uv_parts)
    density = resolution * np.sqrt(FILL_START / scaled_area)  # texels per metre
    for _ in range(60):
        packing = xatlas.Atlas()
        packing.add_uv_mesh(uv.astype(np.float32), uv_faces.astype(np.uint32))
        options = _pack_options(
            xatlas, resolution=resolution, padding=padding, texels_per_unit=density
        )
        packing.generate(xatlas.ChartOptions(), options)
        if packing.atlas_count == 1:
            mapping, packed_faces, packed = packing[0]
            packed = packed.astype(float) * [packing.width, packing.height] / resolution
            face_chart = _mesh_charts(packing, 0)
            vertex_chart = np.empty(len(packed), np.int64)
            vertex_chart[packed_faces.ravel()] = np.repeat(face_chart, 3)
            placed = _Placement(uv[mapping], packed, vertex_chart)
            if placed.scale.min() >= (1.0 - 1e-3) * density / resolution:
                break
        density *= FILL_STEP
    else:
        raise RuntimeError(f"xatlas: the charts do not fit one {resolution}^2 atlas")
    uvs = placed.at(density / resolution)
    return np.clip(uvs, 0.0, 1.0), packed_faces.astype(np.int64), face_chart


class _Placement:
    """Where xatlas placed the charts ``source`` (k, 2) [m]: per chart (ids ``chart``, (k,)) the
    rotation, scale and translation that fit the ``packed`` (k, 2) corners best (2-D
    Procrustes). xatlas returns float32 UVs and fits charts to whole texels (scales a few
    per cent above the packing's); :meth:`at` places the double-precision charts at one scale,
    inside the footprints xatlas packed them in where that scale is not above theirs."""

    def __init__(self, source: np.ndarray, packed: np.ndarray, chart: np.ndarray):
        n = int(chart.max()) + 1
        count = np.bincount(chart, minlength=n)[:, None]
        source_mean = np.stack([np.bincount(chart, source[:, k], n) for k in range(2)], 1)
        self.packed_mean = np.stack([np.bincount(chart, packed[:, k], n) for k in range(2)], 1)
        self.packed_mean /= count
        self.p = source - (source_mean / count)[chart]
        q = packed - self.packed_mean[chart]
        dot = np.bincount(chart, (self.p * q).sum(1), n)
        cross = np.bincount(chart, _cross2(self.p, q), n)
        self.angle = np.arctan2(cross, dot)
        self.scale = np.hypot(dot, cross) / np.bincount(chart, (self.p**2).sum(1), n)
        self.chart = chart

    def at(self, scale: float) -> np.ndarray:
        """(k, 2) UVs of the charts at ``scale`` [1/m]."""
        angle = self.angle[self.chart]
        c, s = np.cos(angle), np.sin(angle)
        p = self.p
        rotated = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], 1)
        return self.packed_mean[self.chart] + scale * rotated


def chart_overlaps(uvs, uv_faces, face_chart, resolution: int = 512) -> tuple[int, np.ndarray]:
    """Overlap diagnostics at the centres of a ``resolution``^2 pixel grid.

    Pixels are covered strictly (:func:`~decaysim.geometry.raster.rasterize_uv` with
    ``strict=True``), so a pixel centre on an edge two faces of a chart share is no overlap.
    Returns (n_cross, self_overlapping): the number of pixels covered by two or more different
    charts, and the ids of charts that cover some pixel twice themselves.
    """
    pixel, face, _ = rasterize_uv(uvs, uv_faces, resolution, strict=True, every=True)
    n_charts = int(face_chart.max()) + 1
    key, count = np.unique(pixel * n_charts + face_chart[face], return_counts=True)
    n_cross = int((np.bincount(key // n_charts) > 1).sum())
    return n_cross, np.unique(key[count > 1] % n_charts)


def chart_density(vertices, faces, uvs, uv_faces, face_chart) -> np.ndarray:
    """Texel density per chart, sqrt(UV area / world area) [1/m in UV units]."""
    _, world = face_normals(np.asarray(vertices, float), faces)
    t = uvs[uv_faces]
    uv_area = 0.5 * np.abs(_cross2(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))
    n = int(face_chart.max()) + 1
    return np.sqrt(np.bincount(face_chart, uv_area, n) / np.bincount(face_chart, world, n))
