"""Body -> Mitsuba scene: skin mesh with UVs, camera framing, light presets, image output.

The skin goes to Mitsuba as render vertices (split at UV seams, ``LayeredBody.render_layout``);
per-frame changes are pushed through ``mi.traverse`` rather than reloading the scene
(DESIGN section 2). Texture coordinates are passed as ``(u, 1 - v)`` so that image row 0 is the
top of the texture, matching :class:`decaysim.body.TextureOperator` and OBJ files.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .backend import mitsuba
from .body import LayeredBody
from .surface import SurfaceMesh

# A neutral, light skin tone as linear sRGB reflectance; the spectral skin BSDF replaces it.
DEFAULT_SKIN_RGB = (0.62, 0.42, 0.33)


def surface_mesh(surface: SurfaceMesh, bsdf: dict | None = None, positions: np.ndarray | None = None,
                 name: str = "skin"):
    """A ``mi.Mesh`` of a surface's render vertices at ``positions`` (default: rest) [m].

    ``positions`` are per simulation vertex; ``bsdf`` is a Mitsuba BSDF dict (default: a
    principled skin tone).
    """
    mi = mitsuba()
    bsdf = bsdf or {"type": "principled", "roughness": 0.45, "specular": 0.35,
                    "base_color": {"type": "rgb", "value": list(DEFAULT_SKIN_RGB)}}
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    layout = surface.render_layout()
    sim_positions = surface.vertices if positions is None else np.asarray(positions)
    if sim_positions.shape != surface.vertices.shape or not np.isfinite(sim_positions).all():
        raise ValueError(f"{surface.name}: positions must be finite with shape "
                         f"{surface.vertices.shape}, got {sim_positions.shape}")
    mesh = mi.Mesh(name, len(layout.to_sim), len(layout.faces), props=props,
                   has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(sim_positions[layout.to_sim].astype(np.float32).ravel())
    params["faces"] = mi.UInt32(layout.faces.astype(np.uint32).ravel())
    texcoords = np.stack([layout.uv[:, 0], 1.0 - layout.uv[:, 1]], axis=1)
    params["vertex_texcoords"] = mi.Float(texcoords.astype(np.float32).ravel())
    params.update()
    mesh.recompute_vertex_normals()
    return mesh


def framing_camera(bbox_min, bbox_max, resolution=(640, 480), spp=64,
                   direction=(0.35, -1.0, 0.55), fov=35.0) -> dict:
    """A perspective sensor looking at the box centre from ``direction``, the box filling the view."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    radius = 0.5 * np.linalg.norm(bbox_max - bbox_min)
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    distance = radius / np.sin(np.radians(fov) / 2) * 1.05
    mi = mitsuba()
    return {
        "type": "perspective", "fov": fov,
        "to_world": mi.ScalarTransform4f().look_at(
            origin=(centre + distance * direction).tolist(), target=centre.tolist(), up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": int(resolution[0]), "height": int(resolution[1]),
                 "rfilter": {"type": "gaussian"}, "pixel_format": "rgb"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def studio_lights(bbox_min, bbox_max) -> dict:
    """Key, fill and ambient light scaled to the scene size."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    size = float(np.linalg.norm(bbox_max - bbox_min))
    mi = mitsuba()

    def area(offset, power):
        position = centre + size * np.asarray(offset)
        return {"type": "rectangle",
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=position.tolist(), target=centre.tolist(), up=[0, 0, 1]
                ).scale([0.4 * size] * 3),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [power] * 3}}}

    return {"key": area((1.2, -1.5, 2.0), 6.0), "fill": area((-2.0, -0.8, 0.6), 1.5),
            "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [0.08] * 3}}}


def body_scene(body: LayeredBody, resolution=(640, 480), spp=64, bsdf: dict | None = None):
    """A loaded Mitsuba scene with the body's skin (shape id ``skin``) under studio lights."""
    mi = mitsuba()
    lo, hi = body.skin.vertices.min(0), body.skin.vertices.max(0)
    return mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 6},
                         "sensor": framing_camera(lo, hi, resolution, spp),
                         **studio_lights(lo, hi), "skin": surface_mesh(body.skin, bsdf)})


def write_image(image, path: str | os.PathLike) -> Path:
    """Write a rendered image as EXR (linear, float) or PNG (sRGB, 8 bit), synchronously."""
    mi = mitsuba()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bitmap = mi.Bitmap(image)
    if path.suffix.lower() == ".exr":
        bitmap.write(str(path))
    else:
        bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True).write(str(path))
    return path
