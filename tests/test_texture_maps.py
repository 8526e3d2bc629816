"""A body's own texture maps (issue 13, texture inputs): the albedo map's inversion to base
chromophores round-trips through the skin model, and bad maps are errors naming the file."""

import numpy as np
import pytest

from decaysim.io.files import write_exr
from decaysim.io.texture_maps import load_map
from decaysim.optics.appearance.textures import NORMAL_TOLERANCE, MappedSkinAppearance


def _png(path, data):
    from PIL import Image

    Image.fromarray(np.asarray(np.round(np.clip(data, 0, 1) * 255), np.uint8)).save(path)
    return path


def _exr(path, rgb):
    write_exr(path, {c: rgb[..., i] for i, c in enumerate("RGB")})
    return path


def test_albedo_map_round_trips_through_the_inversion_and_the_simulation_still_changes_it(
    tmp_path,
):
    """A painted map (known melanin and blood per texel) -> EXR -> inversion -> the
    appearance's albedo: within 0.5 dE00 of the map (limit: the interpolation between the
    MELANIN_NODES tables), the chromophores recovered; livor and drying still change it."""
    from decaysim.optics.appearance.skin import base_albedo, spectrum_to_rgb
    from decaysim.optics.colour import delta_e00, linear_srgb_to_lab
    from decaysim.optics.skin_optics import SkinState

    wl = np.arange(380.0, 781.0, 20.0)  # a coarse spectral grid keeps the tables cheap
    rng = np.random.default_rng(4)
    melanin = np.exp(rng.uniform(np.log(0.01), np.log(0.3), (4, 4)))
    blood = np.exp(rng.uniform(np.log(0.005), np.log(0.1), (4, 4)))
    state = SkinState(melanosome_fraction=melanin, blood_fraction=blood)
    painted = spectrum_to_rgb(base_albedo(state, wl), wl)
    albedo = load_map(_exr(tmp_path / "albedo.exr", painted), "albedo", 4)
    appearance = MappedSkinAppearance.from_albedo(albedo, wavelengths=wl)
    assert np.allclose(appearance.melanin, melanin, rtol=0.02)
    assert np.allclose(appearance.blood, blood, rtol=0.05)

    def de(rgb):
        return delta_e00(linear_srgb_to_lab(rgb), linear_srgb_to_lab(painted))

    assert de(appearance.albedo({})).max() < 0.5
    rest = np.full((4, 4), appearance.mapping.rest_saturation)
    assert de(appearance.albedo({"haemoglobin_saturation": rest})).max() < 0.5
    pooled = appearance.albedo({"haemoglobin_saturation": np.full((4, 4), 0.95)})
    dried = appearance.albedo({"moisture": np.full((4, 4), 0.3)})
    assert de(pooled).min() > 1.0 and de(dried).min() > 1.0
    assert np.all(pooled[..., 1] < painted[..., 1])  # more blood: less green


def test_png_albedo_is_decoded_from_srgb_and_normals_come_back_unit(tmp_path):
    grey = np.full((8, 8, 3), 0.5)
    albedo = load_map(_png(tmp_path / "a.png", grey), "albedo", 8)
    assert np.allclose(albedo, ((128 / 255 + 0.055) / 1.055) ** 2.4)
    tilt = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    normal = load_map(
        _png(tmp_path / "n.png", np.broadcast_to(0.5 * tilt + 0.5, (8, 8, 3))), "normal", 8
    )
    assert np.allclose(np.linalg.norm(normal, axis=-1), 1.0)
    assert np.allclose(normal, tilt, atol=0.01)
    melanin = load_map(_exr(tmp_path / "m.exr", np.full((8, 8, 3), 0.1)), "melanin", 8)
    assert melanin.shape == (8, 8) and np.allclose(melanin, 0.1)


def test_bad_maps_are_errors_naming_the_file(tmp_path):
    grey = np.full((8, 8, 3), 0.5)
    with pytest.raises(ValueError, match="missing.png: texture map not found"):
        load_map(tmp_path / "missing.png", "albedo", 8)
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="garbage.png: not a readable image"):
        load_map(garbage, "albedo", 8)
    with pytest.raises(ValueError, match=r"small.png: albedo map of 4 x 4 pixels.*8 x 8"):
        load_map(_png(tmp_path / "small.png", grey[:4, :4]), "albedo", 8)
    with pytest.raises(ValueError, match="one.exr: normal map with 1 channels"):
        write_exr(tmp_path / "one.exr", {"Y": grey[..., 0]})
        load_map(tmp_path / "one.exr", "normal", 8)
    # a colour image, not a normal map: decodes to vectors far from unit length
    with pytest.raises(
        ValueError, match=f"colour.png: not a tangent-space normal map.*{NORMAL_TOLERANCE}"
    ):
        load_map(_png(tmp_path / "colour.png", grey), "normal", 8)
    inward = np.broadcast_to([0.5, 0.5, 0.0], (8, 8, 3))  # unit (0, 0, -1): into the surface
    with pytest.raises(ValueError, match="inward.exr: not a tangent-space normal map"):
        load_map(_exr(tmp_path / "inward.exr", inward), "normal", 8)
    with pytest.raises(ValueError, match=r"dark.exr: melanin map values .* \[0, 0.5\]"):
        load_map(_exr(tmp_path / "dark.exr", np.full((8, 8, 3), 0.8)), "melanin", 8)
    with pytest.raises(ValueError, match="kind 'height'"):
        load_map(tmp_path / "a.png", "height", 8)


def _lit_plane(mi, normal_map):
    """A flat skin patch (normal +z) lit by a sun 45 deg from +x, seen from above; its
    radiance [linear RGB]."""
    import decaysim.mitsuba_plugins.skin_bsdf  # noqa: F401
    from decaysim.render.scene import _with_normal_map

    T = mi.ScalarTransform4f
    bsdf = _with_normal_map({"type": "skin", "albedo": {"type": "rgb", "value": 0.5}}, normal_map)
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 2},
            "sensor": {
                "type": "orthographic",
                "to_world": T()
                .look_at(origin=[0, 0, 1], target=[0, 0, 0], up=[0, 1, 0])
                .scale(0.1),
                "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": 16},
            },
            "skin": {"type": "rectangle", "to_world": T().scale(0.5), "bsdf": bsdf},
            "sun": {"type": "directional", "direction": [-1.0, 0.0, -1.0]},
        }
    )
    return float(np.asarray(mi.render(scene, seed=0))[..., :3].mean())


def test_normal_map_tilts_the_shading_and_bad_arrays_are_refused(arm_body):
    from decaysim.core.backend import mitsuba
    from decaysim.render.scene import Frame, FrameRenderer

    mi = mitsuba("llvm_ad_rgb")
    c = np.cos(np.pi / 4)
    toward = np.broadcast_to([c, 0.0, c], (4, 4, 3))  # tilted 45 deg toward +u, the sun
    away = np.broadcast_to([-c, 0.0, c], (4, 4, 3))
    flat, lit, shaded = _lit_plane(mi, None), _lit_plane(mi, toward), _lit_plane(mi, away)
    # the base lobe's cosine: 1 facing the sun, cos 45 flat, 0 facing away (the coat adds some)
    assert lit > 1.2 * flat and shaded < 0.5 * flat

    class Grey:  # the preview renderer asks its appearance only for the albedo
        def albedo(self, textures):
            return np.full((8, 8, 3), 0.4)

    renderer = FrameRenderer(
        arm_body, Grey(), 8, (32, 24), 2, "overcast", quality="preview", normal_map=toward
    )
    image = renderer.render(Frame({}), seed=0)
    assert np.isfinite(image).all() and image[..., 3].max() > 0
    with pytest.raises(ValueError, match="not unit tangent-space normals"):
        FrameRenderer(arm_body, Grey(), 8, quality="preview", normal_map=np.full((4, 4, 3), 0.5))
    with pytest.raises(ValueError, match=r"normal_map of shape \(4, 3\)"):
        FrameRenderer(arm_body, Grey(), 8, quality="preview", normal_map=np.ones((4, 3)))


def test_scenario_body_maps_reach_the_appearance(tmp_path):
    from conftest import SHORT_SCENARIO

    from decaysim.core.config import ConfigError
    from decaysim.io.texture_maps import body_appearance
    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.pipeline.scenario import Scenario

    wl = np.arange(380.0, 781.0, 40.0)
    _exr(tmp_path / "melanin.exr", np.full((4, 4, 3), 0.12))
    tilt = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    _exr(tmp_path / "normal.exr", np.broadcast_to(0.5 * tilt + 0.5, (4, 4, 3)))
    keys = 'preset = "test"\nmelanin_map = "melanin.exr"\nnormal_map = "normal.exr"'
    path = tmp_path / "scene.toml"
    path.write_text(SHORT_SCENARIO.replace('preset = "test"', keys))
    body = Scenario.load(path).config["body"]
    appearance, normal = body_appearance(body, tmp_path, 4, wavelengths=wl)
    assert isinstance(appearance, MappedSkinAppearance)
    assert np.allclose(appearance.states({}).melanosome_fraction, 0.12)
    assert np.allclose(normal, tilt, atol=1e-6)
    plain, none = body_appearance({}, tmp_path, 4, wavelengths=wl)
    assert isinstance(plain, SkinAppearance) and none is None
    with pytest.raises(ValueError, match=r"normal.exr: normal map of 4 x 4 pixels.*8 x 8"):
        body_appearance(body, tmp_path, 8, wavelengths=wl)
    path.write_text(SHORT_SCENARIO.replace('preset = "test"', 'albedo_map = "nope.png"'))
    with pytest.raises(ConfigError, match=r"body.albedo_map = 'nope.png': no such file"):
        Scenario.load(path)
