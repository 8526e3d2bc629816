"""Exports of a run folder for other tools: glTF 2.0 (``.glb``), USD and Mitsuba scene XML.

A run folder (:func:`decaysim.scenario.run_scenario`, finished or partial) holds ``body.npz``,
``manifest.json`` and, per output step, the skin PLY (positions [m] + per-vertex float fields)
and the UV textures (EXR). The exports read only those files.

Conventions shared by all formats:

* Positions are in the body (rest) frame in metres, +z up, exactly as in the step PLYs and the
  renders (``body_orientation`` is not applied).
* Time: a step at simulated time ``t`` [s] plays at ``t / 86400 * seconds_per_day`` [s].
* Base-colour texture (:func:`base_colour_png`): the caller's linear sRGB albedo array or PNG,
  else a false-colour bake of one EXR field of the last exported step. Texture image row 0 is
  ``v = 1`` (the top), as in :class:`decaysim.body.TextureOperator`.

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
from functools import cached_property
from pathlib import Path

import numpy as np

from decaysim.core.body import LayeredBody
from decaysim.core.units import DAY
from decaysim.geometry.surface import vertex_normals
from decaysim.render.scene import DEFAULT_SKIN_RGB

# Fields baked as false colour when the caller names none: the first one the last step's EXR has.
DEFAULT_FIELDS = ("haemoglobin_saturation", "moisture")
# Matplotlib colour map of false-colour bakes (perceptually uniform, sRGB encoded): dark blue
# (low) - green - yellow (high), linear in the field between the range's ends.
FALSE_COLOUR_MAP = "viridis"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Surface look without the spectral skin model (shared with Mitsuba's principled BSDF).
SKIN_ROUGHNESS = 0.45
SKIN_SPECULAR = 0.35


# ------------------------------------------------------------------------------ reading a run
@dataclass(frozen=True)
class Stage:
    """One stored output step of a run.

    Attributes:
        step: global step index; time_s: simulated time since death [s]; phase: process name.
        positions: (n_skin, 3) skin vertex positions [m] (float32 values from the PLY).
        fields: name -> (n_skin,) per-vertex field of the PLY (units as in the solvers).
        texture_path: the step's EXR of UV textures, or None.
    """

    step: int
    time_s: float
    phase: str
    positions: np.ndarray
    fields: dict
    texture_path: Path | None


def read_ply_vertices(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Vertex properties of a binary little-endian PLY with float properties
    (:func:`decaysim.io.write_ply`): name -> (n,) float32."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    header = data[:end].decode("ascii", "replace").splitlines() if end > 0 else []
    if not header or header[0] != "ply" or "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: not a binary little-endian PLY file")
    names, count, element = [], 0, None
    for line in header:
        words = line.split()
        if words[0] == "element":
            element = words[1]
            count = int(words[2]) if element == "vertex" else count
        elif words[0] == "property" and element == "vertex":
            if words[1] != "float":
                raise ValueError(f"{path}: vertex property {words[-1]!r} is {words[1]}, expected float")
            names.append(words[2])
    vertex = np.frombuffer(data, dtype=[(n, "<f4") for n in names], count=count,
                           offset=end + len(b"end_header\n"))
    return {n: vertex[n].copy() for n in names}


class RunFolder:
    """The stored outputs of a run folder; raises ValueError / FileNotFoundError with the path."""

    def __init__(self, run_dir: str | os.PathLike):
        self.path = Path(run_dir)
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path}: no such run folder")
        manifest = self.path / "manifest.json"
        if not manifest.exists():
            raise FileNotFoundError(f"{manifest}: missing; is {self.path} a `decaysim run` folder?")
        if not (self.path / "body.npz").exists():
            raise FileNotFoundError(f"{self.path / 'body.npz'}: missing; the run folder is incomplete")
        self.manifest = json.loads(manifest.read_text())
        self.outputs = {int(o["step"]): o for o in self.manifest.get("outputs", [])}
        if not self.outputs:
            raise ValueError(f"{manifest}: the run has no output steps yet")

    @cached_property
    def body(self) -> LayeredBody:
        return LayeredBody.load(self.path / "body.npz")

    def select(self, steps=None) -> list[int]:
        """Sorted unique output steps: ``steps`` (iterable of step indices) or all of them."""
        if steps is None:
            return sorted(self.outputs)
        chosen = sorted({int(s) for s in steps})
        unknown = [s for s in chosen if s not in self.outputs]
        if not chosen or unknown:
            have = sorted(self.outputs)
            problem = f"unknown output step {unknown[0]}" if unknown else "no output steps given"
            raise ValueError(f"{self.path}: {problem}; the run has {len(have)} output steps: "
                             f"{_summarise(have)}")
        return chosen

    def stage(self, step: int) -> Stage:
        """The stored output ``step`` (checked against the body's skin)."""
        entry = self.outputs[step]
        ply = self.path / f"step_{step:06d}.ply"
        if not ply.exists():
            raise FileNotFoundError(f"{ply}: missing although listed in the manifest")
        vertex = read_ply_vertices(ply)
        n = len(self.body.skin.vertices)
        if len(vertex["x"]) != n:
            raise ValueError(f"{ply}: {len(vertex['x'])} vertices, the body's skin has {n}")
        positions = np.stack([vertex.pop(k) for k in "xyz"], axis=1)
        exr = f"step_{step:06d}.exr"
        return Stage(step, float(entry["time_s"]), entry["phase"], positions, vertex,
                     self.path / exr if exr in entry["files"] else None)


def _summarise(steps: list[int]) -> str:
    return ", ".join(map(str, steps)) if len(steps) <= 8 else \
        f"{', '.join(map(str, steps[:4]))}, ..., {', '.join(map(str, steps[-3:]))}"


def playback_time(time_s, seconds_per_day: float) -> np.ndarray:
    """Playback time [s] of simulated times ``time_s`` [s] at ``seconds_per_day`` [s/day]."""
    if not seconds_per_day > 0:
        raise ValueError(f"seconds_per_day = {seconds_per_day}: must be > 0 [s of playback per day]")
    return np.asarray(time_s, dtype=np.float64) / DAY * seconds_per_day


# ------------------------------------------------------------------------------ textures
@dataclass(frozen=True)
class BaseColour:
    """An sRGB PNG base-colour texture and how it was made (``source``, JSON-ready)."""

    png: bytes
    source: dict


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function of linear values clipped to [0, 1]."""
    c = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def _png_bytes(rgb8: np.ndarray) -> bytes:
    from matplotlib import image

    buffer = io.BytesIO()
    image.imsave(buffer, rgb8, format="png")
    return buffer.getvalue()


def base_colour_png(run: RunFolder, stage: Stage, field: str | None = None, albedo=None,
                    field_range: tuple[float, float] | None = None) -> BaseColour | None:
    """The base-colour texture of ``stage`` as sRGB PNG, or None when there is nothing to bake.

    ``albedo``: an (R, C, 3) linear sRGB reflectance array in [0, 1] (encoded with
    :func:`srgb_encode`) or the path of a PNG (used as is). Otherwise the texture ``field`` of the
    step's EXR (default: the first of :data:`DEFAULT_FIELDS` present; None if none is) in
    :data:`FALSE_COLOUR_MAP`, linear from ``field_range`` [field units] (default: the texture's
    minimum and maximum). Raises ValueError when a texture is asked for and the run has no UVs,
    the step no EXR or the EXR not the field.
    """
    from decaysim.io.files import read_exr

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
        albedo = np.asarray(albedo, dtype=np.float64)
        if albedo.ndim != 3 or albedo.shape[2] != 3 or not np.isfinite(albedo).all():
            raise ValueError(f"albedo must be a finite (R, C, 3) linear sRGB array, got shape {albedo.shape}")
        rgb8 = np.round(srgb_encode(albedo) * 255).astype(np.uint8)
        return BaseColour(_png_bytes(rgb8), {"albedo": "linear sRGB array, sRGB encoded"})
    textures = read_exr(stage.texture_path) if stage.texture_path else {}
    if field is None:
        field = next((f for f in DEFAULT_FIELDS if f in textures), None)
        if field is None:
            return None
    if field not in textures:
        raise ValueError(f"{run.path}: step {stage.step} has no texture field {field!r}; it has: "
                         + (", ".join(sorted(textures)) or "no textures"))
    image = textures[field].astype(np.float64)
    lo, hi = field_range if field_range is not None else (float(image.min()), float(image.max()))
    scale = (image - lo) / (hi - lo) if hi > lo else np.zeros_like(image)
    from matplotlib import colormaps

    rgb8 = np.round(colormaps[FALSE_COLOUR_MAP](np.clip(scale, 0, 1))[..., :3] * 255).astype(np.uint8)
    return BaseColour(_png_bytes(rgb8), {"field": field, "step": stage.step, "range": [lo, hi],
                                         "colour_map": FALSE_COLOUR_MAP})


# ------------------------------------------------------------------------------ glTF 2.0
FLOAT, UNSIGNED_INT = 5126, 5125                    # accessor componentType (spec 5.1.3)
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963   # bufferView target (spec 5.11.4)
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
        self.blob.extend(b"\0" * (-len(self.blob) % 4))     # 4-byte aligned views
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
        accessor = {"bufferView": self.view(array.tobytes(), target), "count": len(array),
                    "componentType": FLOAT if array.dtype == np.float32 else UNSIGNED_INT,
                    "type": ACCESSOR_TYPE[width]}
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
        _atomic_write(path, struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks)


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _output_path(path, suffixes: tuple[str, ...], what: str) -> Path:
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"{path}: a {what} file name must end in {' or '.join(suffixes)}")
    return path


def export_gltf(run_dir, out_path, steps=None, field: str | None = None, albedo=None,
                seconds_per_day: float = 1.0, field_range: tuple[float, float] | None = None) -> Path:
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
    run = RunFolder(run_dir)
    chosen = run.select(steps)
    stages = [run.stage(s) for s in chosen]
    times = playback_time([s.time_s for s in stages], seconds_per_day)
    body, layout = run.body, run.body.render_layout
    texture = base_colour_png(run, stages[-1], field, albedo, field_range)

    rest = body.skin.vertices
    rest_normals = vertex_normals(rest, body.skin.faces)
    buffer = _GlbBuffer()
    attributes = {
        "POSITION": buffer.accessor(rest[layout.to_sim].astype(np.float32), ARRAY_BUFFER, bounds=True),
        "NORMAL": buffer.accessor(rest_normals[layout.to_sim].astype(np.float32), ARRAY_BUFFER)}
    if body.skin.has_uv:
        uv = np.stack([layout.uv[:, 0], 1.0 - layout.uv[:, 1]], axis=1)
        attributes["TEXCOORD_0"] = buffer.accessor(uv.astype(np.float32), ARRAY_BUFFER)
    targets = []
    for stage in stages:
        delta = (stage.positions.astype(np.float64) - rest)[layout.to_sim]
        normal_delta = (vertex_normals(stage.positions, body.skin.faces) - rest_normals)[layout.to_sim]
        targets.append({"POSITION": buffer.accessor(delta.astype(np.float32), ARRAY_BUFFER, bounds=True),
                        "NORMAL": buffer.accessor(normal_delta.astype(np.float32), ARRAY_BUFFER)})
    indices = buffer.accessor(layout.faces.ravel().astype(np.uint32), ELEMENT_ARRAY_BUFFER)
    names = [f"step_{s.step:06d}" for s in stages]
    weights = np.eye(len(stages), dtype=np.float32)     # keyframe k: target k alone
    key_input = buffer.accessor(times.astype(np.float32), None, bounds=True)
    key_output = buffer.accessor(weights.ravel(), None)

    material = {"name": "skin", "pbrMetallicRoughness": {
        "baseColorFactor": [*DEFAULT_SKIN_RGB, 1.0], "metallicFactor": 0.0,
        "roughnessFactor": SKIN_ROUGHNESS}}
    document = {"asset": {"version": "2.0", "generator": "decaysim export"}}
    if texture is not None:
        material["pbrMetallicRoughness"].update(baseColorFactor=[1.0, 1.0, 1.0, 1.0],
                                                baseColorTexture={"index": 0, "texCoord": 0})
        material["extras"] = {"baseColorTexture": texture.source}
        document.update(
            images=[{"bufferView": buffer.view(texture.png), "mimeType": "image/png",
                     "name": f"{names[-1]}_basecolor"}],
            samplers=[{"magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR,
                       "wrapS": CLAMP_TO_EDGE, "wrapT": CLAMP_TO_EDGE}],
            textures=[{"source": 0, "sampler": 0}])
    document.update(
        scene=0, scenes=[{"name": run.manifest.get("name", "run"), "nodes": [0]}],
        nodes=[{"name": "skin", "mesh": 0, "rotation": Z_UP_TO_Y_UP}],
        meshes=[{"name": "skin", "weights": weights[-1].tolist(), "extras": {"targetNames": names},
                 "primitives": [{"attributes": attributes, "indices": indices, "material": 0,
                                 "mode": 4, "targets": targets}]}],
        materials=[material],
        animations=[{"name": "decay", "samplers": [
            {"input": key_input, "output": key_output, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}],
        extras={"decaysim": {"run": run.manifest.get("name"), "steps": chosen,
                             "time_s": [s.time_s for s in stages], "phase": [s.phase for s in stages],
                             "seconds_per_day": seconds_per_day,
                             "frame": "body frame, z up, metres; node rotated to glTF y up"}})
    buffer.write(out_path, document)
    return out_path


# ------------------------------------------------------------------------------ USD
def export_usd(run_dir, out_path, steps=None, time_codes_per_second: float = 24.0,
               seconds_per_day: float = 1.0, field: str | None = None, albedo=None,
               field_range: tuple[float, float] | None = None) -> Path:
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
    run = RunFolder(run_dir)
    chosen = run.select(steps)
    stages = [run.stage(s) for s in chosen]
    codes = playback_time([s.time_s for s in stages], seconds_per_day) * time_codes_per_second
    skin = run.body.skin
    texture = base_colour_png(run, stages[-1], field, albedo, field_range)

    out_path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(out_path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(time_codes_per_second)
    stage.SetFramesPerSecond(time_codes_per_second)
    stage.SetStartTimeCode(float(codes[0]))
    stage.SetEndTimeCode(float(codes[-1]))
    stage.GetRootLayer().customLayerData = {
        "decaysim:run": run.manifest.get("name", ""), "decaysim:steps": Vt.IntArray(chosen),
        "decaysim:time_s": Vt.DoubleArray([s.time_s for s in stages]),
        "decaysim:seconds_per_day": float(seconds_per_day)}
    root = UsdGeom.Xform.Define(stage, "/Body")
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/Body/Skin")
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(skin.faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(skin.faces.ravel().astype(np.int32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    points, normals, extent = mesh.CreatePointsAttr(), mesh.CreateNormalsAttr(), mesh.CreateExtentAttr()
    primvars = UsdGeom.PrimvarsAPI(mesh)
    if skin.has_uv:
        st = primvars.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(skin.uvs.astype(np.float32)))
        st.SetIndices(Vt.IntArray.FromNumpy(skin.uv_faces.ravel().astype(np.int32)))
    names = list(dict.fromkeys(name for s in stages for name in s.fields))
    fields = {n: primvars.CreatePrimvar(n, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
              for n in names}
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
        _atomic_write(png, texture.png)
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
            reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
        colour.ConnectToSource(image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
        image.GetPrim().SetCustomDataByKey("decaysim:source", json.dumps(texture.source))
    material.CreateSurfaceOutput().ConnectToSource(surface.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return out_path


# ------------------------------------------------------------------------------ Mitsuba XML
# Mitsuba plugin -> XML element of its object class (the plugins this module writes).
MITSUBA_TAGS = {"perspective": "sensor", "hdrfilm": "film", "box": "rfilter", "gaussian": "rfilter",
                "independent": "sampler", "area": "emitter", "constant": "emitter",
                "rectangle": "shape", "ply": "shape", "principled": "bsdf", "skin": "bsdf",
                "bitmap": "texture", "path": "integrator"}


def _mitsuba_element(parent, key: str, value, attribute: str = "name") -> None:
    """Append ``value`` (a Mitsuba scene-dict entry) to the XML element ``parent``."""
    import xml.etree.ElementTree as ET

    from decaysim.render.backend import mitsuba

    mi = mitsuba()
    if isinstance(value, dict) and value["type"] == "rgb":
        ET.SubElement(parent, "rgb", name=key, value=", ".join(f"{v:.9g}" for v in value["value"]))
    elif isinstance(value, dict):
        element = ET.SubElement(parent, MITSUBA_TAGS[value["type"]], {"type": value["type"], attribute: key})
        for child_key, child in value.items():
            if child_key != "type":
                _mitsuba_element(element, child_key, child)
    elif isinstance(value, mi.ScalarTransform4f):
        matrix = np.array(value.matrix, dtype=np.float64).ravel()
        ET.SubElement(ET.SubElement(parent, "transform", name=key), "matrix",
                      value=" ".join(f"{v:.17g}" for v in matrix))
    else:
        tag = {bool: "boolean", int: "integer", float: "float", str: "string"}[type(value)]
        text = str(value).lower() if isinstance(value, bool) else str(value)
        ET.SubElement(parent, tag, name=key, value=text)


def export_mitsuba_xml(run_dir, out_dir, step: int | None = None, field: str | None = None,
                       albedo=None, bsdf: str = "principled", resolution=(640, 480), spp: int = 64,
                       field_range: tuple[float, float] | None = None) -> Path:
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
    run = RunFolder(run_dir)
    (step,) = run.select(None if step is None else [step])[-1:]
    stage = run.stage(step)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)      # write_ply needs the folder
    stem = f"step_{step:06d}"
    layout, faces = run.body.render_layout, run.body.skin.faces
    normals = vertex_normals(stage.positions, faces)[layout.to_sim]
    write_ply(out_dir / f"{stem}_skin.ply", stage.positions[layout.to_sim], layout.faces,
              {"nx": normals[:, 0], "ny": normals[:, 1], "nz": normals[:, 2],
               "u": layout.uv[:, 0], "v": 1.0 - layout.uv[:, 1]})
    texture = base_colour_png(run, stage, field, albedo, field_range)
    colour = {"type": "rgb", "value": list(DEFAULT_SKIN_RGB)}
    if texture is not None:
        _atomic_write(out_dir / f"{stem}_basecolor.png", texture.png)
        colour = {"type": "bitmap", "filename": f"{stem}_basecolor.png"}
    material = ({"type": "principled", "base_color": colour, "roughness": SKIN_ROUGHNESS,
                 "specular": SKIN_SPECULAR} if bsdf == "principled" else
                {"type": "skin", "albedo": colour, "alpha": 0.3})
    lo, hi = stage.positions.min(0).astype(np.float64), stage.positions.max(0).astype(np.float64)
    scene = {"integrator": {"type": "path", "max_depth": 6},
             "sensor": framing_camera(lo, hi, resolution, spp), **studio_lights(lo, hi),
             "skin": {"type": "ply", "filename": f"{stem}_skin.ply", "bsdf": material}}
    root = ET.Element("scene", version="3.0.0")
    root.append(ET.Comment(f" decaysim run {run.manifest.get('name', '')}: step {step}, "
                           f"t = {stage.time_s:.9g} s, phase {stage.phase}; texture: "
                           f"{json.dumps(texture.source) if texture else 'none'} "))
    for key, value in scene.items():
        _mitsuba_element(root, key, value, attribute="id")
    ET.indent(root)
    xml_path = out_dir / f"{stem}.xml"
    _atomic_write(xml_path, b'<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root) + b"\n")
    return xml_path


# ------------------------------------------------------------------------------ CLI entry
EXPORT_FORMATS = ("gltf", "usd", "mitsuba")


def export_run(run_dir, fmt: str, out, steps=None, **options) -> Path:
    """``decaysim export RUN_DIR --format FMT --out OUT [--steps ...]``: dispatch to the exporter.

    ``mitsuba`` takes at most one step and ``out`` is a folder; the others take a file path.
    """
    if fmt == "gltf":
        return export_gltf(run_dir, out, steps, **options)
    if fmt == "usd":
        return export_usd(run_dir, out, steps, **options)
    if fmt == "mitsuba":
        if steps is not None and len(steps) != 1:
            raise ValueError(f"--format mitsuba exports one step, got {len(steps)}")
        return export_mitsuba_xml(run_dir, out, None if steps is None else steps[0], **options)
    raise ValueError(f"export format {fmt!r}; allowed: {', '.join(EXPORT_FORMATS)}")
