"""Binary glTF 2.0 (``.glb``) export of a run folder's skin (Khronos glTF 2.0 specification,
sections 3.6-3.11, 4.4 GLB).

The skin as render vertices (split at UV seams); ``TEXCOORD_0 = (u, 1 - v)`` since glTF puts
the UV origin at the top-left of the image (spec 3.7.2.1). glTF is +y up (spec 3.4), so the node
carries a -90 degree rotation about x and the vertex data stay in the body frame (metres). One
morph target per exported step (spec 3.7.2.2, POSITION and NORMAL deltas relative to the rest
skin), names in ``mesh.extras.targetNames`` (the convention of the Khronos exporters), and an
animation of the node's ``weights`` with LINEAR keyframes at the steps' times, so that between
two keyframes the surface blends linearly between the two stored stages.

Colour per step (:func:`decaysim.io.looks.step_looks`): glTF cannot animate which texture a
material reads, so each step has its own material (``step_NNNNNN``) with its base-colour texture
(sRGB, spec 3.9.2), offered as a ``KHR_materials_variants`` variant of the same name; the
primitive's default material is the last step's. The chromophore fields of each step are data
textures (linear 16-bit grey PNG) listed in that material's ``extras.decaysim.fields``
(name -> texture index). ``extras.decaysim`` lists the steps, their times [s], phases and the
skin model's subsurface radius per step (:func:`decaysim.io.looks.subsurface_radius_m`, RGB
[m]).
"""

from __future__ import annotations

import hashlib
import json
import struct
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
from decaysim.io.run_folder import RunFolder, step_name
from decaysim.optics.appearance.skin import SkinAppearance
from decaysim.render.scene import DEFAULT_SKIN_RGB

FLOAT, UNSIGNED_INT = 5126, 5125  # accessor componentType (spec 5.1.3)
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963  # bufferView target (spec 5.11.4)
LINEAR, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071
ACCESSOR_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3"}
# Node rotation (x, y, z, w) taking the body frame (+z up) to glTF's +y up: -90 deg about x.
Z_UP_TO_Y_UP = [-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]
VARIANTS = "KHR_materials_variants"


class _GlbBuffer:
    """The binary chunk of a GLB with its bufferViews, accessors and PNG textures (spec 3.6,
    4.4); equal PNGs share one image and texture."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []
        self.images: list[dict] = []
        self._textures: dict[str, int] = {}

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

    def texture(self, png: bytes, name: str) -> int:
        """The texture index of a PNG (sampler 0), embedding it once."""
        key = hashlib.sha256(png).hexdigest()
        if key not in self._textures:
            self.images.append(
                {"bufferView": self.view(png), "mimeType": "image/png", "name": name}
            )
            self._textures[key] = len(self.images) - 1
        return self._textures[key]

    def write(self, path: Path, document: dict) -> None:
        if self.images:
            document["images"] = self.images
            document["textures"] = [{"source": i, "sampler": 0} for i in range(len(self.images))]
            document["samplers"] = [
                {
                    "magFilter": LINEAR,
                    "minFilter": LINEAR_MIPMAP_LINEAR,
                    "wrapS": CLAMP_TO_EDGE,
                    "wrapT": CLAMP_TO_EDGE,
                }
            ]
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        document["buffers"] = [{"byteLength": len(self.blob)}]
        document["bufferViews"], document["accessors"] = self.views, self.accessors
        text = json.dumps(document, separators=(",", ":")).encode("utf-8")
        text += b" " * (-len(text) % 4)
        chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
        chunks += struct.pack("<II", len(self.blob), 0x004E4942) + bytes(self.blob)
        with atomic_file(path) as fh:
            fh.write(struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks)


def _materials(buffer: _GlbBuffer, looks, names: list[str]) -> list[dict]:
    """One material per step (its base colour and field textures), or one constant skin tone."""
    plain = {
        "baseColorFactor": [*DEFAULT_SKIN_RGB, 1.0],
        "metallicFactor": 0.0,
        "roughnessFactor": SKIN_ROUGHNESS,
    }
    if looks is None or not (looks.has_base_colour or any(s.fields for s in looks.steps)):
        return [{"name": "skin", "pbrMetallicRoughness": plain}]
    materials = []
    for name, look in zip(names, looks.steps):
        pbr = dict(plain)
        if look.base_colour is not None:
            pbr.update(
                baseColorFactor=[1.0, 1.0, 1.0, 1.0],
                baseColorTexture={
                    "index": buffer.texture(look.base_colour, f"{name}_basecolor"),
                    "texCoord": 0,
                },
            )
        fields = {f: buffer.texture(png, f"{name}_{f}") for f, png in look.fields.items()}
        materials.append(
            {
                "name": name,
                "pbrMetallicRoughness": pbr,
                "extras": {"decaysim": {"base_colour": looks.source, "fields": fields}},
            }
        )
    return materials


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
        field, albedo, field_range: the base colours, see
            :func:`decaysim.io.looks.step_looks` (default: the rendered skin albedo of each
            step; without UVs, a constant skin tone).
        seconds_per_day: playback speed of the weights animation [s per simulated day].

    The mesh's default weights and material select the last step, so static viewers show the
    final stage. Returns ``out_path``.
    """
    out_path = output_path(out_path, (".glb",), "binary glTF")
    run = RunFolder.open(run_dir)
    stages = [run.stage(o) for o in run.select(frames=steps)]
    times = playback_time([s.time_s for s in stages], seconds_per_day)
    body, layout = run.body, run.body.render_layout
    looks = step_looks(run, stages, field=field, albedo=albedo, field_range=field_range)
    appearance = SkinAppearance()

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
    materials = _materials(buffer, looks, names)

    primitive = {
        "attributes": attributes,
        "indices": indices,
        "material": len(materials) - 1,
        "mode": 4,
        "targets": targets,
    }
    document = {"asset": {"version": "2.0", "generator": "decaysim export"}}
    if len(materials) > 1:
        document["extensionsUsed"] = [VARIANTS]
        document["extensions"] = {VARIANTS: {"variants": [{"name": n} for n in names]}}
        primitive["extensions"] = {
            VARIANTS: {"mappings": [{"material": k, "variants": [k]} for k in range(len(names))]}
        }
    document.update(
        scene=0,
        scenes=[{"name": run.manifest.get("name", "run"), "nodes": [0]}],
        nodes=[{"name": "skin", "mesh": 0, "rotation": Z_UP_TO_Y_UP}],
        meshes=[
            {
                "name": "skin",
                "weights": weights[-1].tolist(),
                "extras": {"targetNames": names},
                "primitives": [primitive],
            }
        ],
        materials=materials,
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
                "steps": [s.step for s in stages],
                "time_s": [s.time_s for s in stages],
                "phase": [s.phase for s in stages],
                "seconds_per_day": seconds_per_day,
                "subsurface_radius_m": [
                    subsurface_radius_m(s, appearance).tolist() for s in stages
                ],
                "frame": "body frame, z up, metres; node rotated to glTF y up",
                "materials": "one per step, KHR_materials_variants named like the targets",
            }
        },
    )
    buffer.write(out_path, document)
    return out_path
