"""The sim node's loop logic without ROS: command checks, lockstep gate, watchdog, settings."""
import math

import numpy as np
import pytest

from crosshead_ros.conversions import format_stamp, ns_to_stamp, stamp_to_ns
from crosshead_ros.throttle import Throttle
from crosshead_sim import settings as cfg
from crosshead_sim.lockstep import (
    CommandError,
    CommandLatency,
    CommandParser,
    GateAction,
    LockstepGate,
    RingStats,
    Watchdog,
)

NAMES = ["drive_1", "drive_2", "drive_3", "drive_4"]


def test_commands_in_drive_order_and_in_any_order_by_name():
    p = CommandParser()
    np.testing.assert_array_equal(p.joint_state(NAMES, [1.0, 2.0, 3.0, 4.0]), [1, 2, 3, 4])
    np.testing.assert_array_equal(p.joint_state(["drive_3", "drive_1", "drive_4", "drive_2"], [3.0, 1.0, 4.0, 2.0]),
                                  [1, 2, 3, 4])
    # the cached permutation is not reused for another order
    np.testing.assert_array_equal(p.joint_state(["drive_2", "drive_1", "drive_3", "drive_4"], [2.0, 1.0, 3.0, 4.0]),
                                  [1, 2, 3, 4])
    np.testing.assert_array_equal(p.array([0.5, 0.0, -0.5, 1.0]), [0.5, 0.0, -0.5, 1.0])


@pytest.mark.parametrize("names, efforts, reason, text", [
    (NAMES, [1.0, 2.0, 3.0], "wrong_length", "4 entries, got 3"),
    (NAMES, [1.0, math.nan, 3.0, 4.0], "not_finite", "finite"),
    (NAMES, [1.0, math.inf, 3.0, 4.0], "not_finite", "finite"),
    (NAMES[:3], [1.0, 2.0, 3.0], "wrong_names", "once each"),
    (["drive_1", "drive_2", "drive_3", "drive_5"], [1.0] * 4, "wrong_names", "drive_5"),
    (["drive_1", "drive_1", "drive_3", "drive_4"], [1.0] * 4, "wrong_names", "once each"),
    ([], [1.0] * 4, "wrong_names", "once each"),
    (["drive_2", "drive_1", "drive_3", "drive_4"], [1.0] * 3, "wrong_length", "got 3"),
])
def test_malformed_commands_are_refused_with_a_reason(names, efforts, reason, text):
    with pytest.raises(CommandError, match=text) as info:
        CommandParser().joint_state(names, efforts)
    assert info.value.reason == reason


def test_forward_command_checks():
    with pytest.raises(CommandError) as info:
        CommandParser().array([1.0, 2.0])
    assert info.value.reason == "wrong_length"
    with pytest.raises(CommandError) as info:
        CommandParser().array([1.0, 2.0, math.nan, 0.0])
    assert info.value.reason == "not_finite"


def test_stamps_round_trip_and_format():
    assert stamp_to_ns(12, 346_000_000) == 12_346_000_000
    assert ns_to_stamp(12_346_000_000) == (12, 346_000_000)
    assert "12.346000000 s" in format_stamp(12_346_000_000)


def test_gate_republishes_then_gives_up_naming_the_stamp():
    gate = LockstepGate(command_timeout=0.5, stop_timeout=2.0)
    gate.published(0, now=100.0)
    assert gate.accepts(0) and not gate.accepts(2_000_000)
    gate.answered()
    gate.published(2_000_000, now=100.01)
    assert gate.poll(100.3) == GateAction.NONE
    assert gate.poll(100.52) == GateAction.REPUBLISH
    assert gate.poll(100.6) == GateAction.NONE            # the short timer restarted
    assert gate.poll(101.03) == GateAction.REPUBLISH
    assert gate.poll(102.02) == GateAction.GIVE_UP        # 2 s after the first publish of this state
    assert gate.republishes == 2
    message = gate.give_up_message(102.02)
    assert "0.002000000 s" in message and "stop_timeout" in message


def test_gate_waits_for_a_first_controller_unless_start_timeout():
    gate = LockstepGate(command_timeout=0.5, stop_timeout=2.0)
    gate.published(0, now=0.0)
    actions = [gate.poll(t) for t in np.arange(0.05, 60.0, 0.05)]
    assert GateAction.GIVE_UP not in actions
    # before the first answer it re-publishes every start_republish (0.1 s), not every 0.5 s
    assert actions.count(GateAction.REPUBLISH) > 300      # 0.5 s would give 119
    strict = LockstepGate(command_timeout=0.5, stop_timeout=2.0, start_timeout=3.0)
    strict.published(0, now=0.0)
    assert strict.poll(2.9) != GateAction.GIVE_UP
    assert strict.poll(3.0) == GateAction.GIVE_UP
    assert "start_timeout" in strict.give_up_message(3.0)


def test_watchdog_zeroes_an_old_command_once_per_trip():
    dog = Watchdog(timeout_ns=20_000_000)
    np.testing.assert_array_equal(dog.torques(0), np.zeros(4))     # nothing received yet
    assert dog.trips == 0
    dog.hold(np.array([1.0, 2.0, 3.0, 4.0]), now_ns=0)
    np.testing.assert_array_equal(dog.torques(20_000_000), [1, 2, 3, 4])
    np.testing.assert_array_equal(dog.torques(22_000_000), np.zeros(4))
    dog.torques(24_000_000)
    assert dog.trips == 1 and dog.tripped
    dog.hold(np.ones(4), now_ns=30_000_000)
    assert not dog.tripped
    np.testing.assert_array_equal(dog.torques(32_000_000), np.ones(4))
    dog.torques(60_000_000)
    assert dog.trips == 2
    dog.clear()
    np.testing.assert_array_equal(dog.torques(60_000_000), np.zeros(4))


def test_throttle_counts_what_it_suppressed():
    th = Throttle(1.0)
    assert th.ready("a", 0.0) == (True, 0)
    assert th.ready("a", 0.5) == (False, 0)
    assert th.ready("b", 0.5) == (True, 0)         # keys are independent
    assert th.ready("a", 0.7) == (False, 0)
    assert th.ready("a", 1.2) == (True, 2)


def test_ring_stats_percentiles():
    stats = RingStats(size=100)
    assert all(math.isnan(v) for v in stats.percentiles(50))
    for v in range(1000):
        stats.add(float(v))
    assert len(stats) == 100
    assert stats.percentiles(50)[0] == pytest.approx(949.5)


def test_default_settings_are_valid_and_ns_exact():
    values = cfg.defaults()
    cfg.validate(values)
    assert cfg.period_ns(values) == 2_000_000


@pytest.mark.parametrize("field, value, text", [
    ("period", 0.0, "expected 0.0001 .. 1.0, got 0.0"),
    ("period", 0.0020000000001, "whole number of nanoseconds"),
    ("mode", "fast", "lockstep, free_run"),
    ("initial_pose", [0.0, 0.0], "3 finite numbers"),
    ("initial_pose", [0.0, math.nan, 0.0], "3 finite numbers"),
    ("stop_timeout", 0.1, "must be >= command_timeout"),
    ("real_time_factor", math.inf, "finite number"),
    ("seed", -2, "expected -1"),
    ("backend", "", "backend name"),
])
def test_invalid_settings_name_the_field(field, value, text):
    values = cfg.defaults()
    values[field] = value
    with pytest.raises(cfg.SettingsError, match=text) as info:
        cfg.validate(values)
    assert info.value.field == field


# -- free-run latency ----------------------------------------------------------------------------------
TS = 2_000_000


def test_latency_counts_on_time_late_and_never_answered_states():
    lat = CommandLatency(keep=4)
    lat.published(0, 10.000)
    lat.answered(0, 10.0005, current_ns=0)           # 0.5 ms, before the next step: on time
    lat.published(TS, 10.002)
    lat.published(2 * TS, 10.004)                    # state 1 not answered before state 2 came
    lat.answered(TS, 10.0046, current_ns=2 * TS)     # 2.6 ms: late, the sim used an older command
    lat.answered(TS, 10.0047, current_ns=2 * TS)     # a second answer to one state is not counted
    lat.answered(7 * TS, 10.005, current_ns=2 * TS)  # a state never published is not counted
    f = lat.figures()
    assert (f["answered_on_time"], f["answered_late"], f["unanswered"], f["deadline_misses"]) == (1, 1, 0, 1)
    assert f["latency_us_max"] == pytest.approx(2600.0)
    assert f["latency_us_p50"] == pytest.approx(1550.0)
    counts = [int(n) for n in f["latency_histogram"].split()]
    assert len(counts) == CommandLatency.BINS and sum(counts) == 2
    assert counts[2] == 1 and counts[10] == 1        # 0.5 ms and 2.6 ms in 0.25 ms bins
    for k in range(3, 8):                            # states 2..7 go unanswered; the oldest age out
        lat.published(k * TS, 10.0 + 0.002 * k)
    assert lat.figures()["unanswered"] == 2 and lat.figures()["deadline_misses"] == 3


def test_latency_beyond_the_last_bin_lands_in_it():
    lat = CommandLatency()
    lat.published(0, 0.0)
    lat.answered(0, 0.5, current_ns=0)
    assert lat.figures()["latency_histogram"].split()[-1] == "1"
