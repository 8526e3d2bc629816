"""The skin in Mitsuba: it loads, renders non-black, and its UVs match the texture operator."""

import numpy as np

from decaysim.backend import mitsuba
from decaysim.render import body_scene, surface_mesh, write_image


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
        stored = np.stack([channels[c].pixels for c in ("R", "G", "B")], -1) if "R" in channels \
            else channels["RGB"].pixels
    assert np.allclose(stored, image, atol=1e-3)


def test_mitsuba_texture_lookup_matches_texture_operator(arm_body):
    """A texture made by our operator, looked up by Mitsuba at ray hits, gives the field there."""
    mi = mitsuba()
    resolution = 512
    operator = arm_body.texture_operator(resolution)
    slope = np.array([3.0, -2.0, 5.0])
    field = arm_body.skin.vertices @ slope
    image = operator.apply(field).astype(np.float32)
    texture = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(image[..., None]), "raw": True,
                            "filter_type": "bilinear"})
    scene = mi.load_dict({"type": "scene", "skin": surface_mesh(arm_body.skin)})
    # Rays from outside toward random skin vertices.
    rng = np.random.default_rng(4)
    target = arm_body.skin.vertices[rng.choice(len(arm_body.skin.vertices), 500, replace=False)]
    centre = arm_body.skin.vertices.mean(0)
    normal_guess = target - centre
    normal_guess /= np.linalg.norm(normal_guess, axis=1, keepdims=True)
    origin = target + 0.5 * normal_guess
    rays = mi.Ray3f(mi.Point3f(*origin.T.astype(np.float32)),
                    mi.Vector3f(*(-normal_guess).T.astype(np.float32)))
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
