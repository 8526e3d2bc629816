"""Triangle surface meshes with an OBJ-style UV layout (separate position and UV indices).

A :class:`SurfaceMesh` keeps *simulation vertices* (welded positions, ``faces``) apart from
*render vertices* (one per distinct (position, UV) pair, split at UV seams). Mitsuba and OBJ
loaders only know render vertices; the solvers only know simulation vertices. The explicit map
between them is :meth:`SurfaceMesh.render_layout`.

User meshes (:func:`load_mesh`: OBJ, or PLY through plyfile) arrive in their own units and up
axis; :func:`to_body_frame` takes them to the body frame (metres, +z up), and
:func:`repair_surface` closes small holes and removes degenerate faces with MeshFix
(pymeshfix; Attene 2010), reporting what it changed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
"""Length units of user meshes -> metres per unit [m]."""
UP_AXES = {
    "+z": np.eye(3),
    # +90 degrees about x: +y (up) -> +z, +z (glTF/OBJ front) -> -y; a rotation, so outward
    # faces stay outward (the same mapping as Blender's glTF importer).
    "+y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
}
"""Up axis of user meshes -> rotation [1] into the body frame (+z up), shape (3, 3)."""
SNAP_M = 1e-9
"""Grid [m] that user mesh positions snap to in the body frame (:func:`to_body_frame`)."""


@dataclass(frozen=True)
class RenderLayout:
    """Render vertices of a surface: split at UV seams, in the order Mitsuba receives them.

    Attributes:
        to_sim: (n_render,) int, the simulation vertex of each render vertex.
        uv: (n_render, 2) float, texture coordinates [0, 1] (v up, as in OBJ).
        faces: (n_faces, 3) int, faces indexing render vertices (same order as ``faces``).
    """

    to_sim: np.ndarray
    uv: np.ndarray
    faces: np.ndarray


@dataclass
class SurfaceMesh:
    """A triangle mesh with optional UVs.

    Attributes:
        vertices: (n, 3) float64 positions [m].
        faces: (m, 3) int64 indices into ``vertices``, counter-clockwise seen from outside.
        uvs: (k, 2) float64 texture coordinates, or None.
        uv_faces: (m, 3) int64 indices into ``uvs`` (one UV corner per face corner), or None.
        name: label used in error messages (file name or asset part).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    name: str = "mesh"

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if (self.uvs is None) != (self.uv_faces is None):
            raise ValueError(f"{self.name}: uvs and uv_faces must be given together")
        if self.uvs is not None:
            self.uvs = np.asarray(self.uvs, dtype=np.float64).reshape(-1, 2)
            self.uv_faces = np.asarray(self.uv_faces, dtype=np.int64).reshape(-1, 3)
            if self.uv_faces.shape != self.faces.shape:
                raise ValueError(
                    f"{self.name}: uv_faces has shape {self.uv_faces.shape}, "
                    f"faces {self.faces.shape}"
                )

    @property
    def has_uv(self) -> bool:
        return self.uvs is not None

    def render_layout(self) -> RenderLayout:
        """Split vertices at UV seams: one render vertex per distinct (vertex, uv index) pair."""
        if not self.has_uv:
            n = len(self.vertices)
            return RenderLayout(np.arange(n), np.zeros((n, 2)), self.faces.copy())
        pairs = np.stack([self.faces.ravel(), self.uv_faces.ravel()], axis=1)
        unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
        return RenderLayout(unique[:, 0].copy(), self.uvs[unique[:, 1]], inverse.reshape(-1, 3))

    def face_areas(self) -> np.ndarray:
        """(m,) triangle areas [m^2]."""
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def enclosed_volume(self) -> float:
        """Signed enclosed volume [m^3] (positive for outward-facing faces)."""
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def bbox_diagonal(self) -> float:
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


def vertex_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit vertex normals: sums of the incident faces' area-weighted normals.

    Summed in a fixed order (``np.add.at``), so the result is bitwise reproducible, unlike a
    parallel scatter-add; computed on welded (simulation) vertices, so UV seams shade smoothly.
    """
    p = np.asarray(positions, dtype=np.float64)
    face_normal = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    normals = np.zeros_like(p)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normal)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)


def load_obj(path: str | os.PathLike, name: str | None = None) -> SurfaceMesh:
    """Read a triangle/polygon OBJ file keeping positions and UVs separately indexed.

    Polygons are fan-triangulated. Normals are ignored. Raises ValueError naming the file and line
    for malformed input.
    """
    path = os.fspath(path)
    vertices, uvs, faces, uv_faces, textured = [], [], [], [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            tag = parts[0]
            try:
                if tag == "v":
                    if len(parts) < 4:
                        raise ValueError("a vertex needs three coordinates x y z")
                    vertices.append([float(x) for x in parts[1:4]])
                elif tag == "vt":
                    if len(parts) < 3:
                        raise ValueError("a texture coordinate needs two values u v")
                    uvs.append([float(x) for x in parts[1:3]])
                elif tag == "f":
                    corners = [c.split("/") for c in parts[1:]]
                    if len(corners) < 3:
                        raise ValueError("a face needs at least 3 corners")
                    vi = [int(c[0]) for c in corners]
                    ti = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
                    has_vt = [t != 0 for t in ti]
                    if any(has_vt) and not all(has_vt):
                        raise ValueError("some corners have a texture index (vt) and some not")
                    vi = [i - 1 if i > 0 else len(vertices) + i for i in vi]
                    ti = [i - 1 if i > 0 else len(uvs) + i for i in ti]
                    for k in range(1, len(vi) - 1):
                        faces.append([vi[0], vi[k], vi[k + 1]])
                        uv_faces.append([ti[0], ti[k], ti[k + 1]])
                        textured.append((all(has_vt), lineno))
            except (ValueError, IndexError) as exc:
                raise ValueError(f"{path}:{lineno}: cannot parse {line.strip()!r}: {exc}") from None
    if not faces:
        raise ValueError(f"{path}: no faces")
    faces = np.asarray(faces, dtype=np.int64)
    if faces.max() >= len(vertices) or faces.min() < 0:
        bad = int(np.flatnonzero((faces >= len(vertices)).any(1) | (faces < 0).any(1))[0])
        raise ValueError(f"{path}: face {bad} references vertex outside 1..{len(vertices)}")
    with_uv = np.array([t for t, _ in textured])
    if with_uv.any() and not with_uv.all():
        first = textured[int(np.argmin(with_uv))][1]
        raise ValueError(
            f"{path}:{first}: face without texture indices (vt) in a mesh whose "
            "other faces have them; give every face UVs or none"
        )
    has_uv = bool(with_uv.all())
    uv_faces = np.asarray(uv_faces, dtype=np.int64) if has_uv else None
    if has_uv and (uv_faces.min() < 0 or uv_faces.max() >= len(uvs)):
        bad = int(np.flatnonzero((uv_faces >= len(uvs)).any(1) | (uv_faces < 0).any(1))[0])
        raise ValueError(
            f"{path}:{textured[bad][1]}: face {bad} references a texture "
            f"coordinate (vt) outside 1..{len(uvs)}"
        )
    return SurfaceMesh(
        np.asarray(vertices),
        faces,
        np.asarray(uvs) if has_uv else None,
        uv_faces,
        name=name or os.path.basename(path),
    )


def save_obj(mesh: SurfaceMesh, path: str | os.PathLike) -> None:
    """Write ``mesh`` as OBJ (positions, UVs when present, 1-based v/vt faces)."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f"# {mesh.name}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces\n")
        np.savetxt(fh, mesh.vertices, fmt="v %.9g %.9g %.9g")
        if mesh.has_uv:
            np.savetxt(fh, mesh.uvs, fmt="vt %.9g %.9g")
            corners = np.stack([mesh.faces + 1, mesh.uv_faces + 1], axis=2).reshape(-1, 6)
            np.savetxt(fh, corners, fmt="f %d/%d %d/%d %d/%d")
        else:
            np.savetxt(fh, mesh.faces + 1, fmt="f %d %d %d")


def to_body_frame(mesh: SurfaceMesh, *, units: str = "m", up: str = "+z") -> SurfaceMesh:
    """``mesh`` in the body frame: positions in ``units`` (:data:`UNITS`) with ``up`` (one of
    :data:`UP_AXES`) up, scaled to metres, rotated to +z up and snapped to :data:`SNAP_M` (UVs
    and faces unchanged).

    The snap makes the conversion exact: the scaled positions carry rounding errors of about
    1e-17 m, to which fTetWild's tet mesh is not stable, so without it a centimetre mesh and its
    metre twin would mesh into different bodies. ValueError naming the option and the allowed
    values for unknown units or axes.
    """
    if units not in UNITS:
        raise ValueError(f"units = {units!r}; allowed: {', '.join(UNITS)}")
    if up not in UP_AXES:
        raise ValueError(f"up = {up!r}; allowed: {', '.join(UP_AXES)}")
    vertices = (mesh.vertices @ UP_AXES[up].T) * UNITS[units]
    return replace(mesh, vertices=np.round(vertices / SNAP_M) * SNAP_M)


def load_mesh(
    path: str | os.PathLike, *, units: str = "m", up: str = "+z", name: str | None = None
) -> SurfaceMesh:
    """A user surface mesh (``.obj`` with :func:`load_obj`, ``.ply`` with :func:`load_ply`) in
    the body frame (:func:`to_body_frame`: ``units`` and ``up`` describe the file).

    ValueError naming the file for other suffixes and malformed files."""
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    readers = {".obj": load_obj, ".ply": load_ply}
    if suffix not in readers:
        raise ValueError(f"{path}: unknown mesh format {suffix!r}; allowed: .obj, .ply")
    return to_body_frame(readers[suffix](path, name=name), units=units, up=up)


# Per-vertex texture coordinate names in PLY files (Blender, MeshLab and others).
PLY_UV_NAMES = (("u", "v"), ("s", "t"), ("texture_u", "texture_v"))


def load_ply(path: str | os.PathLike, name: str | None = None) -> SurfaceMesh:
    """Read a PLY triangle/polygon mesh (ASCII or binary, any property types) with plyfile.

    Polygons are fan-triangulated; per-vertex UVs (``u, v``, ``s, t`` or ``texture_u,
    texture_v``) become the UV layout. ValueError naming the file for unreadable files or
    missing ``vertex``/``face`` elements."""
    from plyfile import PlyData, PlyParseError

    path = os.fspath(path)
    try:
        data = PlyData.read(path)
        vertex, face = data["vertex"].data, data["face"].data
    except (PlyParseError, KeyError, ValueError, OSError) as exc:
        raise ValueError(f"{path}: not a readable PLY mesh ({exc})") from None
    names = vertex.dtype.names
    vertices = np.stack([vertex[k] for k in "xyz"], axis=1).astype(np.float64)
    indices = face.dtype.names[0]
    polygons = list(face[indices])
    sizes = np.array([len(p) for p in polygons])
    if sizes.size == 0 or sizes.min() < 3:
        raise ValueError(f"{path}: no faces, or a face with fewer than 3 corners")
    flat = np.concatenate(polygons).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    fan = np.repeat(np.arange(len(sizes)), sizes - 2)
    k = np.arange(len(fan)) - np.repeat(np.cumsum(sizes - 2) - (sizes - 2), sizes - 2)
    first = flat[starts[fan]]
    faces = np.stack([first, flat[starts[fan] + k + 1], flat[starts[fan] + k + 2]], axis=1)
    if faces.max() >= len(vertices) or faces.min() < 0:
        raise ValueError(f"{path}: a face references a vertex outside 0..{len(vertices) - 1}")
    uv_names = next((pair for pair in PLY_UV_NAMES if set(pair) <= set(names)), None)
    uvs = None if uv_names is None else np.stack([vertex[n] for n in uv_names], axis=1)
    return SurfaceMesh(
        vertices,
        faces,
        uvs,
        None if uvs is None else faces.copy(),
        name=name or os.path.basename(path),
    )


def _defects(mesh: SurfaceMesh) -> dict[str, int]:
    """Counts of what :func:`repair_surface` repairs: open and non-manifold edges, degenerate
    faces (a repeated vertex or area <= 1e-12 of the squared bounding-box diagonal) and
    connected components."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = mesh.faces
    edges = np.sort(np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    tiny = mesh.face_areas() <= 1e-12 * mesh.bbox_diagonal() ** 2
    n = len(mesh.vertices)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    used = np.zeros(n, bool)
    used[F.ravel()] = True
    labels = connected_components(graph, directed=False)[1]
    return {
        "open_edges": int((counts == 1).sum()),
        "non_manifold_edges": int((counts > 2).sum()),
        "degenerate_faces": int((repeated | tiny).sum()),
        "components": int(np.unique(labels[used]).size),
    }


def repair_surface(mesh: SurfaceMesh) -> tuple[SurfaceMesh, dict]:
    """Close holes, remove degenerate faces, non-manifold pieces, self-intersections and small
    disconnected components with MeshFix (pymeshfix, Attene 2010); a mesh without open,
    non-manifold edges and degenerate faces comes back unchanged.

    MeshFix rebuilds the triangulation, so the UVs of a repaired mesh are rebuilt by the
    automatic atlas (:func:`decaysim.geometry.uv_atlas.build_atlas`). Returns the mesh and a
    JSON-ready report: ``mesh``, ``changed``, ``vertices``/``faces`` and each defect count of
    :func:`_defects` as ``[before, after]``, and ``uvs`` (``kept``, ``rebuilt`` or ``none``).
    """
    import pymeshfix

    before = _defects(mesh)
    report = {"mesh": mesh.name, "changed": False}
    if not any(before[k] for k in ("open_edges", "non_manifold_edges", "degenerate_faces")):
        counts = {"vertices": len(mesh.vertices), "faces": len(mesh.faces), **before}
        uvs = "kept" if mesh.has_uv else "none"
        return mesh, {**report, **{k: [v, v] for k, v in counts.items()}, "uvs": uvs}
    fix = pymeshfix.MeshFix(mesh.vertices, mesh.faces)
    fix.repair()
    repaired = SurfaceMesh(np.asarray(fix.points), np.asarray(fix.faces), name=mesh.name)
    if repaired.enclosed_volume() < 0:
        repaired = SurfaceMesh(repaired.vertices, repaired.faces[:, ::-1].copy(), name=mesh.name)
    if mesh.has_uv:
        from decaysim.geometry.uv_atlas import build_atlas

        repaired.uvs, repaired.uv_faces, _ = build_atlas(repaired.vertices, repaired.faces)
    after = _defects(repaired)
    report.update(
        changed=True,
        vertices=[len(mesh.vertices), len(repaired.vertices)],
        faces=[len(mesh.faces), len(repaired.faces)],
        **{k: [before[k], after[k]] for k in before},
        uvs="rebuilt" if mesh.has_uv else "none",
    )
    return repaired, report


def load_user_meshes(
    skin, bones=(), flesh=None, *, units: str = "m", up: str = "+z", repair: bool = False
) -> tuple[SurfaceMesh, list[SurfaceMesh], SurfaceMesh | None, list[dict]]:
    """The skin, bone and optional flesh meshes of the files ``skin``, ``bones``, ``flesh``
    (:func:`load_mesh` in ``units`` with ``up`` up), each repaired (:func:`repair_surface`)
    when ``repair``. Returns ``(skin, bones, flesh, reports)`` with one report per repaired
    mesh (empty without ``repair``)."""
    meshes = [load_mesh(p, units=units, up=up) for p in (skin, *bones, *([flesh] if flesh else []))]
    reports = []
    if repair:
        meshes, reports = (list(x) for x in zip(*(repair_surface(m) for m in meshes)))
    skin_mesh, rest = meshes[0], meshes[1:]
    flesh_mesh = rest.pop() if flesh else None
    return skin_mesh, rest, flesh_mesh, reports


def repair_summary(report: dict) -> str:
    """One line saying what :func:`repair_surface` changed (its ``report``)."""
    if not report["changed"]:
        return f"{report['mesh']}: nothing to repair"
    changes = [
        f"{label} {report[key][0]} -> {report[key][1]}"
        for key, label in (
            ("open_edges", "open edges"),
            ("degenerate_faces", "degenerate faces"),
            ("non_manifold_edges", "non-manifold edges"),
            ("components", "components"),
            ("vertices", "vertices"),
            ("faces", "faces"),
        )
        if report[key][0] != report[key][1]
    ]
    return f"{report['mesh']}: repaired ({', '.join(changes)}; UVs {report['uvs']})"
