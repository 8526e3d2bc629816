"""Tetrahedral mesh primitives: local face and edge tables, volumes, boundary, dihedral angles.

Tets are ``(a, b, c, d)`` node index rows, positively oriented when
``det[b - a, c - a, d - a] > 0``; every function here is vectorised over the tets.
"""

from __future__ import annotations

import numpy as np

#: (4, 3) outward faces of a positively oriented tet (a, b, c, d), as local corner indices.
TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
#: (6, 2) the six edges of a tet, as local corner indices.
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def tet_signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed tet volumes [m^3], shape (m,), positive for positive orientation.

    ``nodes`` [m], shape (n, 3); ``tets`` node indices, shape (m, 4).
    """
    a, b, c, d = (nodes[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates [1], shape (k, 3), of 3-D points ``p`` projected into triangles.

    ``p`` and the triangle corners ``a``, ``b``, ``c`` [m] all have shape (k, 3).
    """
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - w1 - w2, w1, w2], axis=1)


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(rows, axis=0, return_inverse=True, return_counts=True)`` for non-negative
    integer rows, shape (k, d): the unique rows in lexicographic order, the (k,) inverse and
    the counts. Rows are packed into one int64 key where they fit (about 25 times faster)."""
    rows = np.asarray(rows, dtype=np.int64)
    base = int(rows.max()) + 1 if rows.size else 1
    if base ** rows.shape[1] >= 2**63:
        unique, inverse, counts = np.unique(rows, axis=0, return_inverse=True, return_counts=True)
        return unique, inverse.ravel(), counts
    keys = np.zeros(len(rows), dtype=np.int64)
    for column in rows.T:
        keys = keys * base + column
    unique, first, inverse, counts = np.unique(
        keys, return_index=True, return_inverse=True, return_counts=True
    )
    return rows[first], inverse, counts


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Faces that belong to exactly one tet, oriented outward, shape (k, 3).

    ``tets`` positively oriented node indices, shape (m, 4); faces come in tet order.
    """
    faces = tets[:, TET_FACES].reshape(-1, 3)
    _, inverse, counts = unique_rows(np.sort(faces, axis=1))
    return faces[counts[inverse] == 1]


def dihedral_angles(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Interior dihedral angles [rad], shape (m, 6), of each tet at its edges ``TET_EDGES``.

    ``nodes`` [m], shape (n, 3); ``tets`` node indices, shape (m, 4).
    """
    p = nodes[tets]
    # Outward normals of the four faces (face k is opposite to vertex 3 - k in TET_FACES order).
    normals = []
    for f in TET_FACES:
        a, b, c = p[:, f[0]], p[:, f[1]], p[:, f[2]]
        n = np.cross(b - a, c - a)
        normals.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))
    normals = np.stack(normals, axis=1)
    face_sets = [set(f) for f in TET_FACES]
    angles = []
    for e in TET_EDGES:
        f1, f2 = [k for k, s in enumerate(face_sets) if set(e) <= s]
        cos = -np.einsum("ij,ij->i", normals[:, f1], normals[:, f2])
        angles.append(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.stack(angles, axis=1)
