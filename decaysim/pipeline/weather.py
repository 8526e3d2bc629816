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
from decaysim.optics.appearance.weathering import weathering_maps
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
    bitmap = mi.Bitmap(path).convert(
        mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False
    )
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
    writes to ``out_dir``: ``atlas.npz`` (channel -> density [kg/m^2]), ``weathered_colour.png``,
    ``normal_map.png``, ``coverage.png`` and a small render ``render.png`` with the
    ``weathered`` BSDF (``[render].base``: default ``dielectric`` with a texture, else
    ``metal``). Returns a summary with the paths.
    """
    params, conditions = load_config(config_path)
    render = params.render
    base = render.get("base", "dielectric" if texture_path else "metal")
    surface = load_obj(mesh_path)
    solver = WeatheringSolver(surface, params=params)
    solver.set_conditions(conditions)
    stats = run_schedule(solver, params.passes, params.dt)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atlas = solver.atlas
    np.savez_compressed(out / "atlas.npz", **atlas.to_dict())
    colour = (
        None
        if texture_path is None
        else _load_colour_map(os.fspath(texture_path), atlas.resolution)
    )
    paths, _ = render_weathered(surface, atlas, render, out, colour, base)
    return {
        "atlas": str(out / "atlas.npz"),
        **paths,
        "passes": params.passes,
        "segments": int(sum(s.segments for s in stats)),
        "deposits": int(sum(s.deposits for s in stats)),
        "totals": dict(zip(atlas.channels, atlas.totals().tolist())),
    }


def render_weathered(
    surface: SurfaceMesh, atlas: MaterialAtlas, render: dict, out, colour=None, base: str = "metal"
) -> tuple[dict, np.ndarray]:
    """Write the weathered colour/normal/coverage maps and a small render of ``surface`` to ``out``.

    Returns (paths by name, the rendered (H, W, 3) linear image).
    """
    mi = mitsuba()
    maps = weathering_maps(atlas, render, colour)
    paths = {}
    for name, image in (
        ("weathered_colour", maps["albedo"]),
        ("normal_map", 0.5 * maps["normal"] + 0.5),
        ("coverage", np.repeat(maps["coverage"][..., None], 3, axis=2)),
    ):
        paths[name] = str(
            write_image(
                mi.TensorXf(np.ascontiguousarray(image, dtype=np.float32)),
                os.path.join(out, f"{name}.png"),
            )
        )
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
