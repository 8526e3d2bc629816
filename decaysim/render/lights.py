"""Light of the renders: the ``studio``, ``overcast`` and ``backlit`` presets and HDRI
environment maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from decaysim.core.backend import mitsuba

LIGHT_PRESETS = ("studio", "overcast", "backlit")


def _z_up():
    """Mitsuba's envmap has +y up: turn it so that the zenith is the body frame's +z."""
    return mitsuba().ScalarTransform4f().rotate([1, 0, 0], 90)


def overcast_sky(resolution: int = 64) -> dict:
    """An environment map of the CIE standard overcast sky, ``L(theta) = L_z (1 + 2 cos theta)/3``
    (Moon & Spencer 1942) over a dark ground, z up; total scale as a bright overcast day."""
    mi = mitsuba()
    height, width = resolution, 2 * resolution
    theta = (np.arange(height) + 0.5) / height * np.pi  # 0 at the zenith
    cos = np.cos(theta)
    radiance = np.where(cos > 0, (1 + 2 * cos) / 3, 0.05)[:, None] * np.ones((1, width))
    image = np.repeat(radiance[..., None], 3, axis=2).astype(np.float32)
    return {"type": "envmap", "bitmap": mi.Bitmap(image), "scale": 1.0, "to_world": _z_up()}


def environment_map(path, *, scale: float = 1.0) -> dict:
    """An HDRI environment (equirectangular EXR/HDR/PNG, linear for EXR/HDR) with its zenith on
    +z. Raises ``ValueError`` naming ``--envmap`` and the file when it is missing or not an
    image, or ``scale`` is not positive."""
    mi = mitsuba()
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--envmap {path}: no such file")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--envmap-scale = {scale!r}: allowed: > 0")
    try:
        bitmap = mi.Bitmap(str(path))
    except RuntimeError as exc:
        reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"--envmap {path}: not an image Mitsuba reads ({reason})") from None
    width, height = bitmap.size()
    if width < 2 or height < 1:
        raise ValueError(f"--envmap {path}: {width}x{height} pixels is no environment map")
    return {"type": "envmap", "filename": str(path), "scale": float(scale), "to_world": _z_up()}


def scene_lights(preset: str, bbox_min, bbox_max, *, envmap=None) -> dict:
    """Emitters of a light preset (``studio``, ``overcast`` or ``backlit``) for a scene of that
    size, or only the environment map at ``envmap`` (a path) when given."""
    if envmap is not None:
        return {"sky": environment_map(envmap)}
    if preset == "studio":
        return studio_lights(bbox_min, bbox_max)
    if preset == "overcast":
        return {"sky": overcast_sky()}
    if preset == "backlit":
        return backlit_lights(bbox_min, bbox_max)
    raise ValueError(f"light preset {preset!r}; allowed: {', '.join(LIGHT_PRESETS)}")


def studio_lights(bbox_min, bbox_max) -> dict:
    """Key, fill, rim and ambient light scaled to the scene size.

    The rim stands behind the body and high (59 deg above the horizon, at the key's distance):
    at 32 deg (the earlier (-0.5, 1.5, 1.0)) it lay at the mirror direction of the usual views
    (``default``, the demo's: 25-31 deg up from the front) about an upward-facing plane, so
    the coat of the demo arm's flat back of the hand mirrored it into the camera as a lighter
    rectangle (13 % above the forearm's luminance beside it; 4 % at this height)."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    size = float(np.linalg.norm(bbox_max - bbox_min))
    mi = mitsuba()

    def area(offset, power):
        position = centre + size * np.asarray(offset)
        return {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f()
            .look_at(origin=position.tolist(), target=centre.tolist(), up=[0, 0, 1])
            .scale([0.4 * size] * 3),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [power] * 3}},
        }

    return {
        "key": area((0.8, -1.2, 1.6), 14.0),
        "fill": area((-1.6, -1.0, 0.3), 4.0),
        "rim": area((-0.3, 0.9, 1.6), 6.0),
        "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [0.05] * 3}},
    }


BACKLIT_RADIANCE = 6000.0
"""Radiance [W/(m^2 sr)] of the ``backlit`` preset's light table."""


def backlit_lights(
    bbox_min, bbox_max, radiance: float = BACKLIT_RADIANCE, fill: float = 0.3
) -> dict:
    """A light table: a bright emitting rectangle below the body (facing +z, 1.5 times the
    scene's diagonal wide) and a uniform fill from the sky, for views from above that show the
    light crossing thin parts (fingers, ears). ``radiance`` [W/(m^2 sr)] of the table: the film
    path lets about 1e-4 of it through a 15 mm finger in red (skin | flesh | skin, checked
    against adding-doubling), so the frame is exposed for the glow (about 0.6 at 6000; at 300
    it rendered near black once the flesh had its real absorption) and the table, a light
    source, lies far beyond white; ``fill`` [W/(m^2 sr)] of the sky, so that the side facing
    the camera reads in reflected light (about 0.1 at the skin's albedo) instead of a black
    silhouette."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    size = float(np.linalg.norm(bbox_max - bbox_min))
    mi = mitsuba()
    below = [float(centre[0]), float(centre[1]), float(bbox_min[2] - 0.25 * size)]
    return {
        "table": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().translate(below).scale([0.75 * size] * 3),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [radiance] * 3}},
        },
        "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [float(fill)] * 3}},
    }
