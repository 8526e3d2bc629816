"""Exports of a run folder for other tools: glTF 2.0 (``.glb``), USD and Mitsuba scene XML.

The exports read a run folder (:class:`decaysim.io.run_folder.RunFolder`, finished or
partial): its body, manifest and, per output step, the skin PLY (positions [m] + per-vertex
float fields) and the UV textures (EXR).

Conventions shared by all formats:

* Positions are in the body (rest) frame in metres, +z up, exactly as in the step PLYs and the
  renders (``body_orientation`` is not applied).
* Time: a step at simulated time ``t`` [s] plays at ``t / 86400 * seconds_per_day`` [s].
* Base-colour texture (:func:`base_colour_png`): the caller's linear sRGB albedo array or PNG,
  else a false-colour bake of one EXR field of the last exported step (the colours come from
  :mod:`decaysim.optics.appearance.base_colour`). Texture image row 0 is ``v = 1`` (the top), as
  in :class:`decaysim.body.TextureOperator`.

Per format:

* glTF 2.0 (Khronos glTF 2.0 specification, sections 3.6-3.11, 4.4 GLB): the skin as render
  vertices (split at UV seams); ``TEXCOORD_0 = (u, 1 - v)`` since glTF puts the UV origin at the
  top-left of the image (spec 3.7.2.1); the base colour texture is sRGB encoded (spec 3.9.2).
  glTF is +y up (spec 3.4), so the node carries a -90 degree rotation about x and the vertex
  data stay in the body frame. One morph target per exported step (spec 3.7.2.2, POSITION and
  NORMAL deltas relative to the rest skin), names in ``mesh.extras.targetNames`` (the
  convention of the Khronos exporters), and an animation of the node's ``weights`` with LINEAR
  keyframes at the steps' times, so that between two keyframes the surface blends linearly
  between the two stored stages.
* USD (OpenUSD ``UsdGeom.Mesh``, ``UsdShade`` with ``UsdPreviewSurface``): the welded skin with
  time-sampled ``points``/``normals``/``extent``, ``primvars:st`` faceVarying and indexed from the
  OBJ-style UV layout (USD's ``st`` has ``v`` up, like OBJ, so no flip), one time-sampled
  vertex primvar per PLY field (a value block at steps that lack the field), ``upAxis = Z``,
  ``metersPerUnit = 1``, ``subdivisionScheme = none``.
* Mitsuba 3 scene XML: one step's render vertices as PLY (``u, 1 - v`` like
  :func:`decaysim.render.surface_mesh`, normals of the welded mesh so seams shade smoothly), a
  ``principled`` (or the project's ``skin``) BSDF, the framing camera and studio lights of
  :mod:`decaysim.render`.
"""

from __future__ import annotations

import io
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from decaysim.core.units import DAY
from decaysim.geometry.surface import vertex_normals
from decaysim.io.atomic import atomic_file
from decaysim.io.run_folder import RunFolder, Stage, step_name
from decaysim.optics.appearance.base_colour import (
    FALSE_COLOUR_MAP,
    albedo_colour,
    default_field,
    false_colour,
)
from decaysim.render.scene import DEFAULT_SKIN_RGB

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Surface look without the spectral skin model (shared with Mitsuba's principled BSDF).
SKIN_ROUGHNESS = 0.45
SKIN_SPECULAR = 0.35


# ------------------------------------------------------------------------------ playback
def playback_time(time_s, seconds_per_day: float) -> np.ndarray:
    """Playback time [s] of simulated times ``time_s`` [s] at ``seconds_per_day`` [s/day]."""
    if not seconds_per_day > 0:
        raise ValueError(
            f"seconds_per_day = {seconds_per_day}: must be > 0 [s of playback per day]"
        )
    return np.asarray(time_s, dtype=np.float64) / DAY * seconds_per_day


# ------------------------------------------------------------------------------ textures
@dataclass(frozen=True)
class BaseColour:
    """An sRGB PNG base-colour texture and how it was made (``source``, JSON-ready)."""

    png: bytes
    source: dict


def _png_bytes(srgb: np.ndarray) -> bytes:
    """8-bit PNG of sRGB-encoded colours [1] in [0, 1], shape (R, C, 3)."""
    from matplotlib import image

    buffer = io.BytesIO()
    image.imsave(buffer, np.round(srgb * 255).astype(np.uint8), format="png")
    return buffer.getvalue()


def base_colour_png(
    run: RunFolder,
    stage: Stage,
    *,
    field: str | None = None,
    albedo=None,
    field_range: tuple[float, float] | None = None,
) -> BaseColour | None:
    """The base-colour texture of ``stage`` as sRGB PNG, or None when there is nothing to bake.

    ``albedo``: an (R, C, 3) linear sRGB reflectance array in [0, 1] (sRGB-encoded by
    :func:`decaysim.optics.appearance.base_colour.albedo_colour`) or the path of a PNG (used as
    is). Otherwise the texture ``field`` of the step's EXR (default: the first of
    :data:`~decaysim.optics.appearance.base_colour.DEFAULT_FIELDS` present; None if none is) in
    false colour (:func:`~decaysim.optics.appearance.base_colour.false_colour`), linear from
    ``field_range`` [field units] (default: the texture's minimum and maximum). Raises
    ValueError when a texture is asked for and the run has no UVs, the step no EXR or the EXR
    not the field.
    """
    explicit = albedo is not None or field is not None
    if not run.body.skin.has_uv:
        if explicit:
            raise ValueError(f"{run.path}: the body's skin has no UVs, cannot export a texture")
        return None
    if isinstance(albedo, (str, os.PathLike)):
        png = Path(albedo).read_bytes()
        if not png.startswith(PNG_SIGNATURE):
            raise ValueError(f"{albedo}: not a PNG file")
        return BaseColour(png, {"albedo": str(albedo)})
    if albedo is not None:
        return BaseColour(
            _png_bytes(albedo_colour(albedo)), {"albedo": "linear sRGB array, sRGB encoded"}
        )
    textures = stage.textures()
    if field is None:
        field = default_field(textures)
        if field is None:
            return None
    if field not in textures:
        raise ValueError(
            f"{run.path}: step {stage.step} has no texture field {field!r}; it has: "
            + (", ".join(sorted(textures)) or "no textures")
        )
    colours, (lo, hi) = false_colour(textures[field], field_range)
    return BaseColour(
        _png_bytes(colours),
        {"field": field, "step": stage.step, "range": [lo, hi], "colour_map": FALSE_COLOUR_MAP},
    )


# ------------------------------------------------------------------------------ glTF 2.0
FLOAT, UNSIGNED_INT = 5126, 5125  # accessor componentType (spec 5.1.3)
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963  # bufferView target (spec 5.11.4)
LINEAR, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071
ACCESSOR_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3"}
# Node rotation (x, y, z, w) taking the body frame (+z up) to glTF's +y up: -90 deg about x.
Z_UP_TO_Y_UP = [-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]


class _GlbBuffer:
    """The binary chunk of a GLB with its bufferViews and accessors (spec 3.6, 4.4)."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        self.blob.extend(b"\0" * (-len(self.blob) % 4))  # 4-byte aligned views
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.blob.extend(data)
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, target: int | None, bounds: bool = False) -> int:
        """Accessor of a float32 (n[, k]) or uint32 (n,) array; ``bounds`` adds min/max."""
        array = np.ascontiguousarray(array)
        width = 1 if array.ndim == 1 else array.shape[1]
        accessor = {
            "bufferView": self.view(array.tobytes(), target),
            "count": len(array),
            "componentType": FLOAT if array.dtype == np.float32 else UNSIGNED_INT,
            "type": ACCESSOR_TYPE[width],
        }
        if bounds:
            accessor["min"] = np.atleast_1d(array.min(axis=0)).tolist()
            accessor["max"] = np.atleast_1d(array.max(axis=0)).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def write(self, path: Path, document: dict) -> None:
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        document["buffers"] = [{"byteLength": len(self.blob)}]
        document["bufferViews"], document["accessors"] = self.views, self.accessors
        text = json.dumps(document, separators=(",", ":")).encode("utf-8")
        text += b" " * (-len(text) % 4)
        chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
        chunks += struct.pack("<II", len(self.blob), 0x004E4942) + bytes(self.blob)
        with atomic_file(path) as fh:
            fh.write(struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks)


def _output_path(path, suffixes: tuple[str, ...], what: str) -> Path:
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"{path}: a {what} file name must end in {' or '.join(suffixes)}")
    return path


def export_gltf(
    run_dir,
    out_path,
    *,
    steps=None,
    field: str | None = None,
    albedo=None,
    seconds_per_day: float = 1.0,
    field_range: tuple[float, float] | None = None,
) -> Path:
    """Write the run's skin as binary glTF 2.0 (``.glb``) with one morph target per step.

    Args:
        run_dir: the run folder. out_path: the ``.glb`` file.
        steps: output steps to export (default: all stored ones); one morph target each, named
            ``step_NNNNNN``, with POSITION/NORMAL deltas [m] / [1] from the rest skin.
        field, albedo, field_range: the base-colour texture of the last step, see
            :func:`base_colour_png` (without one, the material is a constant skin tone).
        seconds_per_day: playback speed of the weights animation [s per simulated day].

    The mesh's default weights select the last step, so static viewers show the final stage.
    Returns ``out_path``.
    """
    out_path = _output_path(out_path, (".glb",), "binary glTF")
    run = RunFolder.open(run_dir)
    stages = [run.stage(o) for o in run.select(frames=steps)]
    chosen = [s.step for s in stages]
    times = playback_time([s.time_s for s in stages], seconds_per_day)
    body, layout = run.body, run.body.render_layout
    texture = base_colour_png(run, stages[-1], field=field, albedo=albedo, field_range=field_range)

    rest = body.skin.vertices
    rest_normals = vertex_normals(rest, body.skin.faces)
    buffer = _GlbBuffer()
    attributes = {
        "POSITION": buffer.accessor(
            rest[layout.to_sim].astype(np.float32), ARRAY_BUFFER, bounds=True
        ),
        "NORMAL": buffer.accessor(rest_normals[layout.to_sim].astype(np.float32), ARRAY_BUFFER),
    }
    if body.skin.has_uv:
        uv = np.stack([layout.uv[:, 0], 1.0 - layout.uv[:, 1]], axis=1)
        attributes["TEXCOORD_0"] = buffer.accessor(uv.astype(np.float32), ARRAY_BUFFER)
    targets = []
    for stage in stages:
        delta = (stage.positions.astype(np.float64) - rest)[layout.to_sim]
        normal_delta = (vertex_normals(stage.positions, body.skin.faces) - rest_normals)[
            layout.to_sim
        ]
        targets.append(
            {
                "POSITION": buffer.accessor(delta.astype(np.float32), ARRAY_BUFFER, bounds=True),
                "NORMAL": buffer.accessor(normal_delta.astype(np.float32), ARRAY_BUFFER),
            }
        )
    indices = buffer.accessor(layout.faces.ravel().astype(np.uint32), ELEMENT_ARRAY_BUFFER)
    names = [step_name(s.step) for s in stages]
    weights = np.eye(len(stages), dtype=np.float32)  # keyframe k: target k alone
    key_input = buffer.accessor(times.astype(np.float32), None, bounds=True)
    key_output = buffer.accessor(weights.ravel(), None)

    material = {
        "name": "skin",
        "pbrMetallicRoughness": {
            "baseColorFactor": [*DEFAULT_SKIN_RGB, 1.0],
            "metallicFactor": 0.0,
            "roughnessFactor": SKIN_ROUGHNESS,
        },
    }
    document = {"asset": {"version": "2.0", "generator": "decaysim export"}}
    if texture is not None:
        material["pbrMetallicRoughness"].update(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture={"index": 0, "texCoord": 0}
        )
        material["extras"] = {"baseColorTexture": texture.source}
        document.update(
            images=[
                {
                    "bufferView": buffer.view(texture.png),
                    "mimeType": "image/png",
                    "name": f"{names[-1]}_basecolor",
                }
            ],
            samplers=[
                {
                    "magFilter": LINEAR,
                    "minFilter": LINEAR_MIPMAP_LINEAR,
                    "wrapS": CLAMP_TO_EDGE,
                    "wrapT": CLAMP_TO_EDGE,
                }
            ],
            textures=[{"source": 0, "sampler": 0}],
        )
    document.update(
        scene=0,
        scenes=[{"name": run.manifest.get("name", "run"), "nodes": [0]}],
        nodes=[{"name": "skin", "mesh": 0, "rotation": Z_UP_TO_Y_UP}],
        meshes=[
            {
                "name": "skin",
                "weights": weights[-1].tolist(),
                "extras": {"targetNames": names},
                "primitives": [
                    {
                        "attributes": attributes,
                        "indices": indices,
                        "material": 0,
                        "mode": 4,
                        "targets": targets,
                    }
                ],
            }
        ],
        materials=[material],
        animations=[
            {
                "name": "decay",
                "samplers": [{"input": key_input, "output": key_output, "interpolation": "LINEAR"}],
                "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            }
        ],
        extras={
            "decaysim": {
                "run": run.manifest.get("name"),
                "steps": chosen,
                "time_s": [s.time_s for s in stages],
                "phase": [s.phase for s in stages],
                "seconds_per_day": seconds_per_day,
                "frame": "body frame, z up, metres; node rotated to glTF y up",
            }
        },
    )
    buffer.write(out_path, document)
    return out_path


# ------------------------------------------------------------------------------ USD
def export_usd(
    run_dir,
    out_path,
    *,
    steps=None,
    time_codes_per_second: float = 24.0,
    seconds_per_day: float = 1.0,
    field: str | None = None,
    albedo=None,
    field_range: tuple[float, float] | None = None,
) -> Path:
    """Write the run's skin as a USD layer (``.usda`` text, ``.usdc``/``.usd`` crate).

    ``/Body/Skin`` is a ``UsdGeom.Mesh`` whose ``points``, ``normals`` and ``extent`` are
    time-sampled at each exported step's time code ``playback_time * time_codes_per_second``,
    with one time-sampled vertex primvar per PLY field (``Sdf.ValueBlock`` at steps without it)
    and faceVarying ``primvars:st``. The material ``/Body/Looks/Skin`` is a UsdPreviewSurface;
    its ``diffuseColor`` reads the base-colour texture of the last step (:func:`base_colour_png`,
    written as ``<out stem>_basecolor.png`` beside the layer) when there is one. The layer's
    ``customLayerData`` lists the steps and their simulated times [s]. Returns ``out_path``.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

    out_path = _output_path(out_path, (".usda", ".usdc", ".usd"), "USD")
    if not time_codes_per_second > 0:
        raise ValueError(f"time_codes_per_second = {time_codes_per_second}: must be > 0")
    run = RunFolder.open(run_dir)
    stages = [run.stage(o) for o in run.select(frames=steps)]
    chosen = [s.step for s in stages]
    codes = playback_time([s.time_s for s in stages], seconds_per_day) * time_codes_per_second
    skin = run.body.skin
    texture = base_colour_png(run, stages[-1], field=field, albedo=albedo, field_range=field_range)

    out_path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(out_path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(time_codes_per_second)
    stage.SetFramesPerSecond(time_codes_per_second)
    stage.SetStartTimeCode(float(codes[0]))
    stage.SetEndTimeCode(float(codes[-1]))
    stage.GetRootLayer().customLayerData = {
        "decaysim:run": run.manifest.get("name", ""),
        "decaysim:steps": Vt.IntArray(chosen),
        "decaysim:time_s": Vt.DoubleArray([s.time_s for s in stages]),
        "decaysim:seconds_per_day": float(seconds_per_day),
    }
    root = UsdGeom.Xform.Define(stage, "/Body")
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/Body/Skin")
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(skin.faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(skin.faces.ravel().astype(np.int32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    points, normals, extent = (
        mesh.CreatePointsAttr(),
        mesh.CreateNormalsAttr(),
        mesh.CreateExtentAttr(),
    )
    primvars = UsdGeom.PrimvarsAPI(mesh)
    if skin.has_uv:
        st = primvars.CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
        )
        st.Set(Vt.Vec2fArray.FromNumpy(skin.uvs.astype(np.float32)))
        st.SetIndices(Vt.IntArray.FromNumpy(skin.uv_faces.ravel().astype(np.int32)))
    names = list(dict.fromkeys(name for s in stages for name in s.fields))
    fields = {
        n: primvars.CreatePrimvar(n, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        for n in names
    }
    for code, s in zip(codes.tolist(), stages):
        p = s.positions.astype(np.float32)
        points.Set(Vt.Vec3fArray.FromNumpy(p), code)
        normals.Set(Vt.Vec3fArray.FromNumpy(vertex_normals(p, skin.faces).astype(np.float32)), code)
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([p.min(0), p.max(0)])), code)
        for name, primvar in fields.items():
            value = s.fields.get(name)
            primvar.Set(Sdf.ValueBlock() if value is None else Vt.FloatArray.FromNumpy(value), code)

    material = UsdShade.Material.Define(stage, "/Body/Looks/Skin")
    surface = UsdShade.Shader.Define(stage, "/Body/Looks/Skin/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(SKIN_ROUGHNESS)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    colour = surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if texture is None:
        colour.Set(Gf.Vec3f(*DEFAULT_SKIN_RGB))
    else:
        png = out_path.with_name(out_path.stem + "_basecolor.png")
        with atomic_file(png) as fh:
            fh.write(texture.png)
        reader = UsdShade.Shader.Define(stage, "/Body/Looks/Skin/ReadST")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        image = UsdShade.Shader.Define(stage, "/Body/Looks/Skin/BaseColour")
        image.CreateIdAttr("UsdUVTexture")
        image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{png.name}"))
        image.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        for wrap in ("wrapS", "wrapT"):
            image.CreateInput(wrap, Sdf.ValueTypeNames.Token).Set("clamp")
        image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
            reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        )
        colour.ConnectToSource(image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
        image.GetPrim().SetCustomDataByKey("decaysim:source", json.dumps(texture.source))
    material.CreateSurfaceOutput().ConnectToSource(
        surface.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    )
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return out_path


# ------------------------------------------------------------------------------ Mitsuba XML
# Mitsuba plugin -> XML element of its object class (the plugins this module writes).
MITSUBA_TAGS = {
    "perspective": "sensor",
    "hdrfilm": "film",
    "box": "rfilter",
    "gaussian": "rfilter",
    "independent": "sampler",
    "area": "emitter",
    "constant": "emitter",
    "rectangle": "shape",
    "ply": "shape",
    "principled": "bsdf",
    "skin": "bsdf",
    "bitmap": "texture",
    "path": "integrator",
}


def _mitsuba_element(parent, key: str, value, attribute: str = "name") -> None:
    """Append ``value`` (a Mitsuba scene-dict entry) to the XML element ``parent``."""
    import xml.etree.ElementTree as ET

    from decaysim.core.backend import mitsuba

    mi = mitsuba()
    if isinstance(value, dict) and value["type"] == "rgb":
        ET.SubElement(parent, "rgb", name=key, value=", ".join(f"{v:.9g}" for v in value["value"]))
    elif isinstance(value, dict):
        element = ET.SubElement(
            parent, MITSUBA_TAGS[value["type"]], {"type": value["type"], attribute: key}
        )
        for child_key, child in value.items():
            if child_key != "type":
                _mitsuba_element(element, child_key, child)
    elif isinstance(value, mi.ScalarTransform4f):
        matrix = np.array(value.matrix, dtype=np.float64).ravel()
        ET.SubElement(
            ET.SubElement(parent, "transform", name=key),
            "matrix",
            value=" ".join(f"{v:.17g}" for v in matrix),
        )
    else:
        tag = {bool: "boolean", int: "integer", float: "float", str: "string"}[type(value)]
        text = str(value).lower() if isinstance(value, bool) else str(value)
        ET.SubElement(parent, tag, name=key, value=text)


def export_mitsuba_xml(
    run_dir,
    out_dir,
    *,
    step: int | None = None,
    field: str | None = None,
    albedo=None,
    bsdf: str = "principled",
    resolution=(640, 480),
    spp: int = 64,
    field_range: tuple[float, float] | None = None,
) -> Path:
    """Write a Mitsuba 3 scene of one stored step (default: the last) into ``out_dir``.

    Files: ``step_NNNNNN.xml`` (scene version 3.0.0: path integrator, the framing perspective
    camera and studio lights of :mod:`decaysim.render`), ``step_NNNNNN_skin.ply`` (render vertices
    [m] with normals and ``u, 1 - v`` texture coordinates) and, when there is a base-colour
    texture (:func:`base_colour_png`), ``step_NNNNNN_basecolor.png``, all referenced relatively.
    ``bsdf``: ``principled`` (any Mitsuba 3) or ``skin`` (needs the project's plugin,
    :func:`decaysim.backend.mitsuba`); the texture drives ``base_color`` / ``albedo``.
    ``resolution`` (width, height) [pixels]; ``spp`` samples per pixel. Returns the XML path.
    """
    import xml.etree.ElementTree as ET

    from decaysim.io.files import write_ply
    from decaysim.render.scene import framing_camera, studio_lights

    if bsdf not in ("principled", "skin"):
        raise ValueError(f"bsdf {bsdf!r}; allowed: principled, skin")
    run = RunFolder.open(run_dir)
    stage = run.stage(run.select(frames=None if step is None else [step])[-1])
    step = stage.step
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)  # write_ply needs the folder
    stem = step_name(step)
    layout, faces = run.body.render_layout, run.body.skin.faces
    normals = vertex_normals(stage.positions, faces)[layout.to_sim]
    write_ply(
        out_dir / f"{stem}_skin.ply",
        stage.positions[layout.to_sim],
        layout.faces,
        {
            "nx": normals[:, 0],
            "ny": normals[:, 1],
            "nz": normals[:, 2],
            "u": layout.uv[:, 0],
            "v": 1.0 - layout.uv[:, 1],
        },
    )
    texture = base_colour_png(run, stage, field=field, albedo=albedo, field_range=field_range)
    colour = {"type": "rgb", "value": list(DEFAULT_SKIN_RGB)}
    if texture is not None:
        with atomic_file(out_dir / f"{stem}_basecolor.png") as fh:
            fh.write(texture.png)
        colour = {"type": "bitmap", "filename": f"{stem}_basecolor.png"}
    material = (
        {
            "type": "principled",
            "base_color": colour,
            "roughness": SKIN_ROUGHNESS,
            "specular": SKIN_SPECULAR,
        }
        if bsdf == "principled"
        else {"type": "skin", "albedo": colour, "alpha": 0.3}
    )
    lo, hi = stage.positions.min(0).astype(np.float64), stage.positions.max(0).astype(np.float64)
    scene = {
        "integrator": {"type": "path", "max_depth": 6},
        "sensor": framing_camera(lo, hi, resolution=resolution, spp=spp),
        **studio_lights(lo, hi),
        "skin": {"type": "ply", "filename": f"{stem}_skin.ply", "bsdf": material},
    }
    root = ET.Element("scene", version="3.0.0")
    root.append(
        ET.Comment(
            f" decaysim run {run.manifest.get('name', '')}: step {step}, "
            f"t = {stage.time_s:.9g} s, phase {stage.phase}; texture: "
            f"{json.dumps(texture.source) if texture else 'none'} "
        )
    )
    for key, value in scene.items():
        _mitsuba_element(root, key, value, attribute="id")
    ET.indent(root)
    xml_path = out_dir / f"{stem}.xml"
    with atomic_file(xml_path) as fh:
        fh.write(b'<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root) + b"\n")
    return xml_path


# ------------------------------------------------------------------------------ CLI entry
EXPORT_FORMATS = ("gltf", "usd", "mitsuba")


def export_run(run_dir, fmt: str, out, steps=None, **options) -> Path:
    """``decaysim export RUN_DIR --format FMT --out OUT [--steps ...]``: dispatch to the exporter.

    ``mitsuba`` takes at most one step and ``out`` is a folder; the others take a file path.
    """
    if fmt == "gltf":
        return export_gltf(run_dir, out, steps=steps, **options)
    if fmt == "usd":
        return export_usd(run_dir, out, steps=steps, **options)
    if fmt == "mitsuba":
        if steps is not None and len(steps) != 1:
            raise ValueError(f"--format mitsuba exports one step, got {len(steps)}")
        return export_mitsuba_xml(run_dir, out, step=None if steps is None else steps[0], **options)
    raise ValueError(f"export format {fmt!r}; allowed: {', '.join(EXPORT_FORMATS)}")
