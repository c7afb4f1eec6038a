"""The side view (envs/pixels.py): frames from the physics state's geometry."""

from types import SimpleNamespace

import numpy as np
import pytest

from powerkit.envs.params import PixelParams
from powerkit.errors import PowerkitError

pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def cheetah():
    from brax import envs

    from powerkit.envs.pixels import side_view

    sys = envs.get_environment("halfcheetah", backend="generalized").sys
    return sys, side_view(sys, PixelParams(), env_id="halfcheetah")


def pixels_module():
    from powerkit.envs import pixels

    return pixels


def _body_mask(view, frame):
    """Pixels of the robot: above the ground line and not sky."""
    horizon = int(view.params.size * (1 - view.params.ground_fraction))
    mask = np.any(frame != view.background[0, 0], axis=-1)
    mask[horizon:] = False
    return mask


def test_frames_are_uint8_rgb_of_the_requested_size_and_deterministic(cheetah):
    sys, view = cheetah
    q = np.repeat(np.asarray(sys.init_q)[None], 3, axis=0)
    q[1, 3:] += 0.4  # bend the joints
    frames = view.render(q)
    assert frames.shape == (3, 64, 64, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames, view.render(q))
    assert _body_mask(view, frames[0]).sum() > 40  # the cheetah is drawn
    assert (frames[0] != frames[1]).any(axis=-1)[_body_mask(view, frames[0])].any()  # its pose shows


def test_camera_follows_the_root_and_the_ground_shows_the_motion(cheetah):
    sys, view = cheetah
    q = np.repeat(np.asarray(sys.init_q)[None], 3, axis=0)
    q[1, 0] += 2 * view.params.mark_spacing * 3  # three whole ground periods ahead
    q[2, 0] += view.params.mark_spacing / 2  # half a stripe ahead
    frames = view.render(q)
    np.testing.assert_array_equal(frames[0], frames[1])  # same pose, periodic ground: the same frame
    horizon = int(view.params.size * (1 - view.params.ground_fraction))
    np.testing.assert_array_equal(frames[0, :horizon], frames[2, :horizon])  # the body stays centred
    assert (frames[0, horizon + 1:] != frames[2, horizon + 1:]).any()  # the ground moved under it


def test_the_ground_slides_by_fractions_of_a_pixel(cheetah):
    # Slow data moves the ground a fraction of a pixel per step: rounded to whole pixels, most
    # steps would show no motion, and the velocity (most of the reward) would not be in the frames.
    sys, view = cheetah
    px = view.params.view_width / view.params.size  # metres per pixel
    q = np.repeat(np.asarray(sys.init_q)[None], 4, axis=0)
    q[:, 0] += np.array([0.0, 0.1, 0.2, 1.0]) * px
    ground = view.render(q)[:, int(view.params.size * (1 - view.params.ground_fraction)) + 1:].astype(int)
    change = [np.abs(g - ground[0]).sum() for g in ground[1:]]
    assert 0 < change[0] < change[1] < change[2]  # a tenth of a pixel shows, and more shows more
    # Each column mixes the two stripe colours in the share each covers; a period on, the same.
    rows = view.ground_rows(np.array([0.0, 0.25, 0.25 + view.period_px])).astype(int)
    first, second = (np.array(c) for c in pixels_module()._GROUND)
    assert ((rows >= np.minimum(first, second)) & (rows <= np.maximum(first, second))).all()
    assert (rows[0] != rows[1]).any()
    np.testing.assert_allclose(rows[1], rows[2], atol=1)


def test_height_maps_to_rows_at_the_view_scale(cheetah):
    sys, view = cheetah
    q = np.repeat(np.asarray(sys.init_q)[None], 2, axis=0)
    q[1, 1] += 0.3  # the root 30 cm higher
    frames = view.render(q)
    rows = [np.nonzero(_body_mask(view, f))[0].mean() for f in frames]
    expected = 0.3 * view.params.size / view.params.view_width
    assert rows[0] - rows[1] == pytest.approx(expected, abs=1.0)


def test_size_is_a_param():
    from brax import envs

    from powerkit.envs.pixels import side_view

    sys = envs.get_environment("hopper", backend="generalized").sys
    view = side_view(sys, PixelParams(size=32), env_id="hopper")
    frames = view.render(np.asarray(sys.init_q)[None])
    assert frames.shape == (1, 32, 32, 3)
    # The hopper starts standing on the ground: its lowest geom touches z = 0.
    import jax

    points, _ = jax.device_get(view.geometry(np.asarray(sys.init_q, np.float32)[None]))
    lowest = min(points[0, g, :, 1].min() - view.radius_px[g] / 16 * view.params.view_width / 32
                 for g in range(len(view.kinds)))
    assert abs(lowest) < 0.05


def test_a_geom_type_the_view_cannot_draw_is_named():
    from powerkit.envs.pixels import side_view

    fake = SimpleNamespace(geom_type=np.array([0, 3, 7]), geom_bodyid=np.array([0, 1, 1]))
    with pytest.raises(PowerkitError, match="mesh"):
        side_view(fake, env_id="robot")
