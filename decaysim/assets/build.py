"""Procedural embedded assets: an arm with bones and fingers, a head with a skull, a hydrant prop.

Every surface is the zero set of an analytic signed distance function (SDF) built from capsules,
round cones, ellipsoids and rounded boxes with smooth unions and subtractions
(:mod:`decaysim.geometry.sdf`); the shapes are defined in :mod:`.arm`, :mod:`.head` and
:mod:`.prop`. Meshes come from marching cubes with relaxation and reprojection onto the zero set
(:func:`~decaysim.geometry.sdf.mesh_sdf`). Bones are clipped to the skin eroded by a flesh
margin, so the flesh over bone has a guaranteed minimum thickness, and neighbouring bones are kept
apart by joint gaps. All lengths are in metres.

Everything is deterministic for a given (name, preset, seed, resolution).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from decaysim.assets.arm import arm_parts
from decaysim.assets.head import head_parts
from decaysim.assets.prop import prop_parts
from decaysim.geometry.sdf import Sdf, mesh_sdf, smooth_intersect, smooth_union
from decaysim.geometry.surface import SurfaceMesh
from decaysim.geometry.uv_atlas import build_atlas
from decaysim.io.atomic import atomic_savez, open_npz
from decaysim.io.cache import cache_root

log = logging.getLogger(__name__)

PRESETS = ("test", "preview", "thesis")
ASSET_NAMES = ("arm", "head", "prop")


@dataclass
class LayeredAsset:
    """Skin over bones, ready for tetrahedralisation.

    Attributes:
        name: "arm" | "head" | "prop".
        skin: closed, 2-manifold, outward-facing, UV-mapped skin surface [m].
        bones: closed, manifold, outward-facing bone surfaces, each named; empty for the prop.
        tet_edge_length: target tet edge length for the preset [m] (fTetWild edge_length_abs).
        tet_envelope: fTetWild envelope [m] (absolute; epsilon = envelope / bbox diagonal).
        skin_sdf: (n, 3) -> (n,) signed distance to the analytic skin [m], negative inside.
        bone_sdf: union of all bones, same convention; None for the prop.
        face_chart: (n_skin_faces,) chart (UV island) id of each skin face.
        flesh: optional separate flesh boundary (None for these assets).
    """

    name: str
    skin: SurfaceMesh
    bones: list[SurfaceMesh]
    tet_edge_length: float
    tet_envelope: float
    skin_sdf: Sdf
    bone_sdf: Sdf | None
    face_chart: np.ndarray
    flesh: SurfaceMesh | None = None


@dataclass(frozen=True)
class _Preset:
    skin_edge: float  # [m] target skin edge length
    bone_edge: float  # [m] target bone edge length
    tet_edge: float  # [m]
    tet_envelope: float  # [m]


# skin_edge is the marching-cubes grid spacing; relaxed meshes have mean edges ~7 % shorter
_PRESETS = {
    "arm": {
        "test": _Preset(0.0075, 0.005, 0.020, 0.0006),
        "preview": _Preset(0.0055, 0.004, 0.013, 0.0004),
        "thesis": _Preset(0.0040, 0.003, 0.0054, 0.0003),
    },
    "head": {
        "test": _Preset(0.0075, 0.007, 0.022, 0.0006),
        "preview": _Preset(0.0055, 0.0055, 0.015, 0.0004),
        "thesis": _Preset(0.0045, 0.0045, 0.010, 0.0003),
    },
    "prop": {
        "test": _Preset(0.013, 0.0, 0.025, 0.001),
        "preview": _Preset(0.0095, 0.0, 0.018, 0.0007),
        "thesis": _Preset(0.007, 0.0, 0.012, 0.0005),
    },
}

FLESH_MARGIN = 0.003
"""[m] bones are clipped to the skin eroded by this margin (the meshes keep >= 1.5 mm)."""


BONE_CELLS_ACROSS = 4.0
"""thin bones are meshed with at least this many grid cells across their bounding box."""


def _clip_to_flesh(bone: Sdf, skin: Sdf) -> Sdf:
    """Bone shape limited to the skin interior eroded by FLESH_MARGIN."""
    return smooth_intersect(bone, lambda p: skin(p) + FLESH_MARGIN, 0.002)


_BUILDERS = {"arm": arm_parts, "head": head_parts, "prop": prop_parts}


def _bounds(sdf: Sdf, points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Box [m] of the region sdf < 0 from samples ``points`` of a grid with ``spacing``."""
    inside = points[sdf(points) < spacing]
    if len(inside) == 0:
        raise ValueError("empty shape")
    return inside.min(axis=0) - spacing, inside.max(axis=0) + spacing


def _grid(lo, hi, spacing: float) -> np.ndarray:
    """(n, 3) points of a regular grid covering [lo, hi] [m]."""
    axes = [np.arange(lo[k], hi[k] + spacing, spacing) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


_BOXES = {
    "arm": ([-0.02, -0.10, -0.08], [0.50, 0.14, 0.06]),
    "head": ([-0.12, -0.14, -0.23], [0.12, 0.15, 0.16]),
    "prop": ([-0.16, -0.16, -0.01], [0.16, 0.16, 0.66]),
}


ASSET_CACHE_VERSION = 1
"""Bump when the stored meshes change meaning (the sources below are hashed anyway)."""

_SOURCES = ("arm", "head", "prop", "build")
"""Modules of this package whose source text is part of the cache key, with
:mod:`decaysim.geometry.sdf` and :mod:`decaysim.geometry.uv_atlas`."""


def _cache_path(name: str, seed: int, skin_edge: float, bone_edge: float) -> Path:
    """Cache file of the meshes of one asset build: named by a hash of everything they depend
    on (the arguments, the source text of the modules that make them, numpy and xatlas)."""
    import xatlas

    from decaysim.geometry import sdf, uv_atlas

    h = hashlib.sha256()
    key = (ASSET_CACHE_VERSION, name, int(seed), float(skin_edge), float(bone_edge))
    h.update(repr((key, np.__version__, getattr(xatlas, "__version__", "?"))).encode())
    here = Path(__file__).resolve().parent
    sources = [here / f"{m}.py" for m in _SOURCES] + [Path(sdf.__file__), Path(uv_atlas.__file__)]
    for source in sources:
        h.update(source.read_bytes())
    return cache_root() / "assets" / f"{name}-{h.hexdigest()[:24]}.npz"


def _load_meshes(path: Path, name: str, bone_names: list[str]):
    """(skin, bones, face_chart) stored at ``path``, or None when it is missing or unreadable
    (a truncated file is rebuilt, not trusted)."""
    if not path.exists():
        return None
    try:
        with open_npz(path) as data:
            skin = SurfaceMesh(
                data["skin_vertices"],
                data["skin_faces"],
                data["skin_uvs"],
                data["skin_uv_faces"],
                name=f"{name}_skin",
            )
            bones = [
                SurfaceMesh(data[f"bone{k}_vertices"], data[f"bone{k}_faces"], name=bone)
                for k, bone in enumerate(bone_names)
            ]
            return skin, bones, np.asarray(data["face_chart"])
    except (ValueError, KeyError) as exc:
        log.warning("asset cache %s unreadable (%s): building again", path, exc)
        return None


def _save_meshes(path: Path, skin: SurfaceMesh, bones: list[SurfaceMesh], face_chart) -> None:
    arrays = {
        "skin_vertices": skin.vertices,
        "skin_faces": skin.faces,
        "skin_uvs": skin.uvs,
        "skin_uv_faces": skin.uv_faces,
        "face_chart": face_chart,
    }
    for k, bone in enumerate(bones):
        arrays[f"bone{k}_vertices"], arrays[f"bone{k}_faces"] = bone.vertices, bone.faces
    atomic_savez(path, arrays)


def build_asset(
    name: str,
    preset: str = "test",
    *,
    seed: int = 0,
    resolution: float | None = None,
    use_cache: bool = True,
) -> LayeredAsset:
    """Build a procedural asset.

    The meshes (skin with its UV atlas, bones) are stored in the cache folder
    (``$DECAYSIM_CACHE_DIR/assets``) under a hash of everything they depend on, so a second
    build of the same asset loads them (bitwise the same) instead of meshing the SDFs and
    unwrapping the skin again (about 2-5 s for the test preset, 10-20 s for the others).

    Args:
        name: one of ASSET_NAMES.
        preset: one of PRESETS (mesh and tet sizes).
        seed: variation seed (finger lengths, proportions, surface bumps).
        resolution: optional skin edge length override [m]; bones scale with it.
        use_cache: load and store the meshes in the cache folder.

    Raises:
        ValueError: unknown name or preset, or a non-positive resolution.
    """
    if name not in ASSET_NAMES:
        raise ValueError(f"unknown asset {name!r}; allowed: {', '.join(ASSET_NAMES)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    if resolution is not None and not resolution > 0:
        raise ValueError(f"resolution must be a positive edge length [m], got {resolution!r}")
    cfg = _PRESETS[name][preset]
    skin_edge = cfg.skin_edge if resolution is None else float(resolution)
    bone_edge = cfg.bone_edge * skin_edge / cfg.skin_edge
    skin_sdf, bone_parts, density = _BUILDERS[name](seed)
    clipped = [_clip_to_flesh(part.sdf, skin_sdf) for part in bone_parts]
    path = _cache_path(name, seed, skin_edge, bone_edge)
    meshes = _load_meshes(path, name, [p.name for p in bone_parts]) if use_cache else None
    if meshes is None:
        meshes = _mesh_asset(name, skin_sdf, bone_parts, clipped, density, skin_edge, bone_edge)
        if use_cache:
            _save_meshes(path, *meshes)
    skin, bones, face_chart = meshes
    return LayeredAsset(
        name=name,
        skin=skin,
        bones=bones,
        tet_edge_length=cfg.tet_edge,
        tet_envelope=cfg.tet_envelope,
        skin_sdf=skin_sdf,
        bone_sdf=smooth_union(clipped, 0.0) if bone_parts else None,
        face_chart=face_chart,
    )


def _mesh_asset(name, skin_sdf, bone_parts, clipped, density, skin_edge, bone_edge):
    """(skin with UV atlas, bones, face_chart) meshed from the SDFs (module docstring)."""
    lo, hi = _bounds(skin_sdf, _grid(*_BOXES[name], 0.01), 0.01)
    skin = mesh_sdf(skin_sdf, lo, hi, skin_edge, name=f"{name}_skin")
    scale = None if density is None else density(skin.vertices[skin.faces].mean(axis=1))
    skin.uvs, skin.uv_faces, face_chart = build_atlas(
        skin.vertices, skin.faces, density_scale=scale
    )
    bones = []
    pad = 0.004
    flesh_points = _grid(lo, hi, pad)
    flesh_points = flesh_points[skin_sdf(flesh_points) < 0]
    for part, sdf in zip(bone_parts, clipped, strict=True):
        blo, bhi = _bounds(part.sdf, flesh_points, pad)
        spacing = min(bone_edge, ((bhi - blo).min() - 2 * pad) / BONE_CELLS_ACROSS)
        bones.append(mesh_sdf(sdf, blo, bhi, spacing, name=part.name))
    return skin, bones, face_chart
