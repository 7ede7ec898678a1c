"""Message conversion for the sim node: preallocated messages refilled every step.

Only message packages are imported here (no rclpy node machinery). Each builder owns one
message object and overwrites its fields, which rclpy serialises at ``publish``, so the hot
path allocates no new message per step.
"""
from __future__ import annotations

import array
import math

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from crosshead_ros.conversions import set_stamp

WORLD_FRAME = "world"


def _doubles(values: np.ndarray) -> array.array:
    # array.array('d') is what the generated setters store; building it from bytes skips
    # their per-element type checks
    out = array.array("d")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return out


class StateMessages:
    """joint_states, /clock and ground_truth/pose of one sample."""

    def __init__(self, joint_names, mechanism):
        self.joint_state = JointState()
        self.joint_state.name = list(joint_names)
        self.clock = Clock()
        self.pose = PoseStamped()
        self.pose.header.frame_id = WORLD_FRAME
        self.mechanism = mechanism

    def fill(self, t_ns: int, positions, velocities, efforts, pose) -> None:
        """Fill all three for the sample at sim time t_ns; pose (the task pose) or None (no ground truth)."""
        js = self.joint_state
        set_stamp(js.header.stamp, t_ns)
        js.position = _doubles(positions)
        js.velocity = _doubles(velocities)
        js.effort = _doubles(efforts)
        set_stamp(self.clock.clock, t_ns)
        if pose is not None:
            msg = self.pose
            set_stamp(msg.header.stamp, t_ns)
            position, yaw = self.mechanism.frame_pose(pose)
            msg.pose.position.x = float(position[0])
            msg.pose.position.y = float(position[1])
            msg.pose.position.z = float(position[2])
            half = 0.5 * yaw
            msg.pose.orientation.z = math.sin(half)
            msg.pose.orientation.w = math.cos(half)


def _color(r, g, b, a=1.0) -> ColorRGBA:
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


class RobotMarkers:
    """robot_markers: the mechanism's polylines (``Mechanism.markers``) and their joints.

    Markers (namespace ``robot``, frame ``world``): 0 .. k-1 one LINE_STRIP per polyline
    (for the Crosshead: the four legs pivot-elbow-platform point, then the platform cross;
    for the Delta: the columns, the bars, the platform), k a SPHERE_LIST of every vertex.
    """

    def __init__(self):
        self.array = MarkerArray()

    def _marker(self, marker_id: int, kind: int, width: float, color: ColorRGBA) -> Marker:
        m = Marker()
        m.header.frame_id = WORLD_FRAME
        m.ns = "robot"
        m.id = marker_id
        m.type = kind
        m.action = Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x = width
        if kind == Marker.SPHERE_LIST:
            m.scale.y = m.scale.z = width
        m.color = color
        return m

    def fill(self, t_ns: int, lines) -> None:
        """Points from the polylines, each (k, 3) [m]."""
        if len(self.array.markers) != len(lines) + 1:
            # made once and moved afterwards: fewer allocations per update
            self.array.markers = [self._marker(i, Marker.LINE_STRIP, 0.01, _color(0.1, 0.4, 0.9))
                                  for i in range(len(lines))]
            self.array.markers.append(self._marker(len(lines), Marker.SPHERE_LIST, 0.02, _color(0.2, 0.2, 0.2)))
        joints = self.array.markers[-1]
        total = sum(len(line) for line in lines)
        if len(joints.points) != total:
            joints.points = [Point() for _ in range(total)]
        k = 0
        for marker, line in zip(self.array.markers, lines):
            set_stamp(marker.header.stamp, t_ns)
            if len(marker.points) != len(line):
                marker.points = [Point() for _ in range(len(line))]
            for point, xyz in zip(marker.points, line):
                point.x, point.y, point.z = float(xyz[0]), float(xyz[1]), float(xyz[2])
                joint = joints.points[k]
                joint.x, joint.y, joint.z = point.x, point.y, point.z
                k += 1
        set_stamp(joints.header.stamp, t_ns)
