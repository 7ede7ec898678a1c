"""The calibration acts on sim time: the same joint_states give the same estimates and the same
apply calls however their arrival is timed and however long a solve takes; the final solve uses
every sample and is reported at once.

Each run has its own Context, calibration node, fake controller and planner. The readings are
the default plant's along the first 10 s of the `calibration_legacy` scenario, with malformed
messages, missing readings (NaN) and re-published states mixed in at fixed places.
"""
import random
import time

import numpy as np
import pytest
from calibration_ros import TS_NS, FakeTarget, Probe, feed, joint_state, scenario_messages
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

import ros_helpers
from crosshead_calibration.calibration_node import CalibrationNode
from crosshead_calibration.estimator import CalibrationEstimator
from crosshead_calibration.sampling import encoder_samples
from crosshead_calibration.session import HORIZON_NEVER_NS
from crosshead_model.plant import load_plant

APPLY_DELAY = 1.0


@pytest.fixture(scope="module")
def run_messages(scenario_poses):
    """The stamped input of one run: 5000 states (10 s) with bad ones mixed in at fixed places."""
    readings = encoder_samples(load_plant(), scenario_poses[:5000])
    rng = np.random.default_rng(11)
    readings[rng.choice(len(readings), 30, replace=False), rng.integers(0, 4, 30)] = np.nan   # dropouts
    messages = scenario_messages(readings)
    for k in sorted(rng.choice(len(readings), 40, replace=False), reverse=True):
        stamp = TS_NS * k
        messages.insert(k + 1, joint_state(readings[k], stamp))                  # a re-publish
        messages.insert(k, joint_state([0.0, 0.0, np.inf, 0.0], stamp))          # malformed
    return messages, (len(readings) - 1) * TS_NS * 1e-9


def calibrate(messages, final_time, *, slow):
    """One run; the estimates, the calls each target received, counters, final status values."""
    rng = np.random.default_rng(5) if slow else None
    with ros_helpers.ros_context(ros_helpers.next_domain_id()) as context:
        node = CalibrationNode(context=context, parameter_overrides=[
            Parameter("estimate_period", value=0.5), Parameter("min_samples", value=1000),
            Parameter("final_time", value=final_time), Parameter("apply_delay", value=APPLY_DELAY),
            Parameter("diagnostics_period", value=0.2)])
        controller = FakeTarget("controller_node", context)
        planner = FakeTarget("planner_node", context)
        probe = Probe(context)
        # the lockstep horizon the node showed when each call reached the controller
        horizons_at_call = []
        controller.node.add_on_set_parameters_callback(
            lambda params: horizons_at_call.append(node.session.horizon_ns) or SetParametersResult(successful=True))
        queued = []
        submit = node.session._submit

        def recording_submit(batch):
            actions = submit(batch)
            queued.append(node.session.solves_queued)
            return actions

        node.session._submit = recording_submit
        with ros_helpers.executor_for(context, node, controller.node, planner.node, probe.node) as executor:
            assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
            assert feed(executor, node, probe.pub, messages, rng=rng)
            assert ros_helpers.spin_until(
                executor, lambda: node.session.final_done and not node.session.queued_calls()
                and len(probe.estimates) == node.session.counters["estimates_published"], timeout_sec=60.0)
            ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3)
            values = probe.status()[1]
        estimates = [tuple(m.data) for m in probe.estimates]
        calls = {name: [{k: (tuple(v) if isinstance(v, list) else v) for k, v in call.items()} for call in target.calls]
                 for name, target in (("controller", controller), ("planner", planner))}
        apply_ns = [round(call["geometry_apply_time"] * 1e9) for call in calls["controller"]]
        # no state stamped at or after an apply time could go out before the controller had it
        assert all(h <= a for h, a in zip(horizons_at_call, apply_ns)), (horizons_at_call, apply_ns)
        assert len(horizons_at_call) == len(apply_ns)
        assert node.session.horizon_ns == HORIZON_NEVER_NS           # after the final solve: holds nothing
        return estimates, calls, node.session.counters, values, max(queued, default=0)


@pytest.mark.timeout(240)
def test_same_input_gives_the_same_estimates_and_apply_calls_however_it_is_timed(run_messages, monkeypatch):
    messages, final_time = run_messages
    fast = calibrate(messages, final_time, slow=False)

    solve = CalibrationEstimator.solve
    pauses = random.Random(3)                 # drawn in the worker thread only

    def slow_solve(self, *args, **kwargs):
        time.sleep(pauses.uniform(0.05, 0.25))
        return solve(self, *args, **kwargs)

    monkeypatch.setattr(CalibrationEstimator, "solve", slow_solve)
    slow = calibrate(messages, final_time, slow=True)

    (est_fast, calls_fast, counts_fast, values_fast, _), (est_slow, calls_slow, counts_slow, values_slow, queued) = \
        fast, slow
    assert queued >= 3                        # solves really piled up behind the input in the slow run
    assert len(est_fast) == len(est_slow) >= 10
    assert est_fast == est_slow               # bit for bit, in the same order
    assert calls_fast == calls_slow
    assert calls_fast["controller"] and calls_fast["controller"] == calls_fast["planner"]
    # applied from the stamp that closed the batch (on the 0.5 s grid, or the final one) + apply_delay
    closings = [call["geometry_apply_time"] - APPLY_DELAY for call in calls_fast["controller"]]
    assert all(c == pytest.approx(round(c / 0.5) * 0.5, abs=1e-9) or c == pytest.approx(final_time, abs=1e-9)
               for c in closings), closings
    assert min(closings) < final_time - 1.0          # one during the run, not only the final one
    assert counts_fast == counts_slow
    assert counts_fast["missing_readings"] == 30 and counts_fast["repeated_stamps"] == 40
    assert counts_fast["malformed_joint_states"] == 40 and counts_fast["solve_errors"] == 0
    for key in ("samples_fit", "samples_held_out", "rank", "condition_number", "held_out_error_urad", "converged",
                "adopted", "status"):
        assert values_fast[key] == values_slow[key], key


@pytest.mark.timeout(120)
def test_the_final_solve_uses_every_sample_is_reported_at_once_and_later_input_is_ignored(ros_context,
                                                                                          run_messages):
    messages, final_time = run_messages
    # up to about 3.3 s, ending on a well-formed state (the malformed ones carry no sample)
    cut = next(c for c in range(1700, 1800) if not np.isinf(messages[c - 1].position).any())
    messages = messages[:cut]
    last = messages[-1].header.stamp
    final_time = last.sec + last.nanosec * 1e-9
    later = scenario_messages(np.zeros((50, 4)) + 0.01 * np.arange(50)[:, None],
                              start_ns=round(final_time * 1e9) + TS_NS)
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("estimate_period", value=1.0), Parameter("final_time", value=final_time),
        Parameter("diagnostics_period", value=60.0)])            # only the final status comes early
    probe = Probe(ros_context)
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, messages)
        assert node.session.final_done and node.session.state != "collecting"
        assert ros_helpers.spin_until(executor, lambda: probe.diagnostics
                                      and len(probe.estimates) == node.session.counters["estimates_published"], 10.0)
        status, values = probe.status()
        assert feed(executor, node, probe.pub, later)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3)
    assert values["final"] == "True" and status.message.startswith(f"final estimate at t = {final_time:.3f} s")
    kept = node.session.counters["kept"]
    assert int(values["samples_kept"]) == kept and int(values["rejected_samples"]) == 0
    assert int(values["samples_fit"]) == kept - int(values["samples_held_out"]) and kept > 1000
    assert node.session.result.fit_samples == int(values["samples_fit"])
    np.testing.assert_array_equal(probe.estimates[-1].data[:28], node.session.result.parameters)
    # solves at 1, 2 and 3 s, then the final one
    assert node.session.counters["solves"] == 4 == len(probe.estimates)
    assert node.session.counters["ignored_after_final"] == len(later) and node.session.counters["kept"] == kept


@pytest.mark.timeout(60)
def test_close_without_a_final_time_solves_with_what_came_and_waits_for_acknowledgment(ros_context, run_messages):
    messages, _ = run_messages
    node = CalibrationNode(context=ros_context, parameter_overrides=[Parameter("estimate_period", value=100.0)])
    probe = Probe(ros_context)
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, messages[:600])
        assert node.session.counters["solves"] == 0 and not node.session.final_done
        assert node.close(timeout=3.0)                   # the probe acknowledged estimate and status
        assert node.session.final_done and node.session.counters["solves"] == 1
        assert ros_helpers.spin_until(executor, lambda: probe.estimates and probe.diagnostics, 5.0)
        assert node.close(timeout=1.0) and node.session.counters["solves"] == 1     # once only
    status, values = probe.status()
    assert values["final"] == "True"
    assert int(values["samples_fit"]) + int(values["samples_held_out"]) == node.session.counters["kept"]
