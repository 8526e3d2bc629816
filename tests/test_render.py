"""The skin in Mitsuba: it loads, renders non-black, and its UVs match the texture operator."""

import numpy as np

from decaysim.core.backend import mitsuba
from decaysim.render.scene import body_scene, surface_mesh, write_image


def test_skin_renders_non_black(arm_body, tmp_path):
    mi = mitsuba()
    scene = body_scene(arm_body, resolution=(96, 72), spp=8)
    image = np.asarray(mi.render(scene))
    assert image.shape == (72, 96, 3) and np.isfinite(image).all()
    # Pixels that see the skin (depth hit) are lit; the skin covers a good part of the frame.
    sensor = scene.sensors()[0]
    rays, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(0.5, 0.5), mi.Point2f(0.5, 0.5))
    assert bool(scene.ray_intersect(rays).is_valid()[0])
    assert image.mean() > 0.02
    write_image(image, tmp_path / "arm.exr")
    write_image(image, tmp_path / "arm.png")
    import OpenEXR

    with OpenEXR.File(str(tmp_path / "arm.exr")) as exr:
        channels = exr.channels()
        stored = (
            np.stack([channels[c].pixels for c in ("R", "G", "B")], -1)
            if "R" in channels
            else channels["RGB"].pixels
        )
    assert np.allclose(stored, image, atol=1e-3)


def test_mitsuba_texture_lookup_matches_texture_operator(arm_body):
    """A texture made by our operator, looked up by Mitsuba at ray hits, gives the field there."""
    mi = mitsuba()
    resolution = 512
    operator = arm_body.texture_operator(resolution)
    slope = np.array([3.0, -2.0, 5.0])
    field = arm_body.skin.vertices @ slope
    image = operator.apply(field).astype(np.float32)
    texture = mi.load_dict(
        {
            "type": "bitmap",
            "bitmap": mi.Bitmap(image[..., None]),
            "raw": True,
            "filter_type": "bilinear",
        }
    )
    scene = mi.load_dict({"type": "scene", "skin": surface_mesh(arm_body.skin)})
    # Rays from outside toward random skin vertices.
    rng = np.random.default_rng(4)
    target = arm_body.skin.vertices[rng.choice(len(arm_body.skin.vertices), 500, replace=False)]
    centre = arm_body.skin.vertices.mean(0)
    normal_guess = target - centre
    normal_guess /= np.linalg.norm(normal_guess, axis=1, keepdims=True)
    origin = target + 0.5 * normal_guess
    rays = mi.Ray3f(
        mi.Point3f(*origin.T.astype(np.float32)), mi.Vector3f(*(-normal_guess).T.astype(np.float32))
    )
    si = scene.ray_intersect(rays)
    valid = np.asarray(si.is_valid())
    looked_up = np.asarray(texture.eval_1(si))[valid]
    hit = np.stack([np.asarray(c) for c in (si.p.x, si.p.y, si.p.z)], 1)[valid]
    expected = hit @ slope
    texel_world = np.linalg.norm(np.ptp(arm_body.skin.vertices, 0)) / resolution
    # Bilinear filtering near chart borders mixes padded texels: compare the bulk tightly.
    error = np.abs(looked_up - expected)
    assert valid.sum() > 300
    assert np.median(error) < 2 * np.linalg.norm(slope) * texel_world
    assert np.quantile(error, 0.9) < 8 * np.linalg.norm(slope) * texel_world


def test_frames_agree_between_rgb_and_spectral_variants(arm_body):
    """The same simulated textures render to the same skin colour in both variants."""
    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.optics.colour import delta_e00, linear_srgb_to_lab
    from decaysim.render.scene import Frame, FrameRenderer

    appearance = SkinAppearance()
    R = 64
    ramp = np.linspace(0.0, 1.0, R)[None, :].repeat(R, 0)
    textures = {
        "haemoglobin_saturation": ramp,
        "oxygen_saturation": 1.0 - ramp,
        "moisture": np.full((R, R), 0.8),
        "methaemoglobin_fraction": 0.3 * ramp,
    }
    means = []
    try:
        for variant in ("llvm_ad_rgb", "llvm_ad_spectral"):
            mitsuba(variant)
            image = FrameRenderer(arm_body, appearance, R, (64, 48), 64).render(
                Frame(textures), seed=1
            )
            hit = image[..., -1] > 0  # depth AOV: pixels that see the skin
            means.append(image[hit][:, :3].mean(0))
    finally:
        mitsuba("llvm_ad_rgb")
    assert hit.sum() > 200
    assert float(delta_e00(linear_srgb_to_lab(means[0]), linear_srgb_to_lab(means[1]))) <= 2.0


def test_state_space_basis_reconstructs_simulated_spectra():
    from decaysim.optics.appearance.skin import SkinAppearance

    appearance = SkinAppearance()
    basis = appearance.state_space_basis()
    assert basis["residual"] <= 0.01
    rng = np.random.default_rng(5)
    met = rng.uniform(0, 0.8, (8, 8))
    textures = {
        "haemoglobin_saturation": rng.uniform(0, 1, (8, 8)),
        "oxygen_saturation": rng.uniform(0, 1, (8, 8)),
        "moisture": rng.uniform(0.1, 1, (8, 8)),
        "methaemoglobin_fraction": met,
        "sulfhaemoglobin_fraction": rng.uniform(0, 0.2, (8, 8)),
    }
    projected = appearance.spectral_albedo(textures, basis)
    rebuilt = projected["mean"] + projected["coefficients"] @ projected["basis"]
    assert np.abs(rebuilt - appearance.spectra(textures)).max() <= 0.015
