"""Named body regions ("dependent forearm") on the skin and on a render: a label pass.

A region name is ``[side] [part]``, e.g. ``"dependent forearm"``, ``"forearm"``,
``"dependent"`` or ``"upper hand"``:

* the *part* comes from the built-in asset's bones (:mod:`decaysim.assets.arm`,
  :mod:`decaysim.assets.head`): each skin face belongs to the part of its nearest bone, measured
  by the bones' analytic signed distances at the face centroid in the rest frame (:data:`PARTS`;
  the arm: ulna and radius -> ``forearm``, carpals and metacarpals -> ``hand``, phalanges ->
  ``fingers``). ``body`` (or no part) is the whole skin. Bodies from user meshes have no named
  parts.
* the *side* comes from gravity in the body's rest frame (``g``, the run's gravity at its
  start): ``dependent`` faces are those whose outward normal lies within 60 degrees of ``g``
  (``n . g/|g| >= DEPENDENT_COS``), where livor pools (Madea 2016, "Estimation of the time since
  death", ch. 2: the lividity of the dependent body parts), ``upper`` those within 60 degrees of
  ``-g``. The flanks in between belong to neither side.

:func:`region_mask` resolves a face region on a render: it renders the skin once more with the
same sensor as :class:`~decaysim.render.scene.FrameRenderer` (same framing or
:class:`~decaysim.render.camera.Camera`, resolution and skin positions), a ``diffuse`` BSDF whose
reflectance is a per-face mesh attribute (1 in the region, 0 elsewhere), through Mitsuba's
``aov`` integrator (``albedo``, no light transport: a fraction of a second). With a box pixel
filter the albedo of a pixel is the fraction of its samples that hit the region, so the mask
keeps the pixels all of whose :data:`LABEL_SPP` samples hit it: silhouette and region-border
pixels, which mix other colours in the beauty pass, are left out.
"""

from __future__ import annotations

import numpy as np

from decaysim.core.body import LayeredBody
from decaysim.geometry.surface import vertex_normals

PARTS = {
    "arm": {
        "forearm": ("ulna", "radius"),
        "hand": ("carpals", "metacarpal_"),
        "fingers": ("phalanx_",),
    },
    "head": {"head": ("cranium",), "jaw": ("mandible",)},
    "prop": {},
}
"""Asset -> part name -> bone-name prefixes (the bones of :func:`~decaysim.assets.build.
build_asset`)."""
SIDES = ("dependent", "upper")
WHOLE = "body"
DEPENDENT_COS = 0.5  # cos 60 deg: normals within 60 degrees of gravity are dependent [1]
LABEL_SPP = 16  # samples per pixel of the label pass [1]


def region_names(asset: str | None) -> list[str]:
    """The region names a body of ``asset`` (None: user meshes) can resolve."""
    parts = [WHOLE, *PARTS.get(asset or "", {})]
    return [*parts, *SIDES, *(f"{side} {part}" for side in SIDES for part in parts)]


def face_parts(body: LayeredBody, asset: str, *, seed: int = 0) -> tuple[list[str], np.ndarray]:
    """Part names and the (n_faces,) index into them of each skin face: the part of the
    nearest bone of ``asset`` built with ``seed`` (module docstring)."""
    from decaysim.assets.arm import arm_parts
    from decaysim.assets.head import head_parts

    builders = {"arm": arm_parts, "head": head_parts}
    if asset not in builders:
        raise ValueError(f"asset {asset!r} has no named parts (allowed: {sorted(builders)})")
    _, bones, _ = builders[asset](seed)
    names = list(PARTS[asset])
    bone_part = []
    for bone in bones:
        matches = [
            k for k, n in enumerate(names) if any(bone.name.startswith(p) for p in PARTS[asset][n])
        ]
        if len(matches) != 1:
            raise ValueError(f"{asset}: bone {bone.name!r} belongs to no part of {PARTS[asset]}")
        bone_part.append(matches[0])
    centroids = body.skin.vertices[body.skin.faces].mean(axis=1)
    distance = np.stack([bone.sdf(centroids) for bone in bones])  # (bones, faces) [m]
    return names, np.asarray(bone_part)[np.argmin(distance, axis=0)]


def face_region(
    body: LayeredBody, name: str, *, asset: str | None, seed: int = 0, gravity=None
) -> np.ndarray:
    """(n_faces,) bool: the skin faces of the named region (module docstring).

    ``asset``: the built-in asset the body was built from (None for user meshes), ``seed`` its
    variation seed; ``gravity`` (3,) [m/s^2] in the rest frame, needed for a side. Raises
    ``ValueError`` naming the region and the allowed names.
    """
    words = str(name).lower().split()
    allowed = region_names(asset)
    side = words[0] if words and words[0] in SIDES else None
    part = " ".join(words[1:] if side else words) or WHOLE
    if " ".join(words) not in allowed:
        raise ValueError(f"body region {name!r}: allowed: {', '.join(map(repr, allowed))}")
    faces = body.skin.faces
    selected = np.ones(len(faces), bool)
    if part != WHOLE:
        names, index = face_parts(body, asset, seed=seed)
        selected &= index == names.index(part)
    if side is not None:
        g = np.zeros(3) if gravity is None else np.asarray(gravity, float)
        if g.shape != (3,) or not np.linalg.norm(g) > 0:
            raise ValueError(f"body region {name!r}: the {side} side needs a non-zero gravity")
        normals = vertex_normals(body.skin.vertices, faces)[faces].sum(axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-300)
        cos = normals @ (g / np.linalg.norm(g))
        selected &= cos >= DEPENDENT_COS if side == "dependent" else cos <= -DEPENDENT_COS
    return selected


def region_mask(
    body: LayeredBody,
    faces: np.ndarray,
    *,
    resolution,
    view=(0.35, -1.0, 0.45),
    camera=None,
    gravity=None,
    positions=None,
) -> np.ndarray:
    """(H, W) bool: the pixels of a render that show only the skin ``faces`` (n_faces,) bool.

    The sensor is :class:`~decaysim.render.scene.FrameRenderer`'s for the same arguments:
    ``resolution`` (width, height) [pixels], ``view`` (direction from the body to the camera,
    used without ``camera``), ``camera`` (a :class:`~decaysim.render.camera.Camera`), ``gravity``
    [m/s^2] (rest frame, for its ``dependent`` view) and ``positions`` (n_skin, 3) [m] of the
    rendered frame (default: rest). Rendered in the RGB variant of the active backend.
    """
    from decaysim.core.backend import mitsuba
    from decaysim.render.camera import check_outside, framing_camera
    from decaysim.render.scene import load_scene, surface_mesh

    faces = np.asarray(faces, bool)
    if faces.shape != (len(body.skin.faces),):
        raise ValueError(f"faces must be ({len(body.skin.faces)},) bool, got {faces.shape}")
    previous = mitsuba().variant()
    mi = mitsuba(previous.replace("spectral", "rgb"))
    try:
        lo, hi = body.skin.vertices.min(0), body.skin.vertices.max(0)
        if camera is None:
            sensor = framing_camera(lo, hi, resolution=resolution, spp=LABEL_SPP, direction=view)
        else:
            origin, _ = camera.origin_target(lo, hi, resolution=resolution, gravity=gravity)
            check_outside(origin, body.skin)
            sensor = camera.sensor(lo, hi, resolution=resolution, spp=LABEL_SPP, gravity=gravity)
        reflectance = {"type": "mesh_attribute", "name": "face_region"}
        mesh = surface_mesh(
            body.skin, bsdf={"type": "diffuse", "reflectance": reflectance}, positions=positions
        )
        values = np.repeat(faces.astype(np.float32)[:, None], 3, axis=1)
        mesh.add_attribute("face_region", 3, mi.Float(values.ravel()))
        scene = load_scene(
            {
                "type": "scene",
                "integrator": {"type": "aov", "aovs": "region:albedo"},
                "sensor": sensor,
                "skin": mesh,
            }
        )
        image = np.asarray(mi.render(scene, seed=0))
    finally:
        mitsuba(previous)
    return image[..., 0] >= 1.0 - 1e-4


def uv_region(body: LayeredBody, faces: np.ndarray, resolution: int) -> np.ndarray:
    """(R, R) bool: the texels of an R x R field texture whose centre lies in one of the skin
    ``faces`` (n_faces,) bool (the texture layout of
    :meth:`~decaysim.core.body.LayeredBody.texture_operator`; seam padding left out)."""
    texel_face = body.texture_operator(resolution).texel_face
    return (texel_face >= 0) & np.asarray(faces, bool)[np.maximum(texel_face, 0)]
