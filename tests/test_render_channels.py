"""The channels of a rendered frame: alpha, planar depth, and the sampler seed."""

import numpy as np
import pytest

from decaysim.core.backend import mitsuba
from decaysim.render.camera import VIEWS, framing_distance


def _slab(body, direction, thickness=1e-3):
    """The rest skin squashed to ``thickness`` of its depth along ``direction``, about the
    box centre: a thin slab facing a camera that looks from ``direction`` at the centre."""
    skin = body.skin.vertices
    centre = 0.5 * (skin.min(0) + skin.max(0))
    axis = np.asarray(direction, float) / np.linalg.norm(direction)
    along = (skin - centre) @ axis
    return skin - (1.0 - thickness) * along[:, None] * axis


@pytest.mark.parametrize("quality", ["preview", "film"])
def test_planar_depth_is_constant_on_a_facing_plane_and_alpha_covers_the_body(arm_body, quality):
    """A slab facing the camera (the skin squashed onto the plane through the framing target,
    normal to the view) has the planar depth of the framing distance everywhere it covers,
    within 0.2 %, while the distance along the ray grows toward the frame's edges (the
    control); alpha is 0 where the sky is seen (the overcast environment is visible there) and
    1 on the body."""
    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.render.scene import ALPHA, AOV_CHANNELS, Frame, FrameRenderer

    mitsuba("llvm_ad_rgb")
    size = (48, 36)
    view = VIEWS["default"]
    renderer = FrameRenderer(
        arm_body, SkinAppearance(), 16, size, 8, "overcast", view, quality=quality
    )
    frame = Frame({"haemoglobin_saturation": np.full((16, 16), 0.45)})
    frame.skin_positions = _slab(arm_body, view)
    image = renderer.render(frame, seed=3)
    channels = ["R", "G", "B", *AOV_CHANNELS, ALPHA]
    assert image.shape == (size[1], size[0], len(channels))
    z, t, alpha = (image[..., channels.index(c)] for c in ("depth.Z", "depth.T", ALPHA))
    lo, hi = arm_body.skin.vertices.min(0), arm_body.skin.vertices.max(0)
    distance = framing_distance(lo, hi, view, 30.0, size)
    body, sky = alpha == 1.0, alpha == 0.0
    assert body.sum() > 100 and sky.sum() > 100
    assert np.all((alpha >= 0.0) & (alpha <= 1.0))
    assert np.abs(z[body] / distance - 1.0).max() < 2e-3
    assert t[body].max() / t[body].min() > 1.01  # the ray distance is not planar
    assert np.all(z[sky] == 0.0) and np.all(t[sky] == 0.0)
    assert image[sky][:, :3].mean() > 0.05  # the environment is seen there, yet alpha is 0


def test_the_same_seed_renders_the_same_frame_bit_for_bit(arm_body):
    """Two renders with one seed are bitwise equal; another seed gives other noise."""
    from decaysim.optics.appearance.skin import SkinAppearance
    from decaysim.render.scene import Frame, FrameRenderer

    mitsuba("llvm_ad_rgb")
    renderer = FrameRenderer(arm_body, SkinAppearance(), 16, (32, 24), 4, quality="preview")
    frame = Frame({"haemoglobin_saturation": np.full((16, 16), 0.45)})
    first, again = renderer.render(frame, seed=11), renderer.render(frame, seed=11)
    other = renderer.render(frame, seed=12)
    assert np.array_equal(first, again)
    assert not np.array_equal(first[..., :3], other[..., :3])
