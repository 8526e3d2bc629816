"""The film path (``skin_subsurface`` integrator): energy against adding-doubling, and soft livor
edges against the preview BSDF as the control."""

import numpy as np
import pytest

from decaysim.core.backend import mitsuba
from decaysim.optics.appearance.medium import burley_scaling
from decaysim.optics.appearance.skin import base_albedo, subsurface_albedo
from decaysim.optics.skin_optics import TISSUE_INDEX, SkinState, fresnel, skin_layers

WAVELENGTHS = np.array([650.0, 550.0, 450.0])  # one per RGB channel [nm]
STATES = {
    "pale": SkinState(),
    "pooled livor": SkinState(blood_fraction=0.12, oxygen_saturation=0.3),
    "dried": SkinState(water_fraction=0.2, blood_fraction=0.04),
}


def _radius_mm(state: SkinState) -> np.ndarray:
    """Burley d [mm] at :data:`WAVELENGTHS` (the formula of ``subsurface_radius``, per line)."""
    dermis = skin_layers(state, WAVELENGTHS)[1]
    mu_a, mu_sr = dermis.mu_a, dermis.mu_s * (1 - dermis.g)
    total = base_albedo(state, WAVELENGTHS) * (1 - fresnel(1.0, 1.0, TISSUE_INDEX))
    return 10.0 / np.sqrt(3 * mu_a * (mu_a + mu_sr)) / burley_scaling(total)


def _texture(mi, image, filter_type="bilinear"):
    image = np.ascontiguousarray(np.atleast_3d(image), dtype=np.float32)
    return {"type": "bitmap", "bitmap": mi.Bitmap(image), "raw": True, "filter_type": filter_type}


def _plane_scene(mi, albedo, radius, *, film, width=16, height=16, extent=0.005, spp=256):
    """A 0.4 m skin plane (normal +z) under a uniform white sky, orthographic view from above
    over ``extent`` [m] (half width); ``albedo``/``radius`` are textures across the plane."""
    if film:
        integrator = {"type": "skin_subsurface", "albedo": albedo, "radius": radius}
        bsdf = {"type": "skin", "diffuse": False}
    else:
        integrator = {"type": "path", "max_depth": 8}
        bsdf = {"type": "skin", "albedo": albedo}
    aspect = height / width
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": integrator,
            "sensor": {
                "type": "orthographic",
                "to_world": mi.ScalarTransform4f()
                .look_at(origin=[0, 0, 1], target=[0, 0, 0], up=[0, 1, 0])
                .scale([extent, extent * aspect, 1]),
                "film": {
                    "type": "hdrfilm",
                    "width": width,
                    "height": height,
                    "rfilter": {"type": "box"},
                },
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "skin": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().scale(0.2),
                "bsdf": bsdf,
            },
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        },
    )


@pytest.mark.parametrize("name", list(STATES))
def test_film_slab_reflects_the_adding_doubling_albedo(name):
    """Seen along the normal under a uniform sky, the film path's light from below the coat
    (render minus the same render with a black base) equals adding-doubling's diffuse
    reflectance at 650, 550 and 450 nm (one per channel) within 0.005."""
    mi = mitsuba("llvm_ad_rgb")
    state = STATES[name]
    radius = {"type": "rgb", "value": [float(v) for v in _radius_mm(state)]}
    albedo = base_albedo(state, WAVELENGTHS)
    images = [
        np.asarray(
            mi.render(
                _plane_scene(
                    mi, {"type": "rgb", "value": [float(v) for v in a]}, radius, film=True
                ),
                seed=3,
            )
        )[..., :3]
        for a in (albedo, np.zeros(3))
    ]
    below = (images[0] - images[1]).mean((0, 1))
    expected = subsurface_albedo(state, WAVELENGTHS)
    assert np.abs(below - expected).max() <= 0.005, (below, expected)


def _edge_width_mm(profile, mm_per_pixel):
    """10-90 % width [mm] of a monotone step profile (pixels across the edge)."""
    lo, hi = profile[:4].mean(), profile[-4:].mean()
    level = (profile - lo) / (hi - lo)
    level = np.maximum.accumulate(level) if hi > lo else level
    x = np.arange(len(profile)) * mm_per_pixel
    return float(np.interp(0.9, level, x) - np.interp(0.1, level, x))


def test_livor_edge_is_soft_with_film_and_sharp_in_preview():
    """A step from pale to pooled blood across the patch: the film path's edge (green, where
    blood absorbs) is at least 1 mm wide (10-90 %), the preview BSDF's within two pixels."""
    mi = mitsuba("llvm_ad_rgb")
    from decaysim.optics.appearance.medium import subsurface_radius
    from decaysim.optics.appearance.skin import SkinAppearance

    appearance = SkinAppearance()
    textures = {"haemoglobin_saturation": np.array([[0.45, 1.0]])}  # pale | livor
    albedo = _texture(mi, np.clip(appearance.albedo(textures), 0, 1), "nearest")
    radius = _texture(mi, subsurface_radius(appearance, textures), "nearest")
    width, extent = 96, 0.004  # 8 mm across the edge at x = 0
    mm_per_pixel = 2 * extent * 1000 / width
    widths = {}
    for film in (True, False):
        scene = _plane_scene(
            mi, albedo, radius, film=film, width=width, height=4, extent=extent, spp=512
        )
        image = np.asarray(mi.render(scene, seed=5))[..., :3]
        green = image[..., 1].mean(0)
        widths[film] = _edge_width_mm(-green, mm_per_pixel)  # darker on the livor side
    assert widths[True] >= 1.0, widths
    assert widths[False] <= 2 * mm_per_pixel, widths
