"""Layered input surfaces (skin, optional flesh boundary, bones) -> labelled tetrahedral mesh.

The flesh volume is tetrahedralised with fTetWild (``pytetwild``, Hu et al. 2020) together with
every bone surface, so the bone boundaries are embedded in the tet mesh (within the envelope);
tets whose centroid lies inside a bone are labelled bone (F17 3.1: "bones are part of the
volume but do not take part in blood flow or drying"). Inputs are validated first, with errors
that name the file, the element and the value. Results are cached by a hash of the inputs and
parameters, since fTetWild's output varies from run to run (DESIGN section 6).

Meshing is scale-independent: fTetWild has absolute tolerances (it hangs on a 1e-6 m sphere
that it meshes in seconds at 0.1 m), so the inputs are scaled by a power of two, which is exact,
into the size window :data:`FTETWILD_DIAGONAL` and the nodes scaled back. Before any work an
edge length that does not suit the body is refused (:func:`check_edge_length`): fewer than
:data:`MIN_EDGES_ACROSS` edges across the body, or more than :data:`MAX_TETS_ESTIMATE` tets.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from decaysim.geometry.surface import SurfaceMesh
from decaysim.geometry.tets import tet_signed_volumes
from decaysim.io.atomic import atomic_savez
from decaysim.io.cache import cache_root

MESHING_CACHE_VERSION = 1

FTETWILD_DIAGONAL = (0.125, 2.0)
"""[m] bounding-box diagonals that fTetWild meshes as intended (its absolute tolerances suit
bodies of this size); other inputs are scaled by a power of two into this window."""
MIN_EDGES_ACROSS = 4.0
"""[1] the fewest tet edges across the body's thinnest bounding-box side."""
MAX_TETS_ESTIMATE = 2_000_000
"""[1] the most tets a meshing may be estimated to make (enclosed volume over the volume of a
regular tet of the edge length; fTetWild makes about 1.6 times as many)."""


class MeshValidationError(ValueError):
    """An input surface cannot be used; the message names the mesh, the element and the value."""


class MeshSizeError(ValueError):
    """The tet edge length does not suit the body's size (callers prefix the option's name)."""


@dataclass(frozen=True)
class MeshingParams:
    """fTetWild parameters.

    Attributes:
        edge_length: target tet edge length [m] (fTetWild ``edge_length_abs``).
        envelope: maximum distance of the tet boundary from the input surfaces [m].
        optimize: run fTetWild's quality optimisation.
    """

    edge_length: float
    envelope: float
    optimize: bool = True

    def __post_init__(self):
        if not (np.isfinite(self.edge_length) and self.edge_length > 0):
            raise ValueError(f"edge_length must be > 0 [m], got {self.edge_length}")
        if not (np.isfinite(self.envelope) and 0 < self.envelope < self.edge_length):
            raise ValueError(
                f"envelope must be in (0, edge_length={self.edge_length}) [m], got {self.envelope}"
            )


@dataclass
class TetMesh:
    """A labelled tetrahedral mesh.

    Attributes:
        nodes: (n, 3) float64 node positions [m].
        tets: (m, 4) int64 node indices, positively oriented (det[b-a, c-a, d-a] > 0).
        tet_is_bone: (m,) bool, tet lies inside a bone.
    """

    nodes: np.ndarray
    tets: np.ndarray
    tet_is_bone: np.ndarray


# --------------------------------------------------------------------------- validation


def _edge_table(faces: np.ndarray):
    """Directed half-edges (a, b) of every face corner, and their undirected keys."""
    directed = np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2)
    undirected = np.sort(directed, axis=1)
    return directed, undirected


def face_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(m,) connected-component label of each face (faces connected through shared vertices)."""
    m = len(faces)
    rows = np.repeat(np.arange(m), 3)
    graph = coo_matrix((np.ones(3 * m), (rows, faces.ravel())), shape=(m, n_vertices)).tocsr()
    adjacency = graph @ graph.T
    return connected_components(adjacency, directed=False)[1]


def _component_volumes(mesh: SurfaceMesh, labels: np.ndarray) -> np.ndarray:
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return np.bincount(labels, weights=signed)


def validate_surface(mesh: SurfaceMesh) -> None:
    """Raise :class:`MeshValidationError` unless ``mesh`` is a clean closed outward surface.

    Checks, in order: finite coordinates, face indices in range, degenerate faces (repeated
    vertex or area below 1e-12 of the squared bounding-box diagonal), non-manifold edges
    (more than two faces), open boundary (not watertight), inconsistent orientation, inward-facing
    components (negative enclosed volume) and self-intersections.
    """
    name, V, F = mesh.name, mesh.vertices, mesh.faces
    bad = np.flatnonzero(~np.isfinite(V).all(axis=1))
    if bad.size:
        raise MeshValidationError(
            f"{name}: vertex {bad[0]} has non-finite coordinates {V[bad[0]].tolist()} "
            f"({bad.size} such vertices); all coordinates must be finite numbers [m]"
        )
    if len(F) == 0:
        raise MeshValidationError(f"{name}: has no faces")
    out = np.flatnonzero(((F < 0) | (F >= len(V))).any(axis=1))
    if out.size:
        raise MeshValidationError(
            f"{name}: face {out[0]} references vertex {F[out[0]].tolist()}, allowed 0..{len(V) - 1}"
        )
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    tiny = mesh.face_areas() <= 1e-12 * mesh.bbox_diagonal() ** 2
    bad = np.flatnonzero(repeated | tiny)
    if bad.size:
        f = bad[0]
        raise MeshValidationError(
            f"{name}: face {f} (vertices {F[f].tolist()}) is degenerate: area "
            f"{mesh.face_areas()[f]:.3g} m^2 ({bad.size} degenerate faces); faces need three "
            "distinct, non-collinear vertices"
        )
    directed, undirected = _edge_table(F)
    keys, inverse, counts = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    over = np.flatnonzero(counts > 2)
    if over.size:
        e = over[0]
        faces_on = np.flatnonzero(inverse == e) // 3
        raise MeshValidationError(
            f"{name}: edge {keys[e].tolist()} is shared by {counts[e]} faces "
            f"{faces_on.tolist()}: non-manifold ({over.size} such edges); every edge must "
            "border exactly 2 faces"
        )
    open_ = np.flatnonzero(counts == 1)
    if open_.size:
        e = open_[0]
        f = int(np.flatnonzero(inverse == e)[0] // 3)
        raise MeshValidationError(
            f"{name}: edge {keys[e].tolist()} of face {f} borders only one face: the surface is "
            f"not watertight ({open_.size} open edges); close the holes"
        )
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    if (dcounts > 1).any():
        d_keys, d_inv = np.unique(directed, axis=0, return_inverse=True)
        e = int(np.flatnonzero(dcounts > 1)[0])
        faces_on = (np.flatnonzero(d_inv.ravel() == e) // 3).tolist()
        raise MeshValidationError(
            f"{name}: faces {faces_on} both traverse edge {d_keys[e].tolist()} in the same "
            "direction: inconsistent orientation; orient all faces counter-clockwise seen "
            "from outside"
        )
    labels = face_components(F, len(V))
    volumes = _component_volumes(mesh, labels)
    inward = np.flatnonzero(volumes <= 0)
    if inward.size:
        c = inward[0]
        f = int(np.flatnonzero(labels == c)[0])
        raise MeshValidationError(
            f"{name}: the component containing face {f} faces inward (enclosed volume "
            f"{volumes[c]:.4g} m^3, must be > 0); flip its face winding"
        )
    hit = find_self_intersection(V, F)
    if hit is not None:
        raise MeshValidationError(
            f"{name}: faces {hit[0]} and {hit[1]} intersect each other (vertices "
            f"{F[hit[0]].tolist()} and {F[hit[1]].tolist()}); the surface must not self-intersect"
        )


def _segments_hit_triangles(p0, p1, a, b, c, eps=1e-12):
    """Vectorised segment-triangle intersection (Moeller-Trumbore); (k,) bool."""
    d = p1 - p0
    e1, e2 = b - a, c - a
    pvec = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    ok = np.abs(det) > eps * np.linalg.norm(d, axis=1) * np.linalg.norm(
        e1, axis=1
    ) * np.linalg.norm(e2, axis=1)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = p0 - a
    u = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = np.einsum("ij,ij->i", d, qvec) * inv
    t = np.einsum("ij,ij->i", e2, qvec) * inv
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def _size_classes(half: np.ndarray) -> np.ndarray:
    """(m,) size class of each box: ``floor(log2)`` of its largest half-extent relative to the
    smallest positive one, so the boxes of one class differ in size by less than a factor 2."""
    size = half.max(axis=1)
    smallest = size[size > 0].min() if (size > 0).any() else 1.0
    return np.floor(np.log2(np.maximum(size, smallest) / smallest)).astype(np.int64)


def overlapping_boxes(lo: np.ndarray, hi: np.ndarray, *, chunk: int = 200_000):
    """Yield ``(k, 2)`` index arrays ``i < j`` of the axis-aligned boxes ``[lo, hi]`` [m],
    shape (m, 3) each, that overlap (closed boxes); every overlapping pair exactly once.

    Boxes are grouped into size classes within a factor 2 (:func:`_size_classes`) with one
    k-d tree over the box centres per class. Two boxes overlap only if their centres are
    within the sum of their largest half-extents (Chebyshev distance), so a query between two
    classes uses the sum of the two classes' largest half-extents and returns about as many
    candidates as there are overlapping pairs, however mixed the sizes: O(n log n) time for a
    surface mesh, memory bounded by ``chunk`` query boxes at a time.
    """
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    labels = _size_classes(half)
    classes = [np.flatnonzero(labels == c) for c in np.unique(labels)]
    trees = [cKDTree(centre[members]) for members in classes]
    reach = [half[members].max() for members in classes]
    for a, members_a in enumerate(classes):
        for b in range(a, len(classes)):
            members_b, radius = classes[b], reach[a] + reach[b]
            for start in range(0, len(members_a), chunk):
                part = members_a[start : start + chunk]
                if a == b and start == 0 and len(part) == len(members_a):
                    near = trees[a].query_pairs(radius, p=np.inf, output_type="ndarray")
                else:
                    near = cKDTree(centre[part]).sparse_distance_matrix(
                        trees[b], radius, p=np.inf, output_type="ndarray"
                    )
                    near = np.stack([near["i"], near["j"]], axis=1)
                i, j = part[near[:, 0]], members_b[near[:, 1]]
                keep = ((lo[i] <= hi[j]) & (lo[j] <= hi[i])).all(axis=1)
                if a == b:
                    keep &= i < j  # a class against itself in chunks: each pair once
                pairs = np.sort(np.stack([i[keep], j[keep]], axis=1), axis=1)
                if len(pairs):
                    yield pairs


def find_self_intersection(V: np.ndarray, F: np.ndarray) -> tuple[int, int] | None:
    """Return one pair of intersecting faces that share no vertex, or None.

    ``V`` vertex positions [m], shape (n, 3); ``F`` faces, shape (m, 3). Candidate pairs are
    the faces whose bounding boxes overlap (:func:`overlapping_boxes`, O(m log m) and bounded
    memory for any mix of triangle sizes); each candidate is tested edge-against-triangle both
    ways, vectorised over a chunk of candidates.
    """
    tri = V[F]
    for pairs in overlapping_boxes(tri.min(axis=1), tri.max(axis=1)):
        i, j = pairs[:, 0], pairs[:, 1]
        apart = ~(F[i][:, :, None] == F[j][:, None, :]).any(axis=(1, 2))
        i, j = i[apart], j[apart]
        hit = np.zeros(len(i), dtype=bool)
        for first, second in ((i, j), (j, i)):
            a, b, c = (tri[second, k] for k in range(3))
            for k in range(3):
                hit |= _segments_hit_triangles(tri[first, k], tri[first, (k + 1) % 3], a, b, c)
        where = np.flatnonzero(hit)
        if where.size:
            return int(i[where[0]]), int(j[where[0]])
    return None


def concatenate(meshes: list[SurfaceMesh], name: str = "layers") -> SurfaceMesh:
    """One surface holding all ``meshes`` (vertex indices offset, UVs dropped)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    return SurfaceMesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
        name=name,
    )


def winding_numbers(surface: SurfaceMesh, points: np.ndarray) -> np.ndarray:
    """(n,) generalised winding number of ``points`` w.r.t. ``surface`` (1 inside, 0 outside)."""
    import igl

    return igl.fast_winding_number(
        surface.vertices, surface.faces, np.ascontiguousarray(points, float)
    )


def validate_layers(
    skin: SurfaceMesh, bones: list[SurfaceMesh], flesh: SurfaceMesh | None = None
) -> None:
    """Validate each surface and their nesting: bones inside the flesh, flesh inside the skin.

    Raises :class:`MeshValidationError` naming the offending mesh and vertex.
    """
    for mesh in [skin, *([flesh] if flesh is not None else []), *bones]:
        validate_surface(mesh)
    volume = flesh if flesh is not None else skin
    if flesh is not None:
        _require_inside(flesh, skin, "skin")
    for bone in bones:
        _require_inside(bone, volume, volume.name)
    if bones:
        layers = [volume, *bones]
        combined = concatenate(layers)
        hit = find_self_intersection(combined.vertices, combined.faces)
        if hit is not None:
            owner = np.repeat(np.arange(len(layers)), [len(m.faces) for m in layers])
            names = [layers[owner[h]].name for h in hit]
            raise MeshValidationError(
                f"surfaces {names[0]} and {names[1]} intersect (faces {hit[0]} and {hit[1]} of the "
                "combined layers); bones must lie strictly inside the flesh and apart from each "
                "other"
            )


def _require_inside(inner: SurfaceMesh, outer: SurfaceMesh, outer_name: str) -> None:
    w = winding_numbers(outer, inner.vertices)
    outside = np.flatnonzero(w < 0.5)
    if outside.size:
        v = outside[0]
        raise MeshValidationError(
            f"{inner.name}: vertex {v} at {np.round(inner.vertices[v], 6).tolist()} lies outside "
            f"{outer_name} (winding number {w[v]:.3f}, must be 1; {outside.size} vertices outside)"
        )


# --------------------------------------------------------------------------- tetrahedralisation


def check_edge_length(volume: SurfaceMesh, edge_length: float) -> None:
    """Raise :class:`MeshSizeError` unless ``edge_length`` [m] suits the closed surface
    ``volume``: at least :data:`MIN_EDGES_ACROSS` edges across its thinnest bounding-box side
    and at most :data:`MAX_TETS_ESTIMATE` estimated tets (``force`` in
    :func:`tetrahedralize_layers` skips this)."""
    thinnest = float((volume.vertices.max(axis=0) - volume.vertices.min(axis=0)).min())
    if thinnest < MIN_EDGES_ACROSS * edge_length:
        raise MeshSizeError(
            f"{edge_length:g} m gives {thinnest / edge_length:.2g} tet edges across "
            f"{volume.name} ({thinnest:.3g} m at its thinnest); allowed: at most "
            f"{thinnest / MIN_EDGES_ACROSS:.3g} m ({MIN_EDGES_ACROSS:g} edges across), "
            "or --force"
        )
    enclosed = volume.enclosed_volume()
    estimate = enclosed / (edge_length**3 / (6.0 * math.sqrt(2.0)))
    if estimate > MAX_TETS_ESTIMATE:
        smallest = (enclosed * 6.0 * math.sqrt(2.0) / MAX_TETS_ESTIMATE) ** (1.0 / 3.0)
        raise MeshSizeError(
            f"{edge_length:g} m gives about {estimate:.3g} tets for {volume.name} "
            f"({enclosed:.3g} m^3); allowed: at least {smallest:.3g} m "
            f"(at most {MAX_TETS_ESTIMATE:.0e} tets), or --force"
        )


def ftetwild_scale(diagonal: float) -> float:
    """The power of two [1] that brings a bounding-box ``diagonal`` [m] into
    :data:`FTETWILD_DIAGONAL` (1 inside it); multiplying by it is exact."""
    low, high = FTETWILD_DIAGONAL
    if diagonal < low:
        return math.ldexp(1.0, math.ceil(math.log2(low / diagonal)))
    if diagonal >= high:
        return math.ldexp(1.0, -(math.floor(math.log2(diagonal / high)) + 1))
    return 1.0


def cache_dir() -> Path:
    """Folder of cached tet meshes: ``tetmesh`` in the cache folder (:mod:`decaysim.io.cache`)."""
    return cache_root() / "tetmesh"


def _input_hash(volume: SurfaceMesh, bones: list[SurfaceMesh], params: MeshingParams) -> str:
    import pytetwild

    h = hashlib.sha256()
    h.update(repr((MESHING_CACHE_VERSION, getattr(pytetwild, "__version__", "?"), params)).encode())
    for mesh in [volume, *bones]:
        h.update(np.ascontiguousarray(mesh.vertices).tobytes())
        h.update(np.ascontiguousarray(mesh.faces).tobytes())
    return h.hexdigest()[:24]


def tetrahedralize_layers(
    skin: SurfaceMesh,
    bones: list[SurfaceMesh],
    params: MeshingParams,
    *,
    flesh: SurfaceMesh | None = None,
    use_cache: bool = True,
    validate: bool = True,
    force: bool = False,
) -> TetMesh:
    """Tetrahedralise the flesh volume (``flesh`` or else ``skin``) with the bones embedded.

    Tets are positively oriented, unreferenced nodes removed and tets labelled bone when their
    centroid's winding number w.r.t. the bone surfaces exceeds 1/2. :class:`MeshSizeError`
    when the edge length does not suit the body (:func:`check_edge_length`) unless ``force``.
    """
    volume = flesh if flesh is not None else skin
    if not force:  # first: cheap, and a wrong edge length is refused before any work
        check_edge_length(volume, params.edge_length)
    if validate:
        validate_layers(skin, bones, flesh)
    path = cache_dir() / f"{_input_hash(volume, bones, params)}.npz"
    if use_cache and path.exists():
        with np.load(path) as data:
            return TetMesh(data["nodes"], data["tets"], data["tet_is_bone"])
    import pytetwild

    combined = concatenate([volume, *bones])
    scale = ftetwild_scale(combined.bbox_diagonal())
    # fTetWild writes a scratch file (__tracked_surface.stl) into the working directory.
    with tempfile.TemporaryDirectory() as scratch, contextlib.chdir(scratch):
        nodes, tets = pytetwild.tetrahedralize(
            combined.vertices * scale,
            combined.faces.astype(np.int32),
            edge_length_abs=params.edge_length * scale,
            epsilon=params.envelope / combined.bbox_diagonal(),
            optimize=params.optimize,
            vtk_ordering=True,
            quiet=True,
        )
    nodes = np.asarray(nodes, dtype=np.float64) / scale
    tets = np.asarray(tets, dtype=np.int64)
    negative = tet_signed_volumes(nodes, tets) < 0
    tets[negative] = tets[negative][:, [0, 2, 1, 3]]
    used, tets = np.unique(tets, return_inverse=True)
    nodes, tets = nodes[used], tets.reshape(-1, 4)
    if bones:
        centroids = nodes[tets].mean(axis=1)
        tet_is_bone = winding_numbers(concatenate(bones), centroids) > 0.5
    else:
        tet_is_bone = np.zeros(len(tets), dtype=bool)
    mesh = TetMesh(nodes, tets, tet_is_bone)
    if use_cache:
        atomic_savez(path, dict(nodes=nodes, tets=tets, tet_is_bone=tet_is_bone), compressed=False)
    return mesh
