"""``decaysim weather``: weather a user OBJ with UVs, write the atlas, the maps and a render.

The weather config is a TOML file with the weathering tables of a ``weathering`` phase's
``params`` (:mod:`decaysim.solvers.weathering.params`: ``[atlas]``, ``[transport]``,
``[surface]``, ``[tracing]``, ``[[source]]``, ``[[rule]]``, ``[schedule]``, ``[render]``) and an
``[environment]`` table: ``gravity`` [m/s^2] in the world frame, the frame of the mesh (default
(0, 0, -9.81)). The solver simulates; this module loads the files, renders and writes the images.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from decaysim.core.atlas import MaterialAtlas
from decaysim.core.backend import mitsuba
from decaysim.core.conditions import DEFAULT_GRAVITY, Conditions
from decaysim.core.config import ConfigError, Option, read_toml, validate
from decaysim.geometry.surface import SurfaceMesh, load_obj
from decaysim.io.images import write_png
from decaysim.optics.appearance.weathering import normal_map_data, weathering_maps
from decaysim.render.scene import (
    BASE_TYPES,
    framing_camera,
    load_scene,
    studio_lights,
    surface_mesh,
    weathered_bsdf,
    write_image,
)
from decaysim.solvers.weathering import WeatheringParams, WeatheringSolver, run_schedule
from decaysim.solvers.weathering.deposit import _bilinear

ENVIRONMENT_SCHEMA = {
    "gravity": Option(
        list, list(DEFAULT_GRAVITY), length=3, doc="gravity, world frame (the mesh's) [m/s^2]"
    ),
}
BASE = Option(str, choices=BASE_TYPES, doc="base material of the weathered BSDF")


def load_config(path: str | os.PathLike) -> tuple[WeatheringParams, Conditions]:
    """The weathering parameters and the conditions (gravity) of a weather config file.

    ConfigError names the file, the key path, the value and the allowed range.
    """
    data = read_toml(path)
    try:
        environment = validate(data.pop("environment", {}), ENVIRONMENT_SCHEMA, "environment")
        params = WeatheringParams.from_dict(data)
        if "base" in params.render:
            BASE.check(params.render["base"], "render.base")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return params, Conditions(gravity_world=np.asarray(environment["gravity"]))


def _load_colour_map(path: str, resolution: int) -> np.ndarray:
    """(R, R, 3) linear RGB of an image file, resampled to the atlas resolution (row 0 = top)."""
    mi = mitsuba()
    if not os.path.exists(path):
        raise FileNotFoundError(f"texture {path!r} does not exist")
    try:
        bitmap = mi.Bitmap(path)
    except RuntimeError as exc:
        raise ValueError(f"--texture {path}: not a readable image ({exc})") from None
    bitmap = bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
    image = np.asarray(bitmap, dtype=np.float64).reshape(bitmap.height(), bitmap.width(), 3)
    t = (np.arange(resolution) + 0.5) / resolution
    u, v = (a.ravel() for a in np.meshgrid(t, t))
    stack = np.moveaxis(image, 2, 0)
    return np.stack([_bilinear(stack, np.full(u.size, c), u, v) for c in range(3)], 1).reshape(
        resolution, resolution, 3
    )


def weather_mesh(mesh_path, texture_path, config_path, out_dir) -> dict:
    """Weather a user OBJ with UVs (``decaysim weather --mesh X.obj [--texture Y.png] --config
    Z.toml``).

    Runs ``[schedule].passes`` (default 4) tracing passes with the ageing rules over
    ``[schedule].dt`` [s] (default 3600) after each, under the ``[environment]`` gravity, then
    writes to ``out_dir``: ``atlas.npz`` (channel -> density [kg/m^2]), the maps of
    :func:`write_maps` and a small render ``render.png`` with the
    ``weathered`` BSDF (``[render].base``: default ``dielectric`` with a texture, else
    ``metal``). Returns a summary with the paths.
    """
    params, conditions = load_config(config_path)
    render = params.render
    base = render.get("base", "dielectric" if texture_path else "metal")
    surface = load_obj(mesh_path)
    solver = WeatheringSolver(surface, params=params)
    colour = (  # read before the simulation: a bad image is refused before any work
        None
        if texture_path is None
        else _load_colour_map(os.fspath(texture_path), solver.atlas.resolution)
    )
    solver.set_conditions(conditions)
    stats = run_schedule(solver, params.passes, params.dt)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atlas = solver.atlas
    np.savez_compressed(out / "atlas.npz", **atlas.to_dict())
    paths, _ = render_weathered(surface, atlas, render, out, colour, base)
    return {
        "atlas": str(out / "atlas.npz"),
        **paths,
        "passes": params.passes,
        "segments": int(sum(s.segments for s in stats)),
        "deposits": int(sum(s.deposits for s in stats)),
        "totals": dict(zip(atlas.channels, atlas.totals().tolist())),
    }


def write_maps(maps: dict[str, np.ndarray], out) -> dict[str, str]:
    """Write :func:`~decaysim.optics.appearance.weathering.weathering_maps` output as PNGs into
    ``out``; returns their paths by name.

    ``weathered_colour.png``: the albedo, a colour (sRGB-encoded, 8 bit). ``normal_map.png``:
    tangent-space normals as data in the OpenGL convention (green up, +v;
    :func:`~decaysim.optics.appearance.weathering.normal_map_data`), 8 bit, no transfer
    function (read it as non-colour data). ``coverage.png``: the deposit coverage [1] as linear
    16-bit grey data.
    """
    mi = mitsuba()
    colour = mi.TensorXf(np.ascontiguousarray(maps["albedo"], dtype=np.float32))
    paths = {"weathered_colour": write_image(colour, os.path.join(out, "weathered_colour.png"))}
    paths["normal_map"] = write_png(
        os.path.join(out, "normal_map.png"), normal_map_data(maps["normal"])
    )
    paths["coverage"] = write_png(os.path.join(out, "coverage.png"), maps["coverage"], bits=16)
    return {name: str(path) for name, path in paths.items()}


def render_weathered(
    surface: SurfaceMesh, atlas: MaterialAtlas, render: dict, out, colour=None, base: str = "metal"
) -> tuple[dict, np.ndarray]:
    """Write the maps (:func:`write_maps`) and a small render of ``surface`` to ``out``.

    Returns (paths by name, the rendered (H, W, 3) linear image).
    """
    mi = mitsuba()
    maps = weathering_maps(atlas, render, colour)
    paths = write_maps(maps, out)
    lo, hi = surface.vertices.min(0), surface.vertices.max(0)
    size = (int(render.get("width", 160)), int(render.get("height_px", 160)))
    bsdf = weathered_bsdf(
        maps, base=base, base_colour=colour, roughness=float(render.get("roughness", 0.3))
    )
    shape = surface_mesh(surface, bsdf=bsdf, name="surface")
    scene = load_scene(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 4},
            "sensor": framing_camera(lo, hi, resolution=size, spp=int(render.get("spp", 16))),
            **studio_lights(lo, hi),
            "surface": shape,
        }
    )
    image = mi.render(scene)
    paths["render"] = str(write_image(image, os.path.join(out, "render.png")))
    return paths, np.asarray(image)
