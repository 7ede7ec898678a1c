"""Message -> array conversion for the planner node, with every check that can refuse a
path request (message packages only, no node code: testable without a ROS graph).

A ``path_request`` (nav_msgs/Path) must have 1 .. ``max_poses`` poses (``MAX_WAYPOINTS`` by
default; more are refused before any pose is read). Each pose is read by
``crosshead_ros.conversions.planar_pose``, the check every node applies to a planar pose:
finite coordinates within ``MAX_POSITION`` (10 m) of the origin on every axis (z is ignored
otherwise), an orientation that is a unit quaternion (norm within ``QUATERNION_TOLERANCE``
of 1) and a rotation about z (|x|, |y| of the quaternion within the tolerance); its yaw,
folded into [-pi, pi], becomes psi. The header and pose stamps are not used: a request is
planned from the node's present (the running reference), whenever it was stamped.
"""
from __future__ import annotations

import numpy as np

from crosshead_ros.conversions import planar_pose

from .errors import InputError, MessageError

#: Default of the node's ``max_waypoints``: most poses a path_request may have.
MAX_WAYPOINTS = 100


def waypoints_from_message(msg, *, max_poses: int = MAX_WAYPOINTS) -> np.ndarray:
    """Waypoints (M, 3) [m, m, rad] from a nav_msgs/Path (or any object with its fields).

    Raises:
        InputError: no poses (reason ``no_poses``), more than ``max_poses``
            (``too_many_poses``), or a pose that ``planar_pose`` refuses (its reason:
            ``not_finite``, ``out_of_range``, ``bad_orientation``); the message names the
            pose index and what was wrong.
    """
    poses = msg.poses
    n = len(poses)
    if n == 0:
        raise InputError("path_request has no poses", "no_poses")
    if n > max_poses:
        raise InputError(f"path_request has {n} poses, more than the limit of {max_poses} "
                         "(parameter max_waypoints)", "too_many_poses")
    out = np.empty((n, 3))
    for i, stamped in enumerate(poses):
        try:
            out[i] = planar_pose(stamped.pose.position, stamped.pose.orientation, f"path_request pose {i}")
        except MessageError as exc:
            raise InputError(str(exc), exc.reason) from None
    return out
