"""Frame conventions: NED inside, the paper's image frame and MAVLink yaw at the edges."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import frames, grid, task


def test_ned_image_round_trip_numpy_and_jax():
    rng = np.random.default_rng(0)
    p = rng.uniform(-50, 50, size=(100, 2))
    np.testing.assert_allclose(frames.image_to_ned(frames.ned_to_image(p)), p)
    np.testing.assert_allclose(frames.ned_to_image(frames.image_to_ned(p)), p)
    out = frames.ned_to_image(jnp.asarray(p, jnp.float32))
    assert isinstance(out, jnp.ndarray)
    np.testing.assert_allclose(np.asarray(out), frames.ned_to_image(p), rtol=1e-6)


def test_paper_image_frame_relations():
    # x_img = y_NED, y_img = -x_NED (paper, figures).
    p = np.array([3.0, 7.0])
    np.testing.assert_array_equal(frames.ned_to_image(p), [7.0, -3.0])
    north, east = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    base = np.array([10.0, 5.0])
    d_north = frames.ned_to_image(base + north) - frames.ned_to_image(base)
    d_east = frames.ned_to_image(base + east) - frames.ned_to_image(base)
    assert d_north[1] < 0 and d_north[0] == 0  # moving north decreases y_img
    assert d_east[0] > 0 and d_east[1] == 0  # moving east increases x_img


def test_heading_is_compass_convention_through_the_dynamics():
    config = task.CorridorConfig()
    start = np.array([10.0, 10.0], np.float32)
    for heading, expected in [
        (0.0, [1, 0]),
        (np.pi / 2, [0, 1]),
        (-np.pi / 2, [0, -1]),
        (np.pi, [-1, 0]),
    ]:
        pos, _ = task.move(config, start, np.float32(heading), np.float32(0.0))
        np.testing.assert_allclose((pos - start) / config.step_length_m, expected, atol=1e-6)
    # A positive heading change (the paper's a_6, +pi/4) turns to starboard: north -> north-east.
    pos, head = task.move(config, start, np.float32(0.0), np.float32(config.action_angles_rad[6]))
    assert head == pytest.approx(np.pi / 4) and pos[0] > start[0] and pos[1] > start[1]


def test_mavlink_yaw_is_the_heading_wrapped():
    h = np.linspace(-10, 10, 401)
    yaw = frames.heading_to_mavlink_yaw(h)
    assert np.all((yaw >= -np.pi) & (yaw < np.pi))
    # Same direction of travel, whatever the wrapping.
    np.testing.assert_allclose(grid.unit_vectors(yaw), grid.unit_vectors(h), atol=1e-12)
    # ATTITUDE.yaw: 0 north, +pi/2 east (clockwise from above), values in [-pi, pi].
    assert frames.mavlink_yaw_to_heading(np.pi / 2) == pytest.approx(np.pi / 2)
    assert frames.mavlink_yaw_to_heading(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    np.testing.assert_allclose(
        frames.mavlink_yaw_to_heading(frames.heading_to_mavlink_yaw(h)),
        grid.wrap_angle(h),
        atol=1e-12,
    )


def test_image_angle_matches_paper_dynamics_and_image_direction():
    h = np.random.default_rng(1).uniform(-np.pi, np.pi, size=200)
    theta = frames.heading_to_image_angle(h)
    u = grid.unit_vectors(h)  # (north, east)
    # Paper: x_N' = v sin(theta), y_E' = v cos(theta).
    np.testing.assert_allclose(u[:, 0], np.sin(theta), atol=1e-12)
    np.testing.assert_allclose(u[:, 1], np.cos(theta), atol=1e-12)
    # In image coordinates the direction of travel is (cos theta, -sin theta).
    img = frames.ned_to_image(u)
    np.testing.assert_allclose(img, np.stack([np.cos(theta), -np.sin(theta)], -1), atol=1e-12)
    np.testing.assert_allclose(np.cos(frames.image_angle_to_heading(theta) - h), 1.0, atol=1e-12)
    # Heading north is theta = pi/2 (up on the page); east is theta = 0.
    assert frames.heading_to_image_angle(0.0) == pytest.approx(np.pi / 2)
    assert frames.heading_to_image_angle(np.pi / 2) == pytest.approx(0.0)
