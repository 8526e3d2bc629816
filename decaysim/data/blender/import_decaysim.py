"""Load a decaysim glTF export (``decaysim export RUN --format gltf --out run.glb --blender``)
into Blender with its colour per output step.

Run it in Blender (``blender --python run_blender.py``, or the Text editor's Run Script) or with
the ``bpy`` module from PyPI (``python run_blender.py [--save out.blend]``). It imports the
``.glb`` (geometry, one shape key per step and their animation: Blender's own glTF importer),
then gives the skin one material whose base colour switches to each step's texture at that
step's frame (the glTF holds one material per step, ``KHR_materials_variants``, which no
importer animates) and whose subsurface radius follows the skin model per step (keyframes
from the glTF's ``extras.decaysim``). Frame of a step: ``1 + round(playback time [s] * fps)``.

This file uses only Blender's Python API and the standard library; decaysim writes a copy
beside the export with ``GLB`` set to it.
"""

import json
import struct
import sys
from pathlib import Path

import bpy

GLB = None  # path of the .glb, set by decaysim when it writes this script
DAY = 86400.0  # [s]


def glb_document(path) -> dict:
    """The JSON chunk of a binary glTF file (glTF 2.0 spec 4.4)."""
    with open(path, "rb") as fh:
        magic, version, _ = struct.unpack("<4sII", fh.read(12))
        if magic != b"glTF" or version != 2:
            raise ValueError(f"{path}: not a binary glTF 2.0 file")
        length, kind = struct.unpack("<I4s", fh.read(8))
        if kind != b"JSON":
            raise ValueError(f"{path}: the first chunk is not JSON")
        return json.loads(fh.read(length))


def step_frames(info: dict, fps: float) -> list[int]:
    """Blender frame of each exported step."""
    seconds = [t / DAY * info["seconds_per_day"] for t in info["time_s"]]
    return [1 + int(round(s * fps)) for s in seconds]


def _base_image(material):
    """The image on the Base Color input of a material's Principled BSDF, or None."""
    if material is None or not material.use_nodes:
        return None
    for node in material.node_tree.nodes:
        if node.type == "BSDF_PRINCIPLED":
            links = node.inputs["Base Color"].links
            if links and links[0].from_node.type == "TEX_IMAGE":
                return links[0].from_node.image
    return None


def skin_material(info: dict, images: list, frames: list[int]):
    """A material whose base colour is ``images[k]`` from ``frames[k]`` on, with the skin
    model's subsurface radius per step (``info["subsurface_radius_m"]``, RGB [m])."""
    material = bpy.data.materials.new("decaysim_skin")
    material.use_nodes = True
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    colour = None
    for k, image in enumerate(images):
        node = tree.nodes.new("ShaderNodeTexImage")
        node.image = image
        node.label = f"step {info['steps'][k]}"
        if colour is None:
            colour = node.outputs["Color"]
            continue
        mix = tree.nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        tree.links.new(colour, mix.inputs["A"])
        tree.links.new(node.outputs["Color"], mix.inputs["B"])
        factor = mix.inputs["Factor"]
        for frame, value in ((frames[k] - 1, 0.0), (frames[k], 1.0)):
            factor.default_value = value
            factor.keyframe_insert("default_value", frame=frame)
        colour = mix.outputs["Result"]
    if colour is not None:
        tree.links.new(colour, bsdf.inputs["Base Color"])
    radii = info.get("subsurface_radius_m")
    if radii:
        bsdf.inputs["Subsurface Weight"].default_value = 1.0
        bsdf.inputs["Subsurface Scale"].default_value = 1.0  # radius in metres (scene units)
        radius = bsdf.inputs["Subsurface Radius"]
        for frame, value in zip(frames, radii):
            radius.default_value = value
            radius.keyframe_insert("default_value", frame=frame)
    if tree.animation_data and tree.animation_data.action:
        for curve in tree.animation_data.action.fcurves:
            for key in curve.keyframe_points:
                key.interpolation = "CONSTANT"
    return material


def load(path=None):
    """Import the export at ``path`` (default :data:`GLB`); returns the skin object."""
    path = Path(path or GLB)
    info = glb_document(path)["extras"]["decaysim"]
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=str(path))
    skin = next(o for o in bpy.data.objects if o not in before and o.type == "MESH")
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    frames = step_frames(info, fps)
    images = [_base_image(bpy.data.materials.get(f"step_{s:06d}")) for s in info["steps"]]
    material = skin_material(info, [i for i in images if i is not None], frames)
    skin.data.materials.clear()
    skin.data.materials.append(material)
    scene.frame_start, scene.frame_end = frames[0], max(frames[-1], frames[0] + 1)
    skin["decaysim_steps"] = info["steps"]
    skin["decaysim_frames"] = frames
    return skin


if __name__ == "__main__":
    args = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    save = args[args.index("--save") + 1] if "--save" in args else None
    rest = [a for a in args if a != "--save" and a != save]
    load(rest[0] if rest else None)
    if save:
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(save).resolve()))
    print(f"decaysim: loaded {rest[0] if rest else GLB}" + (f", saved {save}" if save else ""))
