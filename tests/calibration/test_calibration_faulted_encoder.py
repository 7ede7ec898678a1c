"""The calibration after the controller declares a fault: an encoder it leaves out stops the
collection from FAULT_LOOKBACK before the detection (every sample holds that encoder's
reading, and without it the Crosshead has no redundant encoder), the estimate from the
samples before stays; a drive fault changes nothing but the status. The collector's rule,
the session's, and the node's reading of the controller's per-drive statuses on /diagnostics.
"""
import math

import numpy as np
import pytest
from calibration_ros import TS_NS, Probe, feed, scenario_messages
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter

import ros_helpers
from crosshead_calibration import settings as cfg
from crosshead_calibration.calibration_node import CalibrationNode
from crosshead_calibration.collector import SampleCollector
from crosshead_calibration.sampling import encoder_samples
from crosshead_calibration.scoring import parameter_report
from crosshead_calibration.session import FAULT_LOOKBACK, CalibrationSession, InlineRunner
from crosshead_model.geometry import DRIVE_NAMES, load_robot
from crosshead_model.plant import load_plant
from crosshead_ros import diagnostics, qos
from crosshead_ros.conversions import set_stamp
from crosshead_ros.drive_health import DriveHealth

MS = 1_000_000
S = 1_000_000_000


def moving(k):
    return np.array([0.1, 0.2, 0.3, 0.4]) + 1e-3 * k


def test_the_collector_drops_the_pending_samples_from_the_stop_and_every_later_one():
    c = SampleCollector(estimate_period_ns=10 * MS, min_step=5e-4)
    for k in range(6):                                     # 0 .. 10 ms: closes a batch at 10 ms
        batch = c.add_state(2 * k * MS, moving(k))
    assert batch is not None and len(batch.angles) == 6
    for k in range(6, 9):                                  # 12, 14, 16 ms pending
        assert c.add_state(2 * k * MS, moving(k)) is None
    assert c.stop_from(8 * MS) == 3                        # all three pending; 8 and 10 ms were solved
    assert c.fault_counters == {"dropped_at_fault": 3, "after_fault": 0, "solved_before_stop": 2}
    assert c.counters["kept"] == 6 and c.pending == 0
    assert c.stop_from(9 * MS) == 0 and c.stop_ns == 8 * MS  # a later stop changes nothing
    for k in range(9, 16):                                 # 18 .. 30 ms: batches close, empty
        batch = c.add_state(2 * k * MS, moving(k)) or batch
    assert batch.close_ns == 30 * MS and len(batch.angles) == 0
    assert c.fault_counters["after_fault"] == 7 and c.counters["samples"] == 16 and c.counters["kept"] == 6
    assert c.close().final and c.finished


class Log:
    def __init__(self):
        self.lines = []

    def info(self, text):
        self.lines.append(("info", text))

    def warning(self, text):
        self.lines.append(("warning", text))

    def error(self, text):
        self.lines.append(("error", text))


def health(*, encoder_out=(), drive_out=(), kind="encoder_jump", detected=math.nan):
    return [DriveHealth(i, name, i not in encoder_out, i not in drive_out,
                        kind if i in encoder_out or i in drive_out else "",
                        detected if i in encoder_out or i in drive_out else math.nan)
            for i, name in enumerate(DRIVE_NAMES)]


def make_session(final_s, log):
    values = {**cfg.defaults(), "estimate_period": 2.0, "min_samples": 1000, "apply": False,
              "final_time": final_s}
    cfg.validate(values)
    return CalibrationSession(values, load_robot(), runner=InlineRunner(), log=log)


@pytest.fixture(scope="module")
def readings(scenario_poses):
    """The default plant's readings along 12 s of the `calibration_legacy` scenario, every 2 ms."""
    return encoder_samples(load_plant(), scenario_poses[:6000])


def calibrate(readings, *, notice=None, jump_from=None):
    """A session over the readings; encoder 3 reads 1 mrad more from ``jump_from``;
    ``notice``: (index after which the controller's statuses come, the statuses, their stamp)."""
    phi = np.array(readings)
    if jump_from is not None:
        phi[jump_from:, 2] += 1e-3
    log = Log()
    session = make_session((len(phi) - 1) * TS_NS * 1e-9, log)
    for k, row in enumerate(phi):
        session.joint_state(k * TS_NS, row)
        if notice is not None and k == notice[0]:
            actions = session.controller_health(notice[1], notice[2])
            assert actions.publish_status
    assert session.final_done
    return session, log


def test_an_encoder_fault_stops_the_collection_and_the_estimate_before_it_stays(readings):
    plant = load_plant()
    # encoder 3 jumps at 9.000 s, the controller detects it 4 ms later, its status comes 6 ms later
    jump, detected, notice = 4500, 9.004, 4505
    faulty, log = calibrate(readings, jump_from=jump,
                            notice=(notice, health(encoder_out=(2,), detected=detected), 0))
    stop_ns = round((detected - FAULT_LOOKBACK) * S)
    assert faulty.collector.stop_ns == stop_ns
    counts = faulty.collector.fault_counters
    assert 0 < counts["dropped_at_fault"] <= notice + 1 - stop_ns // TS_NS
    assert counts["after_fault"] == len(readings) - notice - 1 and counts["solved_before_stop"] == 0
    warnings = [text for level, text in log.lines if level == "warning"]
    assert len(warnings) == 1 and "drive_3" in warnings[0] and "no redundant encoder is left" in warnings[0]
    status = faulty.status()
    assert status.level == "warn" and "collection stopped at t = 8.904 s" in status.message
    assert status.values["encoder_faults"] == "drive_3 (encoder_jump at 9.004 s)"
    assert status.values["collection_stopped_at"] == "8.904000" and status.values["drive_faults"] == "0"
    # the same statuses again change nothing and log nothing
    lines = len(log.lines)
    assert not faulty.controller_health(health(encoder_out=(2,), detected=detected), 0).publish_status
    assert len(log.lines) == lines
    # the final estimate is made from the samples before the stop: as good as a run that ended
    # there, and better than one that kept the jumped encoder (whose outlier rejection takes
    # out most, not all, of what the jump does)
    clean, _ = calibrate(readings[:stop_ns // TS_NS])
    kept, _ = calibrate(readings, jump_from=jump)
    truth = plant.model.geometry.to_vector()

    def rms(session):
        return parameter_report(session.result.parameters, truth, plant.nominal.geometry,
                                plant.model.encoder_resolution)["param_rms_um_after"]
    print(f"\nparameter rms [um]: stopped {rms(faulty):.1f}, ended at the stop {rms(clean):.1f}, "
          f"jumped encoder kept {rms(kept):.1f}")
    assert faulty.result.fit_samples == clean.result.fit_samples
    assert rms(faulty) == pytest.approx(rms(clean), rel=0.02)
    assert faulty.result.outliers == clean.result.outliers == 0 and kept.result.outliers > 300
    assert rms(kept) > 1.05 * rms(faulty)


def test_a_status_without_its_time_yet_counts_from_its_stamp_then_from_the_time_detected():
    log = Log()
    session = make_session(0.0, log)
    for k in range(100):
        session.joint_state(k * TS_NS, moving(k))
    session.controller_health(health(encoder_out=(0,), kind=""), 190 * MS)
    assert session.collector.stop_ns == 90 * MS and session.collector.pending == 45
    session.controller_health(health(encoder_out=(0,), detected=0.150), 200 * MS)
    assert session.collector.stop_ns == 50 * MS and session.collector.pending == 25
    assert session.encoder_faults == {0: ("encoder_jump", 0.150)}
    assert len([line for line in log.lines if line[0] == "warning"]) == 1


def test_the_collection_resumes_when_the_controller_trusts_every_encoder_again():
    """The controller's faults cleared (its statuses say every encoder is in use): samples
    are used again from the stamp of those statuses; the stop's gap stays out."""
    log = Log()
    session = make_session(0.0, log)
    for k in range(100):                                   # 0 .. 198 ms
        session.joint_state(k * TS_NS, moving(k))
    session.controller_health(health(encoder_out=(0,), detected=0.150), 200 * MS)
    assert session.collector.stop_ns == 50 * MS and session.collector.pending == 25
    for k in range(100, 200):                              # 200 .. 398 ms: not used
        session.joint_state(k * TS_NS, moving(k))
    assert session.collector.pending == 25 and session.status().level == "warn"
    assert session.controller_health(health(), 400 * MS).publish_status
    assert session.collector.stop_ns is None and session.collector.gaps == [(50 * MS, 400 * MS)]
    assert session.encoder_faults == {} and "resumes from t = 0.400 s" in log.lines[-1][1]
    for k in range(200, 300):                              # 400 .. 598 ms: used again
        session.joint_state(k * TS_NS, moving(k))
    assert session.collector.pending == 125
    assert session.collector.fault_counters["after_fault"] == 100
    assert "collection stopped" not in session.status().message
    # statuses that stay healthy change nothing more
    assert not session.controller_health(health(), 600 * MS).publish_status


def test_a_drive_fault_is_reported_once_and_the_calibration_goes_on():
    log = Log()
    session = make_session(0.0, log)
    for k in range(50):
        session.joint_state(k * TS_NS, moving(k))
    assert session.status().level == "ok" and "drive_faults" not in session.status().values
    assert session.controller_health(health(drive_out=(1,), kind="torque_loss", detected=0.07)).publish_status
    assert not session.controller_health(health(drive_out=(1,), kind="torque_loss", detected=0.07)).publish_status
    for k in range(50, 100):
        session.joint_state(k * TS_NS, moving(k))
    assert session.collector.stop_ns is None and session.collector.pending == 100
    status = session.status()
    assert status.level == "ok" and "drive fault on drive_2 (torque_loss at 0.070 s)" in status.message
    assert status.values["drive_faults"] == "1" and status.values["encoder_faults"] == ""
    assert status.values["samples_after_fault"] == "0"
    assert [level for level, _ in log.lines] == ["info"] and "calibration goes on" in log.lines[0][1]


def controller_statuses(stamp_ns, *, encoder_out=None, detected=0.0, drive_out=None):
    """The controller's per-drive statuses as it publishes them."""
    out = []
    for i, name in enumerate(DRIVE_NAMES):
        values = {"encoder": "left out" if i == encoder_out else "in use",
                  "drive": "commanded zero" if i == drive_out else "in use"}
        if i == encoder_out:
            values.update({"kind": "encoder_freeze", "time_detected": f"{detected:.6f}"})
        elif i == drive_out:
            values.update({"kind": "torque_loss", "time_detected": f"{detected - 0.5:.6f}"})
        out.append(diagnostics.status("controller_node", name, "ok" if values["encoder"] == values["drive"] == "in use"
                                      else "error", "", values))
    msg = DiagnosticArray(status=out)
    set_stamp(msg.header.stamp, stamp_ns)
    return msg


@pytest.mark.timeout(120)
def test_the_node_reads_the_controllers_statuses_on_diagnostics(ros_context, readings):
    part = readings[:2500]
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("estimate_period", value=1.0), Parameter("min_samples", value=500),
        Parameter("final_time", value=(len(part) - 1) * TS_NS * 1e-9), Parameter("diagnostics_period", value=0.2)])
    probe = Probe(ros_context)
    faults = probe.node.create_publisher(DiagnosticArray, "/diagnostics", qos.reliable(10))
    messages = scenario_messages(part)
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0
                                      and faults.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, messages[:1500])
        # healthy statuses and another node's change nothing
        faults.publish(controller_statuses(3 * S))
        other = DiagnosticArray(status=[diagnostics.status("sim_node", "sim", "ok", "", {"encoder": "left out"})])
        faults.publish(other)
        faults.publish(controller_statuses(3 * S, drive_out=1, detected=2.9))
        assert ros_helpers.spin_until(executor, lambda: node.session.drive_faults, 10.0)
        assert node.session.collector.stop_ns is None
        faults.publish(controller_statuses(int(3.01 * S), encoder_out=3, detected=2.998, drive_out=1))
        assert ros_helpers.spin_until(executor, lambda: node.session.encoder_faults, 10.0)
        assert feed(executor, node, probe.pub, messages[1500:])
        assert ros_helpers.spin_until(executor, lambda: node.session.final_done, timeout_sec=60.0)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.5)
        status, values = probe.status()
    print(f"\nnode status: {status.message}")
    assert status.level == status.WARN and "collection stopped at t = 2.898 s" in status.message
    assert values["encoder_faults"] == "drive_4 (encoder_freeze at 2.998 s)"
    assert values["drive_faults"] == "1" and values["drive_faults_seen"] == "drive_2 (torque_loss at 2.400 s)"
    assert int(values["samples_after_fault"]) >= len(part) - 1500
    assert int(values["samples_fit"]) + int(values["samples_held_out"]) == int(values["samples_kept"])
    assert values["final"] == "True"
