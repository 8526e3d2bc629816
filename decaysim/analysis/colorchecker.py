"""ColorChecker validation of the spectral render pipeline (issue 4, DESIGN section 4).

The 24 patches of the ColorChecker (N. Ohta's measured reflectance spectra, 380-780 nm at 5 nm,
as shipped by colour-science: ``colour.SDS_COLOURCHECKERS['ColorChecker N Ohta']``) are rendered
as Lambertian plates in ``llvm_ad_spectral``: Mitsuba ``regular`` reflectance spectra, a uniform
D65 environment (``constant`` emitter with a ``d65`` radiance), an orthographic camera looking
straight down and the ``direct`` integrator. The film converts each spectral sample to linear
sRGB with Mitsuba's CIE 1931 tables; each patch's mean over its interior pixels goes to CIE
L*a*b* (D65 white). The reference Lab comes from the same spectra integrated by colour-science
(``colour.sd_to_XYZ``, CIE 1931 2-degree observer, D65), independently of Mitsuba's wavelength
sampling and colour tables. Difference: CIEDE2000 (Sharma, Wu, Dalal 2005). JND ~ 1 dE00.
"""

from __future__ import annotations

import numpy as np

from decaysim.core.backend import mitsuba
from decaysim.optics.colour import delta_e00, linear_srgb_to_lab

CHECKER = "ColorChecker N Ohta"
GRID = (6, 4)  # patches per row, rows [1]
PATCH_PIXELS = 16  # film pixels per patch edge [px]
MARGIN_PIXELS = 3  # pixels left out at each patch edge when averaging [px]


def render_plates(
    bsdfs: list[dict], *, spp: int = 64, patch_pixels: int = PATCH_PIXELS, seed: int = 0
) -> np.ndarray:
    """Mean linear sRGB [1] (N, 3) of N <= 24 flat plates with BSDF dicts ``bsdfs`` under D65.

    Uses the active Mitsuba variant (set it with :func:`decaysim.core.backend.mitsuba` first).
    Plates are unit squares [scene units] facing the camera in a 6 x 4 grid, lit by a uniform
    environment of unit D65 radiance (a white Lambertian plate renders as ``(1, 1, 1)``).
    ``spp`` [samples/pixel]; pixels within :data:`MARGIN_PIXELS` of a patch edge are skipped.
    """
    import mitsuba as mi

    cols, rows = GRID
    if len(bsdfs) > cols * rows:
        raise ValueError(f"at most {cols * rows} plates, got {len(bsdfs)}")
    scene = {
        "type": "scene",
        "integrator": {"type": "direct"},
        "light": {
            "type": "constant",
            "radiance": {"type": "d65"}
            if mi.is_spectral
            else {"type": "rgb", "value": [1.0, 1.0, 1.0]},
        },
        "sensor": {
            "type": "orthographic",
            "to_world": mi.ScalarTransform4f().look_at(
                origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]
            )
            # the orthographic view spans x in [-1, 1], y by the film aspect ratio
            @ mi.ScalarTransform4f().scale([cols / 2, cols / 2, 1]),
            "film": {
                "type": "hdrfilm",
                "width": cols * patch_pixels,
                "height": rows * patch_pixels,
                "rfilter": {"type": "box"},
            },
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
        },
    }
    for k, bsdf in enumerate(bsdfs):
        row, col = divmod(k, cols)
        centre = [col + 0.5 - cols / 2, rows / 2 - row - 0.5, 0.0]
        scene[f"plate{k:02d}"] = {
            "type": "rectangle",
            "bsdf": bsdf,
            "to_world": mi.ScalarTransform4f().translate(centre)
            @ mi.ScalarTransform4f().scale(0.5),
        }
    image = np.array(mi.render(mi.load_dict(scene)))[..., :3]
    # Seen from +z with up = +y: image row 0 is the top row (+y), column 0 the left (-x).
    tiles = image.reshape(rows, patch_pixels, cols, patch_pixels, 3)
    inner = tiles[
        :,
        MARGIN_PIXELS : patch_pixels - MARGIN_PIXELS,
        :,
        MARGIN_PIXELS : patch_pixels - MARGIN_PIXELS,
    ]
    return inner.mean(axis=(1, 3)).reshape(cols * rows, 3)[: len(bsdfs)]


def reference_lab() -> tuple[list[str], np.ndarray]:
    """Patch names and reference L*a*b* [1] (24, 3) of the Ohta spectra under D65
    (colour-science)."""
    import colour

    sds = colour.SDS_COLOURCHECKERS[CHECKER]
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    d65 = colour.SDS_ILLUMINANTS["D65"]
    white = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    xyz = np.array([colour.sd_to_XYZ(sd, cmfs, d65) / 100.0 for sd in sds.values()])
    return list(sds), colour.XYZ_to_Lab(xyz, white)


def validate_colorchecker(spp: int = 64, patch_pixels: int = PATCH_PIXELS) -> dict:
    """Render the 24 patches in ``llvm_ad_spectral`` and compare with the reference Lab.

    Returns ``mean_de00``, ``max_de00`` [dE00] and ``patches`` (name -> dE00). The previously
    active Mitsuba variant is restored afterwards.
    """
    import colour
    import mitsuba as mi

    previous = mi.variant()
    mitsuba("llvm_ad_spectral")
    try:
        sds = colour.SDS_COLOURCHECKERS[CHECKER]
        bsdfs = [
            {
                "type": "diffuse",
                "reflectance": {
                    "type": "regular",
                    "wavelength_min": float(sd.shape.start),
                    "wavelength_max": float(sd.shape.end),
                    "values": ", ".join(f"{v:.6f}" for v in sd.values),
                },
            }
            for sd in sds.values()
        ]
        rgb = render_plates(bsdfs, spp=spp, patch_pixels=patch_pixels)
    finally:
        if previous is not None:
            mitsuba(previous)
    names, lab_ref = reference_lab()
    de = delta_e00(linear_srgb_to_lab(rgb), lab_ref)
    return {
        "mean_de00": float(de.mean()),
        "max_de00": float(de.max()),
        "patches": dict(zip(names, map(float, de))),
    }
