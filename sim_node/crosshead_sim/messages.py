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

    def __init__(self, joint_names):
        self.joint_state = JointState()
        self.joint_state.name = list(joint_names)
        self.clock = Clock()
        self.pose = PoseStamped()
        self.pose.header.frame_id = WORLD_FRAME

    def fill(self, t_ns: int, positions, velocities, efforts, pose) -> None:
        """Fill all three for the sample at sim time t_ns; pose (3,) or None (no ground truth)."""
        js = self.joint_state
        set_stamp(js.header.stamp, t_ns)
        js.position = _doubles(positions)
        js.velocity = _doubles(velocities)
        js.effort = _doubles(efforts)
        set_stamp(self.clock.clock, t_ns)
        if pose is not None:
            msg = self.pose
            set_stamp(msg.header.stamp, t_ns)
            msg.pose.position.x = float(pose[0])
            msg.pose.position.y = float(pose[1])
            half = 0.5 * float(pose[2])
            msg.pose.orientation.z = math.sin(half)
            msg.pose.orientation.w = math.cos(half)


def _color(r, g, b, a=1.0) -> ColorRGBA:
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


class RobotMarkers:
    """robot_markers: frame square, outer arms, inner arms, joints and the platform cross.

    Markers (namespace ``crosshead``, frame ``world``): 0 frame (LINE_STRIP through the drive
    pivots), 1 outer arms and 2 inner arms (LINE_LIST), 3 joints (SPHERE_LIST: pivots,
    elbows, platform points), 4 platform (LINE_LIST B1-B3, B2-B4).
    """

    def __init__(self):
        self.array = MarkerArray()
        specs = [(Marker.LINE_STRIP, 0.006, _color(0.5, 0.5, 0.5)),
                 (Marker.LINE_LIST, 0.012, _color(0.1, 0.4, 0.9)),
                 (Marker.LINE_LIST, 0.008, _color(0.9, 0.6, 0.1)),
                 (Marker.SPHERE_LIST, 0.02, _color(0.2, 0.2, 0.2)),
                 (Marker.LINE_LIST, 0.02, _color(0.8, 0.1, 0.1))]
        for marker_id, (kind, width, color) in enumerate(specs):
            m = Marker()
            m.header.frame_id = WORLD_FRAME
            m.ns = "crosshead"
            m.id = marker_id
            m.type = kind
            m.action = Marker.ADD
            m.pose.orientation.w = 1.0
            m.scale.x = width
            if kind == Marker.SPHERE_LIST:
                m.scale.y = m.scale.z = width
            m.color = color
            self.array.markers.append(m)

    def fill(self, t_ns: int, pivots: np.ndarray, elbows: np.ndarray, platform: np.ndarray) -> None:
        """Points from the leg geometry, each (4, 2) [m]."""
        frame, outer, inner, joints, cross = self.array.markers
        for m in self.array.markers:
            set_stamp(m.header.stamp, t_ns)
        if not frame.points:
            # the point objects are made once and moved afterwards: fewer allocations per update
            frame.points = [Point() for _ in range(5)]
            outer.points = [Point() for _ in range(8)]
            inner.points = [Point() for _ in range(8)]
            joints.points = [Point() for _ in range(12)]
            cross.points = [Point() for _ in range(4)]
        pairs = [(frame.points[i], pivots[i % 4]) for i in range(5)]
        for i in range(4):
            pairs += [(outer.points[2 * i], pivots[i]), (outer.points[2 * i + 1], elbows[i]),
                      (inner.points[2 * i], elbows[i]), (inner.points[2 * i + 1], platform[i]),
                      (joints.points[i], pivots[i]), (joints.points[4 + i], elbows[i]),
                      (joints.points[8 + i], platform[i])]
        pairs += [(cross.points[0], platform[0]), (cross.points[1], platform[2]),
                  (cross.points[2], platform[1]), (cross.points[3], platform[3])]
        for point, xy in pairs:
            point.x = float(xy[0])
            point.y = float(xy[1])
