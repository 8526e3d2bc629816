"""Exports of a run folder for other tools: glTF 2.0 (``.glb``, :mod:`decaysim.io.gltf`), USD
(:mod:`decaysim.io.usd`), Mitsuba scene XML (here) and the chromophore volumes as Mitsuba
``.vol`` grids (:mod:`decaysim.io.volumes`); :func:`export_run` dispatches.

The exports read a run folder (:class:`decaysim.io.run_folder.RunFolder`, finished or
partial): its body, manifest and, per output step, the skin PLY (positions [m] + per-vertex
float fields) and the UV textures (EXR).

Conventions shared by all formats:

* Positions are in the body (rest) frame in metres, +z up, exactly as in the step PLYs and the
  renders (``body_orientation`` is not applied).
* Time: a step at simulated time ``t`` [s] plays at ``t / 86400 * seconds_per_day`` [s].
* Textures per step (:func:`decaysim.io.looks.step_looks`): the base colour is the skin albedo
  the renderer draws for the step (sRGB), or a false-colour bake of one field, or the caller's
  albedo; the skin chromophore fields are linear data textures.
* Mitsuba 3 scene XML: one step's render vertices as PLY (``u, 1 - v`` like
  :func:`decaysim.render.surface_mesh`, normals of the welded mesh so seams shade smoothly), a
  ``principled`` (or the project's ``skin``) BSDF, the framing camera and studio lights of
  :mod:`decaysim.render`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from decaysim.geometry.surface import vertex_normals
from decaysim.io.atomic import atomic_file
from decaysim.io.gltf import export_gltf
from decaysim.io.looks import SKIN_ROUGHNESS, SKIN_SPECULAR, step_looks
from decaysim.io.run_folder import RunFolder, step_name
from decaysim.io.usd import export_usd
from decaysim.render.scene import DEFAULT_SKIN_RGB

__all__ = ["EXPORT_FORMATS", "export_gltf", "export_mitsuba_xml", "export_run", "export_usd"]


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
    texture (:func:`decaysim.io.looks.step_looks`), ``step_NNNNNN_basecolor.png``, all
    referenced relatively.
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
    looks = step_looks(run, [stage], field=field, albedo=albedo, field_range=field_range)
    png = None if looks is None else looks.steps[0].base_colour
    colour = {"type": "rgb", "value": list(DEFAULT_SKIN_RGB)}
    if png is not None:
        with atomic_file(out_dir / f"{stem}_basecolor.png") as fh:
            fh.write(png)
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
            f"{json.dumps(looks.source) if png is not None else 'none'} "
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
EXPORT_FORMATS = ("gltf", "usd", "mitsuba", "vol")
COMMON_OPTIONS = ("field", "albedo", "field_range")
FORMAT_OPTIONS = {
    "gltf": (*COMMON_OPTIONS, "seconds_per_day", "blender"),
    "usd": (*COMMON_OPTIONS, "seconds_per_day", "time_codes_per_second"),
    "mitsuba": (*COMMON_OPTIONS, "bsdf", "resolution", "spp"),
    "vol": ("voxels",),
}
"""The options each exporter takes (keyword names; the CLI spells them ``--field-range``...)."""


def export_run(run_dir, fmt: str, out, steps=None, **options) -> Path:
    """``decaysim export RUN_DIR --format FMT --out OUT [--steps ...] [options]``: dispatch to
    the exporter with ``options`` (those of :data:`FORMAT_OPTIONS`; None values are left out).

    ``mitsuba`` takes at most one step and ``out`` is a folder, ``vol`` (the chromophore grids,
    :mod:`decaysim.io.volumes`) a folder; the others take a file path. ``gltf`` with
    ``blender`` true also writes ``<stem>_blender.py`` beside the ``.glb``
    (:mod:`decaysim.io.blender`).
    ValueError for an unknown format or an option the format does not take.
    """
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format {fmt!r}; allowed: {', '.join(EXPORT_FORMATS)}")
    options = {k: v for k, v in options.items() if v is not None}
    unknown = sorted(set(options) - set(FORMAT_OPTIONS[fmt]))
    if unknown:
        raise ValueError(
            f"--{unknown[0].replace('_', '-')}: not an option of --format {fmt}; it takes: "
            + ", ".join(f"--{o.replace('_', '-')}" for o in FORMAT_OPTIONS[fmt])
        )
    if fmt == "gltf":
        blender = options.pop("blender", False)
        path = export_gltf(run_dir, out, steps=steps, **options)
        if blender:
            from decaysim.io.blender import write_blender_script

            write_blender_script(path)
        return path
    if fmt == "usd":
        return export_usd(run_dir, out, steps=steps, **options)
    if fmt == "vol":
        from decaysim.io.volumes import export_volumes

        return export_volumes(run_dir, out, steps=steps, **options)
    if steps is not None and len(steps) != 1:
        raise ValueError(f"--format mitsuba exports one step, got {len(steps)}")
    return export_mitsuba_xml(run_dir, out, step=None if steps is None else steps[0], **options)
