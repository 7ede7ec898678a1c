"""Message -> array conversion for the planner node, with every check that can refuse a
path request (message packages only, no node code: testable without a ROS graph).

A ``path_request`` (nav_msgs/Path) must have 1 .. ``max_poses`` poses (``MAX_WAYPOINTS`` by
default; more are refused before any pose is read). Each pose is read by
``crosshead_ros.conversions.task_pose``, the check every node applies to a pose: finite
coordinates within ``MAX_POSITION`` (10 m) of the origin on every axis, an orientation
that is a unit quaternion (norm within ``QUATERNION_TOLERANCE`` of 1) and a rotation about z
(|x|, |y| of the quaternion within the tolerance), its yaw folded into [-pi, pi]; the
mechanism picks its task pose from that frame (``Mechanism.task_from_frame``): on the
Crosshead (x, y, yaw -> psi), z ignored; on the Delta 3-PRS (x, y, z). A mechanism whose
platform does not turn refuses a pose with a yaw (it could not follow it). The header and
pose stamps are not used: a request is planned from the node's present (the running
reference), whenever it was stamped.
"""
from __future__ import annotations

import numpy as np

from crosshead_model.mechanism import DEFAULT_MECHANISM, Mechanism, get_mechanism
from crosshead_ros.conversions import QUATERNION_TOLERANCE, planar_pose, task_pose

from .errors import InputError, MessageError

#: Default of the node's ``max_waypoints``: most poses a path_request may have.
MAX_WAYPOINTS = 100


def turns(mechanism: Mechanism) -> bool:
    """True when the frame's yaw is one of the mechanism's task coordinates (it changes the
    task pose ``Mechanism.task_from_frame`` gives)."""
    origin = np.zeros(3)
    return not np.array_equal(mechanism.task_from_frame(origin, 1.0), mechanism.task_from_frame(origin, 0.0))


def waypoints_from_message(msg, *, max_poses: int = MAX_WAYPOINTS, mechanism: Mechanism | None = None) -> np.ndarray:
    """Waypoints (M, m) in the mechanism's task coordinates (default the Crosshead's
    [m, m, rad]) from a nav_msgs/Path (or any object with its fields).

    Raises:
        InputError: no poses (reason ``no_poses``), more than ``max_poses``
            (``too_many_poses``), a pose that ``task_pose`` refuses (its reason:
            ``not_finite``, ``out_of_range``, ``bad_orientation``), or a turned pose for a
            mechanism whose platform does not turn (``bad_orientation``); the message names
            the pose index and what was wrong.
    """
    mech = mechanism or get_mechanism(DEFAULT_MECHANISM)
    yaw_is_task = turns(mech)
    poses = msg.poses
    n = len(poses)
    if n == 0:
        raise InputError("path_request has no poses", "no_poses")
    if n > max_poses:
        raise InputError(f"path_request has {n} poses, more than the limit of {max_poses} "
                         "(parameter max_waypoints)", "too_many_poses")
    out = np.empty((n, mech.num_task))
    for i, stamped in enumerate(poses):
        what = f"path_request pose {i}"
        position, orientation = stamped.pose.position, stamped.pose.orientation
        try:
            out[i] = task_pose(position, orientation, mech, what)
            yaw = 0.0 if yaw_is_task else float(planar_pose(position, orientation, what)[2])
        except MessageError as exc:
            raise InputError(str(exc), exc.reason) from None
        if abs(yaw) > 2.0 * QUATERNION_TOLERANCE:
            raise InputError(f"{what} orientation must be the identity: the {mech.name} platform does not turn, "
                             f"got a yaw of {yaw:.6g} rad", "bad_orientation")
    return out
