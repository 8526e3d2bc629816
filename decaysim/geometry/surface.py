"""Triangle surface meshes with an OBJ-style UV layout (separate position and UV indices).

A :class:`SurfaceMesh` keeps *simulation vertices* (welded positions, ``faces``) apart from
*render vertices* (one per distinct (position, UV) pair, split at UV seams). Mitsuba and OBJ
loaders only know render vertices; the solvers only know simulation vertices. The explicit map
between them is :meth:`SurfaceMesh.render_layout`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np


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
                    vertices.append([float(x) for x in parts[1:4]])
                elif tag == "vt":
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
