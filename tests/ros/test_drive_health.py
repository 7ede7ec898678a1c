"""The reader of the controller's per-drive statuses against statuses built as the controller builds them."""
from __future__ import annotations

import math

from crosshead_ros import diagnostics as diag
from crosshead_ros.drive_health import drive_health, faulted_drives, faulted_encoders, status_time

NAMES = ("drive_1", "drive_2", "drive_3", "drive_4")


def _array(node="controller_node"):
    statuses = [diag.status(node, "control", "warn", "running idc with torque_loss on drive_2", {"faults": 2})]
    for i, name in enumerate(NAMES):
        values = {"encoder": "left out" if i == 3 else "in use", "drive": "commanded zero" if i == 1 else "in use"}
        if i in (1, 3):
            values.update({"kind": "torque_loss" if i == 1 else "encoder_jump", "time_detected": f"{1.0 + i:.6f}"})
            statuses.append(diag.status(node, name, "error", "fault", values))
        else:
            statuses.append(diag.status(node, name, "ok", "no fault", values))
    return _plain(statuses)


def _plain(statuses):
    from diagnostic_msgs.msg import DiagnosticArray
    msg = DiagnosticArray()
    msg.status = statuses
    return msg


def test_reads_faulted_drives_and_encoders():
    health = drive_health(_array(), NAMES)
    assert health is not None
    assert faulted_drives(health) == [1]
    assert faulted_encoders(health) == [3]
    assert health[1].kind == "torque_loss" and health[1].time_detected == 2.0
    assert health[3].kind == "encoder_jump" and not health[3].encoder_in_use and health[3].drive_in_use
    assert not health[0].faulted and math.isnan(health[0].time_detected)


def test_other_nodes_diagnostics_are_not_read():
    assert drive_health(_array(node="sim_node"), NAMES) is None
    assert drive_health(_plain([]), NAMES) is None


def test_the_statuses_stamp_is_the_loops_time():
    msg = _array()
    assert status_time(msg) is None                 # unset: the reader uses its own clock
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1, 250_000_000
    assert status_time(msg) == 1.25
