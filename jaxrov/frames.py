"""Frame conventions, written down once.

Inside jaxrov everything is planar local NED: ``x`` north, ``y`` east, in metres.
``heading_rad`` is measured from north, positive towards east (clockwise seen from
above), so moving a distance ``d`` along heading ``psi`` adds ``d * (cos psi, sin psi)``
to ``(x_north, y_east)``. A positive heading change is a turn to starboard: the paper's
``a_6`` (+pi/4) is a sharp right turn.

This is the compass / MAVLink convention, so the vehicle's yaw needs no rotation, only
wrapping. The paper's figures use an image frame (x_img = y_NED, y_img = -x_NED) and
measure its angle ``theta`` from the east axis; conversions to both live here and are
tested (``tests/test_frames.py``). NumPy only, so the deployment loop can use them.
"""

from __future__ import annotations

import numpy as np

from jaxrov.grid import namespace, wrap_angle


def ned_to_image(points_ned):
    """(x_north, y_east) -> paper image frame (x_img, y_img) = (y_NED, -x_NED)."""
    xp = namespace(points_ned)
    return xp.stack([points_ned[..., 1], -points_ned[..., 0]], axis=-1)


def image_to_ned(points_img):
    """Paper image frame (x_img, y_img) -> (x_north, y_east) = (-y_img, x_img)."""
    xp = namespace(points_img)
    return xp.stack([-points_img[..., 1], points_img[..., 0]], axis=-1)


def heading_to_mavlink_yaw(heading_rad):
    """jaxrov heading -> MAVLink yaw (radians from north, clockwise), in [-pi, pi)."""
    return wrap_angle(heading_rad)


def mavlink_yaw_to_heading(yaw_rad):
    """MAVLink yaw (ATTITUDE.yaw, radians from north, clockwise) -> jaxrov heading."""
    return wrap_angle(yaw_rad)


def heading_to_image_angle(heading_rad):
    """jaxrov heading -> the paper's ``theta``: angle from the east axis towards north,
    with planar dynamics ``x_N' = v sin(theta)``, ``y_E' = v cos(theta)``. So
    ``theta = pi/2 - heading``; in image coordinates the direction is
    ``(cos theta, -sin theta)`` (y_img grows southwards, as on a screen)."""
    return wrap_angle(np.pi / 2 - heading_rad)


def image_angle_to_heading(theta_rad):
    """Paper's theta (from the east axis, towards north) -> jaxrov heading."""
    return wrap_angle(np.pi / 2 - theta_rad)
