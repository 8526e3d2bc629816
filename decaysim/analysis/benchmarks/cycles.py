"""Cycles side by side for ``decaysim bench render`` (issue 13): the benchmark's scene in Blender.

The optional extra ``cycles`` (``bpy``, Blender as a Python module) renders the scene of
:func:`~decaysim.analysis.benchmarks.render.bench_render` with Cycles on the CPU: the same skin
triangles (``body.skin`` vertices and faces, smooth shading), the same camera, resolution,
samples per pixel and thread count, and the studio preset's emitters translated to Blender
(:func:`blender_lights`), once with a diffuse Principled BSDF (subsurface weight 0) and once
with its random-walk skin subsurface (weight 1), base colour the frame's mean skin albedo and
radius per channel the one :func:`decaysim.io.looks.subsurface_radius_m` exports (Burley's
mean-free-path convention, which Cycles uses, turned into the film path's profile width).

Mapping (Mitsuba -> Blender):

- camera: Mitsuba's ``look_at`` frame has +z forward, +y up, +x to the image's left; a Blender
  camera looks along its local -z with +y up and +x right, so its matrix is Mitsuba's with the
  x and z columns negated (:func:`blender_camera_matrix`); ``fov`` (horizontal) is the camera's
  ``angle`` with ``sensor_fit = 'HORIZONTAL'``.
- ``rectangle`` area emitter of radiance ``L`` [W/(m^2 sr)] (one-sided, emitting along its local
  +z, the square [-1, 1]^2 scaled by ``to_world``) -> an ``AREA`` light of shape ``RECTANGLE``,
  sides ``2 |to_world x|`` and ``2 |to_world y|``, the same x and z flip (Blender's area light
  emits along its local -z) and power ``P = pi L A`` [W] with ``normalize`` on (Cycles gives a
  normalized area light of power ``P`` and area ``A`` the radiance ``P / (pi A)``), colour
  ``L / max(L)``.
- ``constant`` emitter -> the world's Background shader of that radiance (strength 1).
- other emitters (environment maps): not mapped, a ``ValueError`` naming the type.
- path depth: Mitsuba's ``max_depth`` 8 counts the camera segment and the emitter hit (2 is
  direct light only); Cycles' ``max_bounces`` 0 is direct light only, so it is ``8 - 2`` for
  every bounce kind. Russian roulette, light tree and the rest: Cycles' defaults.

Timing: each shader is rendered once at 1 spp (warm), then the real render is timed
(``bpy.ops.render.render`` alone, no file written), the two shaders alternating, the median of
``repeats``. Every render synchronises the scene and builds its BVH anew, the same for both
shaders (with ``use_persistent_data`` Blender 5.0.1 kept the first render's sample count: 1, 64
and 256 spp took the same 0.28 s); the 1-spp renders (``cycles_1spp_warm_s``) measure that
fixed part, and ``cycles_sss_over_diffuse_sampling`` is the ratio with it taken off both.
The render runs in a child Python process (Blender writes its log to the standard output,
where ``bench --json`` prints its object, and brings its own copies of TBB, Embree and Open
Image Denoise), with the interpreter of ``$DECAYSIM_BPY_PYTHON`` if set (a separate
environment with Blender), else this one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

EXTRA = "cycles"
MITSUBA_MAX_DEPTH = 8
SKIN_ROUGHNESS = float(np.sqrt(0.3))  # the skin BSDF's GGX alpha 0.3; Blender's alpha = r^2
KEYS = (
    "cycles_diffuse_s_per_frame",
    "cycles_sss_s_per_frame",
    "cycles_sss_over_diffuse",
    "film_cost_ratio_within_cycles",
)


def skipped(reason: str) -> dict:
    """The Cycles keys null, with ``cycles_skipped`` saying why."""
    return {**{key: None for key in KEYS}, "cycles_skipped": reason}


def missing_reason(exc: BaseException) -> str:
    return (
        f"bpy cannot be imported ({type(exc).__name__}: {exc}): Cycles needs the optional "
        f"extra [{EXTRA}] (pip install 'decaysim[{EXTRA}]', Blender as a Python module)"
    )


def blender_camera_matrix(mitsuba_to_world) -> np.ndarray:
    """Blender camera (or area light) world matrix, shape (4, 4), of a Mitsuba ``look_at``
    transform (4, 4): the x and z columns negated (module docstring), scale removed."""
    matrix = np.array(mitsuba_to_world, float).reshape(4, 4)
    axes = matrix[:3, :3] / np.linalg.norm(matrix[:3, :3], axis=0)
    out = np.eye(4)
    out[:3, :3] = axes * np.array([-1.0, 1.0, -1.0])
    out[:3, 3] = matrix[:3, 3]
    return out


def blender_project(matrix, fov_x_deg: float, resolution, points) -> np.ndarray:
    """Image position (u right, v down, in [0, 1] over the frame), shape (N, 2), of world
    points (N, 3) [m] seen by a Blender camera of world ``matrix`` (4, 4; it looks along its
    local -z, +y up, +x right) with horizontal field of view ``fov_x_deg`` [deg]."""
    matrix = np.asarray(matrix, float)
    local = (np.asarray(points, float) - matrix[:3, 3]) @ matrix[:3, :3]
    depth = -local[:, 2]
    tan_x = np.tan(np.radians(fov_x_deg) / 2.0)
    aspect = resolution[0] / resolution[1]
    x = local[:, 0] / (depth * tan_x)  # [-1, 1] over the width
    y = local[:, 1] / (depth * tan_x / aspect)  # [-1, 1] over the height
    return np.stack([(x + 1.0) / 2.0, (1.0 - y) / 2.0], axis=1)


def blender_lights(emitters: dict) -> dict:
    """Blender lights of Mitsuba emitter dicts (the ``scene_lights`` of a preset, ``to_world``
    as (4, 4) arrays or ``mi.ScalarTransform4f``): ``{"areas": [{"name", "matrix" (4x4 list),
    "size_x", "size_y" [m], "color", "energy" [W]}], "world": [r, g, b] [W/(m^2 sr)]}``
    (module docstring). Raises ``ValueError`` naming an emitter that does not map."""
    areas, world = [], [0.0, 0.0, 0.0]
    for name, emitter in emitters.items():
        kind = emitter.get("type")
        if kind == "rectangle" and emitter.get("emitter", {}).get("type") == "area":
            radiance = np.asarray(emitter["emitter"]["radiance"]["value"], float)
            raw = emitter["to_world"]
            matrix = np.array(raw.matrix if hasattr(raw, "matrix") else raw, float)
            size_x, size_y = 2.0 * np.linalg.norm(matrix[:3, :2], axis=0)
            peak = float(radiance.max())
            areas.append(
                {
                    "name": name,
                    "matrix": blender_camera_matrix(matrix).tolist(),
                    "size_x": float(size_x),
                    "size_y": float(size_y),
                    "color": (radiance / max(peak, 1e-30)).tolist(),
                    "energy": float(np.pi * peak * size_x * size_y),
                }
            )
        elif kind == "constant":
            world = [float(v) for v in np.broadcast_to(emitter["radiance"]["value"], 3)]
        else:
            raise ValueError(
                f"Cycles side by side: emitter {name!r} of type {kind!r} does not map to a "
                "Blender light (allowed: rectangle area emitters and a constant)"
            )
    return {"areas": areas, "world": world}


def scene_spec(renderer, textures: dict, *, spp: int, threads: int) -> dict:
    """The JSON-able description of a :class:`~decaysim.render.scene.FrameRenderer`'s scene
    for :func:`render_in_blender` (mesh arrays apart: see :func:`bench_cycles`)."""
    from types import SimpleNamespace

    from decaysim.io.looks import subsurface_radius_m
    from decaysim.optics.skin_optics import TISSUE_INDEX
    from decaysim.render.lights import scene_lights

    body = renderer.body
    lo, hi = body.skin.vertices.min(0), body.skin.vertices.max(0)
    sensor = renderer.sensor
    to_world = np.array(sensor["to_world"].matrix, float)
    albedo = np.clip(np.asarray(renderer.appearance.albedo(textures), float), 0.0, 1.0)
    radius = subsurface_radius_m(SimpleNamespace(textures=lambda: textures), renderer.appearance)

    return {
        "camera": blender_camera_matrix(to_world).tolist(),
        "fov_x_deg": float(sensor["fov"]),
        "resolution": [int(sensor["film"]["width"]), int(sensor["film"]["height"])],
        "spp": int(spp),
        "threads": int(threads),
        "max_bounces": MITSUBA_MAX_DEPTH - 2,
        "lights": blender_lights(scene_lights("studio", lo, hi)),
        "base_color": albedo.reshape(-1, 3).mean(axis=0).tolist(),
        "subsurface_radius_m": np.asarray(radius, float).tolist(),
        "roughness": SKIN_ROUGHNESS,
        "ior": float(TISSUE_INDEX),
        "subsurface_method": "RANDOM_WALK_SKIN",
    }


def bench_cycles(
    renderer,
    textures: dict,
    *,
    spp: int,
    threads: int,
    repeats: int = 3,
    film_cost_ratio: float | None = None,
    skin_mask: np.ndarray | None = None,
    timeout_s: float = 1800.0,
) -> dict:
    """Cycles seconds per frame, diffuse and subsurface, of the benchmark's scene (module
    docstring), or the keys null with ``cycles_skipped`` saying why: ``bpy`` does not import
    (naming the extra), or the child process failed or ran past ``timeout_s`` [s].

    ``renderer``: the benchmark's :class:`~decaysim.render.scene.FrameRenderer`; ``textures``
    its frame's field textures; ``spp``, ``threads``: samples per pixel and CPU threads;
    ``film_cost_ratio``: the film path's cost over the preview's, compared with Cycles'
    subsurface over diffuse; ``skin_mask`` (H, W) bool: Mitsuba's pixels that see the skin,
    for ``cycles_mask_iou`` (intersection over union with Cycles' alpha > 1/2, a check that
    both see the same geometry from the same camera)."""
    spec = scene_spec(renderer, textures, spp=spp, threads=threads)
    spec["repeats"] = int(repeats)
    python = os.environ.get("DECAYSIM_BPY_PYTHON", sys.executable)
    with tempfile.TemporaryDirectory(prefix="decaysim-cycles-") as tmp:
        tmp = Path(tmp)
        np.savez(
            tmp / "mesh.npz",
            vertices=np.asarray(renderer.body.skin.vertices, np.float64),
            faces=np.asarray(renderer.body.skin.faces, np.int64),
        )
        (tmp / "spec.json").write_text(json.dumps(spec))
        try:  # a failed side render leaves the Mitsuba figures of the run, keys null
            run = subprocess.run(
                [python, "-m", "decaysim.analysis.benchmarks.cycles", str(tmp)],
                capture_output=True,
                text=True,
                timeout=timeout_s,
            )
        except subprocess.TimeoutExpired:
            return skipped(f"Cycles render (child {python}) ran past {timeout_s:.0f} s")
        result_file = tmp / "result.json"
        if not result_file.exists():
            tail = run.stderr.strip().splitlines()[-3:]
            return skipped(
                f"Cycles render (child {python}) exited {run.returncode} without a result: "
                + " | ".join(tail)
            )
        result = json.loads(result_file.read_text())
        if skin_mask is not None and (tmp / "alpha.npy").exists():
            cycles_mask = np.load(tmp / "alpha.npy") > 0.5
            mask = np.asarray(skin_mask, bool)
            if cycles_mask.shape == mask.shape:
                union = np.logical_or(cycles_mask, mask).sum()
                result["cycles_mask_iou"] = float(
                    np.logical_and(cycles_mask, mask).sum() / max(union, 1)
                )
    if "cycles_skipped" in result:
        return skipped(result["cycles_skipped"])
    ratio = result["cycles_sss_s_per_frame"] / result["cycles_diffuse_s_per_frame"]
    out = {
        "cycles_diffuse_s_per_frame": result["cycles_diffuse_s_per_frame"],
        "cycles_sss_s_per_frame": result["cycles_sss_s_per_frame"],
        "cycles_sss_over_diffuse": ratio,
        "film_cost_ratio_within_cycles": (
            None if film_cost_ratio is None else bool(film_cost_ratio <= ratio)
        ),
        "cycles_skipped": None,
    }
    warm = {mode: float(np.median(v)) for mode, v in result["cycles_1spp_warm_s"].items()}
    sampling = (result["cycles_sss_s_per_frame"] - warm["sss"]) / (
        result["cycles_diffuse_s_per_frame"] - warm["diffuse"]
    )
    out["cycles_sss_over_diffuse_sampling"] = float(sampling)
    out.update({k: v for k, v in result.items() if k not in out})
    out["cycles_spec"] = {k: v for k, v in spec.items() if k not in ("camera", "lights")}
    out["cycles_lights"] = spec["lights"]
    return out


# --- the child process: everything below runs where bpy imports --------------------------------


def _build_scene(bpy, spec: dict, vertices: np.ndarray, faces: np.ndarray):
    import mathutils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.use_adaptive_sampling = False
    cycles.use_denoising = False
    cycles.seed = 1
    for name in (
        "max_bounces",
        "diffuse_bounces",
        "glossy_bounces",
        "transmission_bounces",
        "transparent_max_bounces",
    ):
        setattr(cycles, name, int(spec["max_bounces"]))
    cycles.volume_bounces = 0
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(spec["threads"])
    scene.render.use_persistent_data = False  # module docstring
    scene.render.resolution_x, scene.render.resolution_y = spec["resolution"]
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = True
    cycles.pixel_filter_type = "BOX"  # one pixel wide, as Mitsuba's box filter
    cycles.filter_width = 1.0
    scene.view_settings.view_transform = "Standard"

    mesh = bpy.data.meshes.new("skin")
    mesh.from_pydata(vertices, [], faces)
    mesh.validate()
    if hasattr(mesh, "shade_smooth"):
        mesh.shade_smooth()
    else:
        mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), bool))
    skin = bpy.data.objects.new("skin", mesh)
    scene.collection.objects.link(skin)
    material = bpy.data.materials.new("skin")
    material.use_nodes = True
    principled = next(n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    principled.inputs["Base Color"].default_value = (*spec["base_color"], 1.0)
    principled.inputs["Roughness"].default_value = spec["roughness"]
    principled.inputs["IOR"].default_value = spec["ior"]
    principled.inputs["Subsurface Radius"].default_value = spec["subsurface_radius_m"]
    principled.inputs["Subsurface Scale"].default_value = 1.0
    principled.subsurface_method = spec["subsurface_method"]
    if "Subsurface IOR" in principled.inputs:  # Blender 4.x; 5.0 takes the IOR input
        principled.inputs["Subsurface IOR"].default_value = spec["ior"]
    mesh.materials.append(material)

    camera = bpy.data.cameras.new("camera")
    camera.sensor_fit = "HORIZONTAL"
    camera.angle = float(np.radians(spec["fov_x_deg"]))
    camera.clip_start = 0.01
    camera_object = bpy.data.objects.new("camera", camera)
    scene.collection.objects.link(camera_object)
    camera_object.matrix_world = mathutils.Matrix(np.asarray(spec["camera"]).tolist())  # rows
    scene.camera = camera_object

    for area in spec["lights"]["areas"]:
        light = bpy.data.lights.new(area["name"], type="AREA")
        light.shape = "RECTANGLE"
        light.size, light.size_y = area["size_x"], area["size_y"]
        light.color = area["color"]
        light.energy = area["energy"]
        light.normalize = True
        light_object = bpy.data.objects.new(area["name"], light)
        scene.collection.objects.link(light_object)
        light_object.matrix_world = mathutils.Matrix(np.asarray(area["matrix"]).tolist())
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    background = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    background.inputs["Color"].default_value = (*spec["lights"]["world"], 1.0)
    background.inputs["Strength"].default_value = 1.0
    scene.world = world
    return scene, principled, camera_object


def _child(folder: Path) -> None:
    result_file = folder / "result.json"
    try:
        import bpy
    except ImportError as exc:  # ModuleNotFoundError, or a broken install
        result_file.write_text(json.dumps({"cycles_skipped": missing_reason(exc)}))
        return
    spec = json.loads((folder / "spec.json").read_text())
    mesh = np.load(folder / "mesh.npz")
    start = time.perf_counter()
    scene, principled, camera = _build_scene(bpy, spec, mesh["vertices"], mesh["faces"])
    setup_s = time.perf_counter() - start
    from bpy_extras.object_utils import world_to_camera_view

    # Blender's own projection of the mesh's corners against the one the camera was built for
    corners = np.array([mesh["vertices"].min(0), mesh["vertices"].max(0), mesh["vertices"][0]])
    mine = blender_project(spec["camera"], spec["fov_x_deg"], spec["resolution"], corners)
    import mathutils

    theirs = np.array(
        [world_to_camera_view(scene, camera, mathutils.Vector(p))[:2] for p in corners]
    )
    theirs[:, 1] = 1.0 - theirs[:, 1]  # Blender's v points up
    weight = principled.inputs["Subsurface Weight"]

    def render(subsurface: float, spp: int, path: Path | None = None) -> float:
        weight.default_value = subsurface
        scene.cycles.samples = spp
        if path is not None:
            scene.render.filepath = str(path)
            scene.render.image_settings.file_format = "OPEN_EXR"
        start = time.perf_counter()
        bpy.ops.render.render(write_still=path is not None)
        return time.perf_counter() - start

    times = {"diffuse": [], "sss": []}
    warm = {"diffuse": [], "sss": []}
    for k in range(int(spec["repeats"])):
        for mode, subsurface in (("diffuse", 0.0), ("sss", 1.0)):
            path = folder / f"{mode}_1spp.exr" if k == 0 else None
            warm[mode].append(render(subsurface, 1, path))  # sync, BVH, shaders
            times[mode].append(render(subsurface, int(spec["spp"])))
    image = bpy.data.images.load(str(folder / "diffuse_1spp.exr"))
    pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
    image.pixels.foreach_get(pixels)
    alpha = pixels.reshape(image.size[1], image.size[0], 4)[::-1, :, 3]  # rows top down
    np.save(folder / "alpha.npy", alpha)
    result_file.write_text(
        json.dumps(
            {
                "cycles_diffuse_s_per_frame": float(np.median(times["diffuse"])),
                "cycles_sss_s_per_frame": float(np.median(times["sss"])),
                "cycles_diffuse_s_all": times["diffuse"],
                "cycles_sss_s_all": times["sss"],
                "cycles_1spp_warm_s": {m: v for m, v in warm.items()},
                "cycles_setup_s": setup_s,
                "cycles_skin_pixel_fraction": float((alpha > 0.5).mean()),
                "cycles_camera_projection_error": float(np.abs(mine - theirs).max()),
                "blender_version": bpy.app.version_string,
                "cycles_threads": int(scene.render.threads),
            }
        )
    )


if __name__ == "__main__":
    _child(Path(sys.argv[1]))
