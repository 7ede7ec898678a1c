"""Message -> array conversion for the planner node, with every check that can refuse a
path request (message packages only, no node code: testable without a ROS graph).

A ``path_request`` (nav_msgs/Path) must have 1 .. ``max_poses`` poses (``MAX_WAYPOINTS`` by
default; more are refused before any pose is read). Each pose: finite position within
``POSITION_LIMIT`` of the origin on every axis (z is ignored otherwise); an orientation that
is a unit quaternion (norm within ``QUATERNION_TOLERANCE`` of 1) and a rotation about z
(|x|, |y| of the quaternion within ``QUATERNION_TOLERANCE``); its yaw becomes psi. The
header and pose stamps are not used: a request is planned from the node's present (the
running reference), whenever it was stamped.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import InputError
from .planner import POSITION_LIMIT

#: Default of the node's ``max_waypoints``: most poses a path_request may have.
MAX_WAYPOINTS = 100
#: How far a quaternion's norm may be from 1, and its x and y from 0 (about 2 mrad of tilt).
QUATERNION_TOLERANCE = 1e-3


def waypoints_from_message(msg, *, max_poses: int = MAX_WAYPOINTS) -> np.ndarray:
    """Waypoints (M, 3) [m, m, rad] from a nav_msgs/Path (or any object with its fields).

    Raises:
        InputError: no poses, too many, a non-finite or far-away position, a quaternion that
            is not a unit rotation about z (the message names the pose index and field).
    """
    poses = msg.poses
    n = len(poses)
    if n == 0:
        raise InputError("path_request has no poses")
    if n > max_poses:
        raise InputError(f"path_request has {n} poses, more than the limit of {max_poses} "
                         "(parameter max_waypoints)")
    out = np.empty((n, 3))
    for i, ps in enumerate(poses):
        p, o = ps.pose.position, ps.pose.orientation
        values = (p.x, p.y, p.z, o.x, o.y, o.z, o.w)
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"path_request pose {i} is not finite: position ({p.x}, {p.y}, {p.z}), "
                             f"orientation ({o.x}, {o.y}, {o.z}, {o.w})")
        if max(abs(p.x), abs(p.y), abs(p.z)) > POSITION_LIMIT:
            raise InputError(f"path_request pose {i}: position ({p.x:g}, {p.y:g}, {p.z:g}) m is more than "
                             f"{POSITION_LIMIT:g} m from the origin on an axis, far outside the workspace")
        norm = math.sqrt(o.x * o.x + o.y * o.y + o.z * o.z + o.w * o.w)
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise InputError(f"path_request pose {i}: orientation ({o.x:g}, {o.y:g}, {o.z:g}, {o.w:g}) has norm "
                             f"{norm:g}, expected a unit quaternion (within {QUATERNION_TOLERANCE:g})")
        if max(abs(o.x), abs(o.y)) > QUATERNION_TOLERANCE:
            raise InputError(f"path_request pose {i}: orientation ({o.x:g}, {o.y:g}, {o.z:g}, {o.w:g}) is not a "
                             "rotation about z (the platform moves in the plane)")
        out[i] = (p.x, p.y, 2.0 * math.atan2(o.z, o.w))
    return out
