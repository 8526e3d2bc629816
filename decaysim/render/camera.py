"""Cameras of the renders: framing, named views, position/target, depth of field, turntables.

A :class:`Camera` says where the camera is in the body's rest frame (z up, metres): a named view
(:data:`VIEWS`, or ``dependent``: from the side gravity pulls toward, where livor pools) framed so
that the body fills the frame, or an explicit ``position`` looking at ``target`` (default: the
body's centre). ``fov`` is the horizontal field of view; an ``aperture`` radius > 0 makes it a
thin lens focused at ``focus`` (default: the distance to the target). A turntable orbits the
camera about the vertical axis through the target. The scenario's ``[camera]`` block and the
``render`` options (``--camera``, ``--camera-position``, ``--camera-target``, ``--fov``,
``--aperture``, ``--focus``, ``--turntable``) fill it; bad values are errors naming the key.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from decaysim.core.backend import mitsuba

# Named views: direction from the body to the camera, rest frame (z up).
VIEWS = {
    "default": (0.35, -1.0, 0.45),
    "front": (0.0, -1.0, 0.0),
    "back": (0.0, 1.0, 0.0),
    "side": (1.0, 0.0, 0.0),
    "left": (-1.0, 0.0, 0.0),
    "top": (0.0, 0.0, 1.0),
    "bottom": (0.0, 0.0, -1.0),
}
DEPENDENT = "dependent"  # the view from the side gravity pulls toward
NEAR_CLIP = 0.01
"""Distance [m] of the near clipping plane (Mitsuba's default): camera rays start on it, so the
ray distances that Mitsuba's ``depth`` AOVs report are counted from there, not from the eye."""


def _up_for(back: np.ndarray) -> np.ndarray:
    """World z, or y where the view looks (nearly) straight up or down."""
    return np.array([0.0, 1.0, 0.0]) if abs(back[2]) > 0.99 else np.array([0.0, 0.0, 1.0])


def _film(resolution, spp: int) -> tuple[dict, dict]:
    film = {
        "type": "hdrfilm",
        "width": int(resolution[0]),
        "height": int(resolution[1]),
        "rfilter": {"type": "box"},
        "pixel_format": "rgb",
    }
    return film, {"type": "independent", "sample_count": int(spp)}


def framing_camera(
    bbox_min,
    bbox_max,
    *,
    resolution=(640, 480),
    spp=64,
    direction=(0.35, -1.0, 0.45),
    fov=30.0,
    margin=1.08,
) -> dict:
    """A perspective sensor looking at the box centre from ``direction`` (z up; y up for views
    straight from above or below), placed so that the box's projection fills the frame
    (``margin`` > 1 leaves a border); ``fov`` [deg] is horizontal. The box pixel filter puts
    each sample into exactly one pixel, so a render is bitwise reproducible for a given seed (a
    wider filter splats with parallel atomics). Scenes are loaded through
    :func:`decaysim.render.scene.load_scene` for the same reason."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    origin = centre + framing_distance(bbox_min, bbox_max, direction, fov, resolution, margin) * (
        np.asarray(direction, float) / np.linalg.norm(direction)
    )
    return _look_at(origin, centre, fov=fov, resolution=resolution, spp=spp)


def framing_distance(bbox_min, bbox_max, direction, fov, resolution, margin=1.08) -> float:
    """Distance [m] from the box centre along ``direction`` at which the box fills the frame."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    back = np.asarray(direction, float) / np.linalg.norm(direction)
    right = np.cross(_up_for(back), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    corners = np.array(np.meshgrid(*zip(bbox_min, bbox_max), indexing="ij")).reshape(3, -1).T
    corners = corners - centre
    aspect = resolution[0] / resolution[1]
    tan_x = np.tan(np.radians(fov) / 2)
    half_width, half_height = np.abs(corners @ right).max(), np.abs(corners @ up).max()
    depth = np.abs(corners @ back).max()
    return float(margin * max(half_width / tan_x, half_height * aspect / tan_x) + depth)


def _look_at(origin, target, *, fov, resolution, spp, aperture=0.0, focus=None) -> dict:
    origin, target = np.asarray(origin, float), np.asarray(target, float)
    film, sampler = _film(resolution, spp)
    sensor = {
        "type": "perspective",
        "fov": float(fov),
        "fov_axis": "x",
        "near_clip": NEAR_CLIP,
        "to_world": look_at(origin, target),
        "film": film,
        "sampler": sampler,
    }
    if aperture > 0:
        sensor["type"] = "thinlens"
        sensor["aperture_radius"] = float(aperture)
        sensor["focus_distance"] = float(focus or np.linalg.norm(target - origin))
    return sensor


def look_at(origin, target):
    """``mi.ScalarTransform4f`` of a camera at ``origin`` looking at ``target`` [m]."""
    mi = mitsuba()
    origin, target = np.asarray(origin, float), np.asarray(target, float)
    up = _up_for((origin - target) / np.linalg.norm(origin - target))
    return mi.ScalarTransform4f().look_at(
        origin=origin.tolist(), target=target.tolist(), up=up.tolist()
    )


def _vector(key: str, value) -> tuple[float, float, float] | None:
    if value is None:
        return None
    array = np.asarray(value, float)
    if array.shape != (3,) or not np.isfinite(array).all():
        raise ValueError(f"camera {key} = {value!r}: allowed: three finite numbers [m]")
    return tuple(float(v) for v in array)


@dataclasses.dataclass(frozen=True)
class Camera:
    """Where a render looks from (module docstring).

    Attributes:
        view: a name of :data:`VIEWS` or ``dependent``; ignored when ``position`` is given.
        position: camera position [m], rest frame, or None (framed from ``view``).
        target: point looked at [m], or None (the body's bounding-box centre).
        fov: horizontal field of view [deg], in (0, 180).
        aperture: thin-lens aperture radius [m], >= 0 (0: pinhole).
        focus: focus distance [m] > 0, or None (the distance to the target).
        turntable: frames of a full orbit about the vertical through the target, 0: none.
    """

    view: str = "default"
    position: tuple | None = None
    target: tuple | None = None
    fov: float = 30.0
    aperture: float = 0.0
    focus: float | None = None
    turntable: int = 0

    def __post_init__(self):
        if self.view not in VIEWS and self.view != DEPENDENT:
            allowed = ", ".join([*VIEWS, DEPENDENT])
            raise ValueError(f"camera view = {self.view!r}; allowed: {allowed}")
        object.__setattr__(self, "position", _vector("position", self.position))
        object.__setattr__(self, "target", _vector("target", self.target))
        if not (0.0 < float(self.fov) < 180.0):
            raise ValueError(f"camera fov = {self.fov!r} [deg]: allowed: (0, 180)")
        if not (np.isfinite(self.aperture) and self.aperture >= 0.0):
            raise ValueError(f"camera aperture = {self.aperture!r} [m]: allowed: >= 0")
        if self.focus is not None and not (np.isfinite(self.focus) and self.focus > 0.0):
            raise ValueError(f"camera focus = {self.focus!r} [m]: allowed: > 0")
        if int(self.turntable) != self.turntable or not (0 <= self.turntable <= 3600):
            raise ValueError(f"camera turntable = {self.turntable!r}: allowed: 0-3600 frames")
        if self.position is not None and self.target is not None:
            if np.allclose(self.position, self.target):
                raise ValueError("camera position and target coincide: no view direction")

    def direction(self, gravity=None) -> np.ndarray:
        """Unit direction from the body to the camera of a named view; ``gravity`` [m/s^2] in
        the rest frame is needed for ``dependent``."""
        if self.view != DEPENDENT:
            d = np.asarray(VIEWS[self.view], float)
        elif gravity is None or not np.any(gravity):
            raise ValueError("camera view = 'dependent' needs the run's gravity (its scenario)")
        else:
            d = np.asarray(gravity, float)
        return d / np.linalg.norm(d)

    def origin_target(self, bbox_min, bbox_max, *, resolution, gravity=None):
        """Camera position and target [m] for a body in this box."""
        lo, hi = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
        target = np.asarray(self.target if self.target is not None else 0.5 * (lo + hi))
        if self.position is not None:
            return np.asarray(self.position), target
        direction = self.direction(gravity)
        distance = framing_distance(lo, hi, direction, self.fov, resolution)
        return target + distance * direction, target

    def sensor(self, bbox_min, bbox_max, *, resolution, spp, gravity=None) -> dict:
        """The Mitsuba sensor dict (``perspective``, ``thinlens`` with an aperture)."""
        origin, target = self.origin_target(
            bbox_min, bbox_max, resolution=resolution, gravity=gravity
        )
        return _look_at(
            origin,
            target,
            fov=self.fov,
            resolution=resolution,
            spp=spp,
            aperture=self.aperture,
            focus=self.focus,
        )

    def orbit(self, origin, target, k: int) -> np.ndarray:
        """Camera position [m] of turntable frame ``k``: ``origin`` turned by ``k/turntable``
        of a full turn about the vertical (z) through ``target``."""
        angle = 2.0 * np.pi * k / max(int(self.turntable), 1)
        c, s = np.cos(angle), np.sin(angle)
        offset = np.asarray(origin, float) - np.asarray(target, float)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return np.asarray(target, float) + turn @ offset


def check_outside(camera_position, surface) -> None:
    """Raise ``ValueError`` when ``camera_position`` [m] lies inside the closed ``surface``
    (generalised winding number > 1/2, Jacobson et al. 2013, libigl)."""
    import igl

    point = np.asarray(camera_position, float)[None, :]
    winding = float(
        igl.winding_number(
            np.asarray(surface.vertices, float), np.asarray(surface.faces, np.int64), point
        )[0]
    )
    if winding > 0.5:
        raise ValueError(
            f"camera position {np.round(point[0], 4).tolist()} [m] is inside the body "
            f"{surface.name!r}: move it out (or use a named view)"
        )


def camera_depths(sensor: dict, ray_distance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar depth and distance along the ray [m] from the eye, shapes (H, W), of the ray
    distances ``ray_distance`` [m], shape (H, W), that Mitsuba reports for a
    :func:`framing_camera` / :meth:`Camera.sensor` dict (``fov`` horizontal): counted from
    the near plane (:data:`NEAR_CLIP`); 0 stays 0 (nothing hit).

    Planar depth is the distance along the camera axis: the distance along the pixel-centre
    ray times the cosine of its angle to the axis. For a thin lens the rays through one pixel
    leave from points of the lens plane, which is normal to the axis, so the same relation
    holds up to the spread of their directions over the pixel (relative error about
    ``(aperture / focus)^2 / 2``).
    """
    film = sensor["film"]
    width, height = int(film["width"]), int(film["height"])
    tan_x = np.tan(np.radians(float(sensor["fov"])) / 2.0)
    x = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_x
    y = (2.0 * (np.arange(height) + 0.5) / height - 1.0) * tan_x * height / width
    cosine = 1.0 / np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)
    near = float(sensor.get("near_clip", NEAR_CLIP))
    hit = ray_distance > 0
    along = np.where(hit, ray_distance + near / cosine, 0.0)
    return along * cosine, along
