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
from .surface import SurfaceMesh, vertex_normals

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
    params["vertex_normals"] = _render_normals(surface.faces, layout.to_sim, sim_positions)
    params.update()
    return mesh


def _render_normals(faces: np.ndarray, to_sim: np.ndarray, positions: np.ndarray):
    """Flat Mitsuba array of welded, deterministic vertex normals for the render vertices."""
    mi = mitsuba()
    return mi.Float(vertex_normals(positions, faces)[to_sim].astype(np.float32).ravel())


def framing_camera(bbox_min, bbox_max, resolution=(640, 480), spp=64,
                   direction=(0.35, -1.0, 0.45), fov=30.0, margin=1.08) -> dict:
    """A perspective sensor looking at the box centre from ``direction`` (z up), placed so that
    the box's projection fills the frame (``margin`` > 1 leaves a border); ``fov`` [deg] is
    horizontal. The box pixel filter puts each sample into exactly one pixel, so a render is
    bitwise reproducible for a given seed (a wider filter splats with parallel atomics)."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    back = np.asarray(direction, float) / np.linalg.norm(direction)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    corners = np.array([[x, y, z] for x in (bbox_min[0], bbox_max[0]) for y in (bbox_min[1], bbox_max[1])
                        for z in (bbox_min[2], bbox_max[2])]) - centre
    aspect = resolution[0] / resolution[1]
    tan_x = np.tan(np.radians(fov) / 2)
    half_width, half_height = np.abs(corners @ right).max(), np.abs(corners @ up).max()
    depth = np.abs(corners @ back).max()
    distance = margin * max(half_width / tan_x, half_height * aspect / tan_x) + depth
    mi = mitsuba()
    return {
        "type": "perspective", "fov": fov, "fov_axis": "x",
        "to_world": mi.ScalarTransform4f().look_at(
            origin=(centre + distance * back).tolist(), target=centre.tolist(), up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": int(resolution[0]), "height": int(resolution[1]),
                 "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


LIGHT_PRESETS = ("studio", "overcast")


def overcast_sky(resolution: int = 64) -> dict:
    """An environment map of the CIE standard overcast sky, ``L(theta) = L_z (1 + 2 cos theta)/3``
    (Moon & Spencer 1942) over a dark ground, z up; total scale as a bright overcast day."""
    mi = mitsuba()
    height, width = resolution, 2 * resolution
    theta = (np.arange(height) + 0.5) / height * np.pi          # 0 at the zenith
    cos = np.cos(theta)
    radiance = np.where(cos > 0, (1 + 2 * cos) / 3, 0.05)[:, None] * np.ones((1, width))
    image = np.repeat(radiance[..., None], 3, axis=2).astype(np.float32)
    # Mitsuba's envmap has +y up: turn it so the zenith is +z.
    return {"type": "envmap", "bitmap": mi.Bitmap(image), "scale": 1.0,
            "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], 90)}


def scene_lights(preset: str, bbox_min, bbox_max) -> dict:
    """Emitters of a light preset (``studio`` or ``overcast``) for a scene of that size."""
    if preset == "studio":
        return studio_lights(bbox_min, bbox_max)
    if preset == "overcast":
        return {"sky": overcast_sky()}
    raise ValueError(f"light preset {preset!r}; allowed: {', '.join(LIGHT_PRESETS)}")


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

    return {"key": area((0.8, -1.2, 1.6), 14.0), "fill": area((-1.6, -1.0, 0.3), 4.0),
            "rim": area((-0.5, 1.5, 1.0), 6.0),
            "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [0.05] * 3}}}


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


AOV_CHANNELS = ("albedo.R", "albedo.G", "albedo.B", "normal.X", "normal.Y", "normal.Z", "depth.Z")


class FrameRenderer:
    """Renders the stored steps of a run with one loaded scene (DESIGN 2: no reload per frame).

    The skin uses the spectral ``skin`` BSDF. In RGB variants its albedo is one linear-sRGB
    bitmap; in spectral variants it is a fixed spectral basis
    (:meth:`~decaysim.skin_appearance.SkinAppearance.state_space_basis`) with one coefficient
    bitmap per basis spectrum, evaluated at the path's wavelengths. Per frame only the skin
    positions and those bitmaps are pushed through ``mi.traverse``. Images carry AOVs (albedo,
    shading normal, depth) next to the beauty pass.

    Args:
        body: the run's :class:`LayeredBody`.
        appearance: a :class:`~decaysim.skin_appearance.SkinAppearance` (field textures ->
            albedo).
        texture_resolution: albedo texture size [texels].
        resolution: (width, height) [pixels]; spp: samples per pixel; lights: a light preset;
        view: direction from the body to the camera (world frame, z up).
    """

    def __init__(self, body: LayeredBody, appearance, texture_resolution: int, resolution=(800, 600),
                 spp: int = 64, lights: str = "studio", view=(0.35, -1.0, 0.45)):
        mi = mitsuba()
        self.body, self.appearance = body, appearance
        self.spectral = bool(mi.is_spectral)
        R = texture_resolution
        if self.spectral:
            from .mitsuba_plugins.skin_bsdf import basis_albedo

            self.basis = appearance.state_space_basis()
            blank = {"wavelengths": appearance.wavelengths, "mean": self.basis["mean"],
                     "basis": self.basis["basis"], "coefficients": np.zeros((R, R, len(self.basis["basis"])))}
            bsdf = {"type": "skin", **basis_albedo(blank)}
        else:
            blank = np.full((R, R, 3), 0.5, dtype=np.float32)
            bsdf = {"type": "skin", "albedo": {"type": "bitmap", "bitmap": mi.Bitmap(blank), "raw": True}}
        lo, hi = body.skin.vertices.min(0), body.skin.vertices.max(0)
        self.scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "aov", "aovs": "albedo:albedo,normal:sh_normal,depth:depth",
                           "integrator": {"type": "path", "max_depth": 8}},
            "sensor": framing_camera(lo, hi, resolution, spp, direction=view),
            **scene_lights(lights, lo, hi), "skin": surface_mesh(body.skin, bsdf)})
        self.params = mi.traverse(self.scene)

    def _set_albedo(self, textures: dict) -> None:
        mi = mitsuba()
        if self.spectral:
            coefficients = self.appearance.spectral_albedo(textures, self.basis)["coefficients"]
            for k in range(coefficients.shape[-1]):
                image = np.ascontiguousarray(coefficients[..., k:k + 1], dtype=np.float32)
                self.params[f"skin.bsdf.coefficient_{k}.data"] = mi.TensorXf(image)
        else:
            albedo = np.clip(self.appearance.albedo(textures), 0.0, 1.0).astype(np.float32)
            self.params["skin.bsdf.albedo.data"] = mi.TensorXf(albedo)

    def render(self, textures: dict, skin_positions: np.ndarray | None = None, seed: int = 0):
        """(H, W, 3 + 7) image: linear sRGB beauty then :data:`AOV_CHANNELS`."""
        mi = mitsuba()
        self._set_albedo(textures)
        if skin_positions is not None:
            positions = np.asarray(skin_positions)
            if positions.shape != self.body.skin.vertices.shape or not np.isfinite(positions).all():
                raise ValueError(f"skin positions must be finite with shape {self.body.skin.vertices.shape}")
            layout = self.body.render_layout
            self.params["skin.vertex_positions"] = mi.Float(positions[layout.to_sim].astype(np.float32).ravel())
            self.params["skin.vertex_normals"] = _render_normals(self.body.skin.faces, layout.to_sim, positions)
        self.params.update()
        return np.asarray(mi.render(self.scene, seed=seed))


def write_frame(image: np.ndarray, stem: str | os.PathLike) -> list[Path]:
    """Write a :meth:`FrameRenderer.render` image as a multi-layer EXR (beauty + AOVs) and a PNG."""
    mi = mitsuba()
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    exr = stem.with_suffix(".exr")
    bitmap = mi.Bitmap(np.ascontiguousarray(image, dtype=np.float32),
                       channel_names=["R", "G", "B", *AOV_CHANNELS])
    bitmap.write(str(exr))
    png = write_image(np.ascontiguousarray(image[..., :3]), stem.with_suffix(".png"))
    return [exr, png]
