"""Demo framing helpers: the filling camera and the hand finder (pure geometry, no render)."""

import numpy as np

from decaysim.pipeline.pictures import fill_camera, hand_points


def _project(camera, points, resolution):
    """Image-plane coordinates in units of the half width / half height of the frame."""
    position, target = np.asarray(camera.position), np.asarray(camera.target)
    back = (position - target) / np.linalg.norm(position - target)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    p = points - position
    depth = -(p @ back)
    tan_x = np.tan(np.radians(camera.fov) / 2)
    tan_y = tan_x * resolution[1] / resolution[0]
    return (p @ right) / depth / tan_x, (p @ up) / depth / tan_y


def test_fill_camera_keeps_every_point_inside_and_fills_the_frame():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2000, 3)) * [0.3, 0.04, 0.05] + [0.1, 0.2, 0.0]  # an arm along x
    resolution = (640, 360)
    camera = fill_camera(points, (0.25, -1.0, 0.6), resolution, margin=1.04)
    x, y = _project(camera, points, resolution)
    extent = max(np.abs(x).max(), np.abs(y).max())
    assert extent <= 1.0  # nothing outside the frame
    assert extent >= 0.9  # the body fills it (the margin is 4 %)


def test_fill_resolution_gives_a_long_limb_a_frame_it_fills_both_ways():
    """An arm 2.5x longer than thick seen from the side: in a 4:3 frame it fills the width and
    about half the height; in the fill_resolution frame it fills both (>= 0.85 of each)."""
    from decaysim.pipeline.pictures import ASPECT_RANGE, fill_resolution

    rng = np.random.default_rng(2)
    points = rng.uniform(-1, 1, size=(4000, 3)) * [0.3, 0.03, 0.12]  # 600 x 240 mm seen from -y
    direction = (0.0, -1.0, 0.0)
    spans = {}
    for resolution in ((640, 480), fill_resolution(points, direction, 640)):
        x, y = _project(fill_camera(points, direction, resolution), points, resolution)
        spans[resolution] = (np.abs(x).max(), np.abs(y).max())
    (_, tall), ((width, height), wide) = spans.items()
    assert width == 640 and height % 2 == 0 and 2.2 < width / height < 2.6
    assert max(tall) <= 1.0 and tall[1] < 0.6
    assert max(wide) <= 1.0 and min(wide) >= 0.85
    # a ball keeps the squarest frame allowed, a needle the widest
    ball = rng.normal(size=(500, 3))
    assert fill_resolution(ball, direction, 200) == (200, 200)
    assert fill_resolution(points * [10, 1, 1], direction, 300) == (300, 300 // ASPECT_RANGE[1])


def test_hand_points_find_the_flat_end_and_its_normal():
    """A round 'arm' (radius 40 mm) ending in a flat 'hand' (100 x 20 mm across, normal z)."""
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 0.5, 4000)
    phi = rng.uniform(0, 2 * np.pi, 4000)
    arm = np.stack([s, 0.04 * np.cos(phi), 0.04 * np.sin(phi)], 1)
    hand = np.stack(
        [
            rng.uniform(0.5, 0.7, 1500),
            rng.uniform(-0.05, 0.05, 1500),
            rng.uniform(-0.01, 0.01, 1500),
        ],
        1,
    )
    found, normal = hand_points(np.vstack([arm, hand]))
    assert found[:, 0].min() > 0.45  # the flat end, not the round one
    assert abs(normal[2]) > 0.95 and normal[2] > 0


def test_time_series_of_livor_then_drying_gets_a_log_time_axis(tmp_path):
    """Hours of livor and months of drying on one axis: log time, ticks in min/h/d; a series
    within two decades keeps the linear axis (both plots written)."""
    import matplotlib.image

    from decaysim.pipeline.pictures import _time_label, log_time_axis, plot_time_series

    assert [_time_label(t) for t in (0.5, 6.0, 72.0, 8760.0)] == ["30 min", "6 h", "3 d", "1 y"]
    t = np.concatenate([np.arange(0.0, 12.01, 0.5), [360.0, 720.0, 1440.0]])
    assert log_time_axis(t) and not log_time_axis(t[:25]) and not log_time_axis([0.0, 5.0])
    long = plot_time_series({"time_h": t, "water": 1 - t / 3000}, tmp_path / "long.png")
    short = plot_time_series({"time_h": t[:25], "water": 1 - t[:25] / 30}, tmp_path / "short.png")
    for path in (long, short):
        assert matplotlib.image.imread(path).shape[0] > 100


def test_highlight_shoulder_keeps_the_shadows_and_rolls_off_the_glow():
    """Identity below the knee, continuous in value and slope there, increasing, below 1 for
    any radiance (the backlit close-up's glow no longer clips flat); a bad knee is refused."""
    import pytest

    from decaysim.pipeline.pictures import highlight_shoulder

    x = np.linspace(0.0, 50.0, 200001)
    y = highlight_shoulder(x, knee=0.6).astype(float)
    below = x <= 0.6
    assert np.allclose(y[below], x[below], atol=1e-6)
    assert np.all(np.diff(y) >= 0) and y.max() <= 1.0 and y[-1] > 0.999  # float32 at 50
    assert highlight_shoulder(np.array([2.5]), knee=0.6)[0] < 0.998
    slope = np.diff(y) / np.diff(x)
    at = np.searchsorted(x, 0.6)
    assert abs(slope[at + 1] - slope[at - 2]) < 1e-3  # no kink at the knee
    assert highlight_shoulder(np.array([2.0]), knee=0.6)[0] < 0.99  # rolled off, not clipped
    with pytest.raises(ValueError, match="knee"):
        highlight_shoulder(x, knee=1.0)
