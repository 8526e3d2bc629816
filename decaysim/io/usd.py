"""USD export of a run folder's skin (OpenUSD ``UsdGeom.Mesh``, ``UsdShade`` with
``UsdPreviewSurface``).

The welded skin with time-sampled ``points``/``normals``/``extent``, ``primvars:st``
faceVarying and indexed from the OBJ-style UV layout (USD's ``st`` has ``v`` up, like OBJ, so no
flip), one time-sampled vertex primvar per PLY field (a value block at steps that lack the
field), ``upAxis = Z``, ``metersPerUnit = 1``, ``subdivisionScheme = none``.

Colour per step (:func:`decaysim.io.looks.step_looks`): the ``file`` of the base-colour
``UsdUVTexture`` is time-sampled, one PNG per step (``<stem>_basecolor.NNNNNN.png``, a frame
sequence beside the layer, sRGB); the chromophore fields are ``UsdUVTexture`` shaders
``Field_<name>`` (``sourceColorSpace = raw``) with time-sampled ``<stem>_<name>.NNNNNN.png``
data files, for shading networks to connect.

Subsurface scattering (UsdPreviewSurface has none; usd-core has no MaterialX shader registry, so
a MaterialX ``standard_surface`` shader would not validate): the UsdPreviewSurface carries the
inputs of MaterialX ``standard_surface`` as extra inputs that renderers without them ignore and
pipeline scripts (``decaysim export --blender``) read: ``subsurface`` (weight 1),
``subsurface_color`` (connected to the base colour), ``subsurface_radius`` (colour, the radius
per channel over its largest) and ``subsurface_scale`` [scene units = m] (the largest), both
time-sampled per step from the skin model (:func:`decaysim.io.looks.subsurface_radius_m`), and
``specular_IOR`` (the tissue's refractive index).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from decaysim.geometry.surface import vertex_normals
from decaysim.io.atomic import atomic_file
from decaysim.io.looks import (
    SKIN_ROUGHNESS,
    output_path,
    playback_time,
    step_looks,
    subsurface_radius_m,
)
from decaysim.io.run_folder import RunFolder
from decaysim.render.scene import DEFAULT_SKIN_RGB

LOOKS = "/Body/Looks/Skin"


def _texture_sequence(stage, out_path: Path, name: str, stem: str, files: dict, colour_space):
    """A ``UsdUVTexture`` shader ``LOOKS/name`` reading ``st`` whose ``file`` is time-sampled:
    ``files`` maps (time code, step) to the step's PNG bytes (written beside the layer as
    ``<layer stem>_<stem>.NNNNNN.png``) or None (a value block: no texture at that step)."""
    from pxr import Sdf, UsdShade

    reader = UsdShade.Shader.Get(stage, f"{LOOKS}/ReadST")
    if not reader:
        reader = UsdShade.Shader.Define(stage, f"{LOOKS}/ReadST")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    image = UsdShade.Shader.Define(stage, f"{LOOKS}/{name}")
    image.CreateIdAttr("UsdUVTexture")
    file = image.CreateInput("file", Sdf.ValueTypeNames.Asset)
    for (code, step), png in files.items():
        if png is None:
            file.Set(Sdf.ValueBlock(), code)
            continue
        path = out_path.with_name(f"{out_path.stem}_{stem}.{step:06d}.png")
        with atomic_file(path) as fh:
            fh.write(png)
        file.Set(Sdf.AssetPath(f"./{path.name}"), code)
    image.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(colour_space)
    for wrap in ("wrapS", "wrapT"):
        image.CreateInput(wrap, Sdf.ValueTypeNames.Token).Set("clamp")
    image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.GetOutput("result"))
    return image


def _subsurface_inputs(surface, run, stages, codes) -> None:
    """The MaterialX ``standard_surface`` subsurface inputs on the UsdPreviewSurface
    ``surface`` (module docstring), time-sampled at ``codes``."""
    from pxr import Gf, Sdf

    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.optics.skin_optics import TISSUE_INDEX

    appearance = SkinAppearance()
    surface.CreateInput("subsurface", Sdf.ValueTypeNames.Float).Set(1.0)
    surface.CreateInput("subsurface_color", Sdf.ValueTypeNames.Color3f).Set(
        Gf.Vec3f(*DEFAULT_SKIN_RGB)
    )
    surface.CreateInput("specular_IOR", Sdf.ValueTypeNames.Float).Set(float(TISSUE_INDEX))
    radius = surface.CreateInput("subsurface_radius", Sdf.ValueTypeNames.Color3f)
    scale = surface.CreateInput("subsurface_scale", Sdf.ValueTypeNames.Float)
    for code, s in zip(codes, stages):
        r = subsurface_radius_m(s, appearance)
        radius.Set(Gf.Vec3f(*(r / r.max()).tolist()), code)
        scale.Set(float(r.max()), code)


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
    and faceVarying ``primvars:st``. The material ``/Body/Looks/Skin`` is a UsdPreviewSurface
    whose ``diffuseColor`` reads the time-sampled base colour of the steps (module docstring;
    ``field``, ``albedo``, ``field_range`` as :func:`decaysim.io.looks.step_looks`). The
    layer's ``customLayerData`` lists the steps and their simulated times [s]. Returns
    ``out_path``.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

    out_path = output_path(out_path, (".usda", ".usdc", ".usd"), "USD")
    if not time_codes_per_second > 0:
        raise ValueError(f"time_codes_per_second = {time_codes_per_second}: must be > 0")
    run = RunFolder.open(run_dir)
    stages = [run.stage(o) for o in run.select(frames=steps)]
    chosen = [s.step for s in stages]
    codes = playback_time([s.time_s for s in stages], seconds_per_day) * time_codes_per_second
    codes = codes.tolist()
    skin = run.body.skin
    looks = step_looks(run, stages, field=field, albedo=albedo, field_range=field_range)

    out_path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(out_path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(time_codes_per_second)
    stage.SetFramesPerSecond(time_codes_per_second)
    stage.SetStartTimeCode(codes[0])
    stage.SetEndTimeCode(codes[-1])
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
    for code, s in zip(codes, stages):
        p = s.positions.astype(np.float32)
        points.Set(Vt.Vec3fArray.FromNumpy(p), code)
        normals.Set(Vt.Vec3fArray.FromNumpy(vertex_normals(p, skin.faces).astype(np.float32)), code)
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([p.min(0), p.max(0)])), code)
        for name, primvar in fields.items():
            value = s.fields.get(name)
            primvar.Set(Sdf.ValueBlock() if value is None else Vt.FloatArray.FromNumpy(value), code)

    material = UsdShade.Material.Define(stage, LOOKS)
    surface = UsdShade.Shader.Define(stage, f"{LOOKS}/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(SKIN_ROUGHNESS)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    colour = surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    colour.Set(Gf.Vec3f(*DEFAULT_SKIN_RGB))
    _subsurface_inputs(surface, run, stages, codes)
    if looks is not None:
        keys = list(zip(codes, chosen))
        if looks.has_base_colour:
            colours = {key: look.base_colour for key, look in zip(keys, looks.steps)}
            image = _texture_sequence(stage, out_path, "BaseColour", "basecolor", colours, "sRGB")
            rgb = image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
            colour.ConnectToSource(rgb)
            surface.GetInput("subsurface_color").ConnectToSource(rgb)
            image.GetPrim().SetCustomDataByKey("decaysim:source", json.dumps(looks.source))
        for name in dict.fromkeys(f for look in looks.steps for f in look.fields):
            data = {key: look.fields.get(name) for key, look in zip(keys, looks.steps)}
            field_image = _texture_sequence(stage, out_path, f"Field_{name}", name, data, "raw")
            field_image.CreateOutput("r", Sdf.ValueTypeNames.Float)
    material.CreateSurfaceOutput().ConnectToSource(
        surface.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    )
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return out_path
