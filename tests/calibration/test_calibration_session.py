"""The calibration session on its own (no ROS): batches by stamps, solves handled in order,
adoption and the apply queues, the lockstep horizon, the final solve and the YAML it writes.

The readings are the default plant's along the first 10 s of the `calibration_legacy` scenario,
stamped every 2 ms; ``Lockstep`` drives a session as the suite does: a state goes in only
while its stamp is below the session's horizon (the sim holds the others), and the targets
answer their calls later, in order.
"""
import collections
import concurrent.futures
import os
import random
import time

import numpy as np
import pytest
import yaml

from crosshead_calibration import settings as cfg
from crosshead_calibration.sampling import encoder_samples
from crosshead_calibration.session import HORIZON_NEVER_NS, CalibrationSession, InlineRunner
from crosshead_calibration.solver_process import PipelineProcess, SolverProcessError
from crosshead_model.geometry import load_robot
from crosshead_model.plant import load_plant
from crosshead_ros.errors import InputError

TS_NS = 2_000_000
S = 1_000_000_000
PERIOD_NS = S // 2
DELAY_NS = S
TARGETS = ("controller_node", "planner_node")
#: The status keys, in their order on /diagnostics (``crosshead run`` waits for ``final``).
STATUS_KEYS = (
    "state", "status", "final", "sim_time", "samples_fit", "samples_held_out", "samples_kept", "duplicates_skipped",
    "repeats_skipped", "missing_readings", "repeated_stamps", "joint_states_received", "malformed_joint_states",
    "malformed_poses", "last_malformed", "lost_joint_states", "unmatched_dropped", "ignored_after_final",
    "rejected_samples", "rank", "condition_number", "observability_O1", "min_singular_value", "residual_scale",
    "outliers", "held_out_error_urad", "held_out_error_current_model_urad", "last_change_std", "converged", "solves",
    "solves_queued", "estimates_published", "adopted", "applied", "apply_refused", "solve_s", "solve_errors",
    "internal_errors", "last_internal_error")


@pytest.fixture(scope="module")
def readings(scenario_poses):
    """5000 states (10 s): enough for an estimate to be adopted with a 0.5 s period."""
    return encoder_samples(load_plant(), scenario_poses[:5000])


def final_ns(readings):
    return (len(readings) - 1) * TS_NS


def make_session(readings=None, *, runner=None, available=TARGETS, **changes):
    values = {**cfg.defaults(), "estimate_period": 0.5, "min_samples": 1000, "apply_delay": 1.0,
              "final_time": 0.0 if readings is None else final_ns(readings) * 1e-9, **changes}
    cfg.validate(values)
    up = set(available)
    session = CalibrationSession(values, load_robot(), runner=runner or InlineRunner(),
                                 is_available=lambda target: target in up)
    session.up = up                 # the test changes which targets are there
    return session


class SlowRunner(concurrent.futures.ThreadPoolExecutor):
    """One worker whose solves take a random extra 0 .. 30 ms."""

    def __init__(self, seed):
        super().__init__(max_workers=1)
        self._pauses = random.Random(seed)

    def submit(self, fn, /, *args):
        pause = self._pauses.uniform(0.0, 0.03)
        return super().submit(lambda: time.sleep(pause) or fn(*args))


class Lockstep:
    """Feeds stamped readings to a session as the lockstep loop does and plays the targets.

    Args:
        session: the session.
        answer_rng: None: every call is answered at once; else each outstanding call is
            answered with probability 0.3 per step (in order per target).
        refuse: targets that refuse every call, with this reason.
    """

    def __init__(self, session, *, answer_rng=None, refuse=None):
        self.session = session
        self.waited = set(session.up)          # the targets there when estimates are adopted
        self.rng = answer_rng
        self.refuse = refuse or {}
        self.horizons, self.estimates, self.calls, self.solved = [], [], [], []
        self.outstanding = collections.defaultdict(collections.deque)
        self.take(session.start())

    def take(self, actions):
        self.estimates += [tuple(e) for e in actions.estimates]
        self.horizons += actions.horizons
        self.solved += actions.solved
        for call in actions.calls:
            self.calls.append(call)
            self.outstanding[call.target].append(call)
        self.check()

    def check(self):
        # the horizon never passes the apply time of a call a waited-for target has not answered
        for target, queue in self.outstanding.items():
            for call in queue if target in self.waited else ():
                assert self.session.horizon_ns <= call.close_ns + DELAY_NS, (call, self.session.horizon_ns)

    def answer(self):
        for target, queue in self.outstanding.items():
            if queue and (self.rng is None or self.rng.random() < 0.3):
                call = queue.popleft()
                reason = self.refuse.get(target)
                self.take(self.session.answered(target, call.close_ns, reason is None, reason or ""))

    def run(self, readings, *, timeout=60.0):
        """Every reading, then until the final solve's calls are answered."""
        deadline = time.monotonic() + timeout
        k = 0
        while time.monotonic() < deadline:
            if k < len(readings) and k * TS_NS < self.session.horizon_ns:
                self.take(self.session.joint_state(k * TS_NS, readings[k]))
                k += 1
            else:
                if k == len(readings) and self.session.final_done and not any(self.outstanding.values()):
                    return self
                self.take(self.session.poll())
                time.sleep(0.0005)
            self.answer()
        raise AssertionError(f"stuck at state {k}, horizon {self.session.horizon_ns}")


# -- batches by stamps -------------------------------------------------------------------------------
def test_batches_close_on_the_stamp_grid_and_each_solve_gives_one_estimate_in_order(readings):
    session = make_session(apply=False)
    closed, estimates = [], []
    for k, r in enumerate(readings[:1500]):            # 0 .. 2.998 s
        actions = session.joint_state(k * TS_NS, r)
        closed += [o.batch.close_ns for o in actions.solved]
        estimates += actions.estimates
        for outcome, estimate in zip(actions.solved, actions.estimates):
            np.testing.assert_array_equal(estimate, np.concatenate([outcome.result.parameters, outcome.result.std]))
    assert closed == [PERIOD_NS * j for j in range(1, 6)]
    assert len(estimates) == 5 and all(e.shape == (56,) for e in estimates)
    counters = session.counters
    assert counters["solves"] == counters["estimates_published"] == 5 and counters["joint_states"] == 1500
    # every kept sample is in a solved batch or waits for the next one
    assert session.collector.pending > 0
    assert counters["kept"] == session.estimator.fit_count + session.estimator.holdout_count + session.collector.pending


def test_refused_input_is_counted_and_changes_nothing(readings):
    session = make_session(apply=False)
    reference = make_session(apply=False)
    for k, r in enumerate(readings[:600]):
        session.joint_state(k * TS_NS, r)
        reference.joint_state(k * TS_NS, r)
        if k == 300:
            session.refused("joint_states", InputError("not_finite", "joint_states.position must be ..."))
            session.joint_state((k - 10) * TS_NS, r)           # a stamp going back
            session.joint_state(k * TS_NS + 100 * S, r)       # one leaping ahead
    counters, expected = session.counters, reference.counters
    assert counters["malformed_joint_states"] == 3 and counters["joint_states"] == expected["joint_states"] + 3
    for key in ("samples", "kept", "solves", "duplicates_skipped"):
        assert counters[key] == expected[key], key
    assert session.last_malformed.startswith("joint_states (bad_stamp):")
    np.testing.assert_array_equal(session.result.parameters, reference.result.parameters)


# -- adoption, apply queues and the horizon --------------------------------------------------------
def test_lockstep_adopts_calls_every_target_once_and_the_horizon_waits_for_their_answers(readings):
    loop = Lockstep(make_session(readings), answer_rng=random.Random(1)).run(readings)
    session = loop.session
    adopted = [o.batch.close_ns for o in loop.solved if o is not None and o.adopted]
    assert adopted and adopted[0] < final_ns(readings) - S          # during the run, not only at the end
    # one call per target per adopted estimate, in order, applied at the closing stamp + apply_delay
    for target in TARGETS:
        mine = [c for c in loop.calls if c.target == target]
        assert [c.close_ns for c in mine] == adopted
        assert all(c.apply_time == (c.close_ns + DELAY_NS) / 1e9 for c in mine)
        assert set(mine[0].parameters) == {f"geometry.{f}" for f in ("base_x", "base_y", "outer_length",
                                                                      "inner_length", "platform_x", "platform_y",
                                                                      "encoder_offset")}
    np.testing.assert_array_equal(np.concatenate([loop.calls[-1].parameters[k] for k in loop.calls[-1].parameters]),
                                  session.current_parameters)
    # the horizon only moves on, sits on the apply-time grid, and holds nothing after the final solve
    assert all(a < b for a, b in zip(loop.horizons, loop.horizons[1:]))
    assert all((h - DELAY_NS) % PERIOD_NS == 0 or h - DELAY_NS == final_ns(readings) for h in loop.horizons[:-1])
    assert loop.horizons[-1] == HORIZON_NEVER_NS
    assert session.horizon_ns == HORIZON_NEVER_NS and session.final_done
    assert session.counters["adopted"] == session.counters["applied"] == len(adopted)
    assert all(v.startswith("applied (from t = ") for v in session.apply_status.values())


def test_the_horizons_estimates_and_calls_depend_on_the_input_only_not_on_solve_or_answer_timing(readings):
    fast = Lockstep(make_session(readings)).run(readings)
    runner = SlowRunner(seed=3)
    try:
        slow = Lockstep(make_session(readings, runner=runner), answer_rng=random.Random(7)).run(readings)
    finally:
        runner.shutdown()
    assert len(fast.horizons) > 20 and fast.horizons == slow.horizons
    assert len(fast.estimates) >= 20 and fast.estimates == slow.estimates        # bit for bit
    assert fast.calls and fast.calls == slow.calls
    assert fast.session.counters == slow.session.counters


def test_a_target_that_is_not_there_is_not_waited_for_and_gets_its_call_when_it_comes(readings):
    session = make_session(readings, available=("controller_node",))
    loop = Lockstep(session).run(readings)
    assert loop.calls and {c.target for c in loop.calls} == {"controller_node"}
    assert session.queued_calls("planner_node") == session.counters["applied"] >= 1
    assert session.apply_status["planner_node"] == "waiting for the node"
    session.up.add("planner_node")
    loop.take(session.poll())
    late = [c for c in loop.calls if c.target == "planner_node"]
    assert len(late) == 1 and late[0].close_ns == loop.calls[0].close_ns      # the oldest first, one at a time
    loop.answer()
    assert len([c for c in loop.calls if c.target == "planner_node"]) == min(2, session.counters["applied"])


def test_a_refusal_is_an_answer_counted_and_reported_and_a_failed_call_is_sent_again(readings):
    session = make_session(readings)
    calls, k = [], 0
    while not calls:
        calls += session.joint_state(k * TS_NS, readings[k]).calls
        k += 1
    first = {c.target: c for c in calls}
    assert set(first) == set(TARGETS)
    held = session.horizon_ns
    assert held == first["controller_node"].close_ns + DELAY_NS
    session.call_failed("controller_node", first["controller_node"].close_ns, "service went away")
    assert session.apply_status["controller_node"] == "call failed: service went away"
    assert session.horizon_ns == held                    # still waited for
    assert session.poll().calls == [first["controller_node"]]          # sent again, the same call
    assert session.poll().calls == []                                  # one call in flight at a time
    session.answered("controller_node", first["controller_node"].close_ns, True)
    assert session.horizon_ns == held                    # the planner has not answered yet
    actions = session.answered("planner_node", first["planner_node"].close_ns, False, "leg 2 unreachable")
    assert session.horizon_ns > held and actions.horizons == [session.horizon_ns]
    status = session.status()
    assert status.level == "warn" and session.counters["apply_refused"] == 1
    assert "planner_node refused: leg 2 unreachable" in status.message and "controller_node applied" in status.message


def test_a_target_taken_off_the_list_is_no_longer_waited_for(readings):
    session = make_session(readings)
    k = 0
    while not session.queued_calls():
        session.joint_state(k * TS_NS, readings[k])
        k += 1
    held = session.horizon_ns
    actions = session.configure({**session.values, "target_nodes": []})
    assert session.horizon_ns > held and actions.horizons == [session.horizon_ns]
    assert session.targets == [] and session.apply_status == {}


def test_with_apply_off_the_horizon_holds_nothing_and_the_adopted_estimate_is_written(readings, tmp_path):
    output = tmp_path / "calibrated.yaml"
    session = make_session(readings, apply=False, output_file=str(output))
    loop = Lockstep(session).run(readings)
    assert loop.horizons == [HORIZON_NEVER_NS] and loop.calls == []
    assert session.counters["adopted"] >= 1 and session.counters["applied"] == 0
    assert "last estimate adopted (apply is false)" in session.status().message
    # the YAML is the next run's model, with datum and covariance
    robot = load_robot(output)
    np.testing.assert_allclose(robot.geometry.to_vector(), session.current_parameters, rtol=0, atol=1e-12)
    section = yaml.safe_load(output.read_text())["calibration"]
    assert np.array(section["covariance"]).shape == (28, 28) and len(section["std"]) == 28
    assert set(section["datum"]) == {"base_x[1]", "base_y[1]", "base_x[2]", "base_y[2]", "platform_x[1]",
                                     "platform_y[1]", "platform_y[3]"}
    assert section["samples"]["fit"] > 1000 and section["rank"] == 21


# -- the final solve --------------------------------------------------------------------------------
def test_the_final_solve_closes_at_final_time_with_every_sample_and_later_input_is_ignored(readings):
    cut = 1700
    session = make_session(readings[:cut], estimate_period=1.0, available=())     # nothing to wait for
    for k in range(cut):
        actions = session.joint_state(k * TS_NS, readings[k])
    assert actions.publish_status and actions.solved[-1].batch.final and session.final_done
    assert session.final_time_s == pytest.approx((cut - 1) * TS_NS * 1e-9)
    assert actions.horizons[-1] == HORIZON_NEVER_NS == session.horizon_ns
    kept = session.counters["kept"]
    assert session.result.fit_samples + session.result.holdout_samples == kept
    # solves at 1, 2 and 3 s, then the final one
    assert session.counters["solves"] == 4
    for k in range(cut, cut + 20):
        assert session.joint_state(k * TS_NS, readings[k]).estimates == []
    session.refused("joint_states", InputError("wrong_names", "joint_states names must be ..."))
    counters = session.counters
    assert counters["ignored_after_final"] == 21 and counters["malformed_joint_states"] == 0
    assert counters["kept"] == kept and counters["solves"] == 4
    again = session.close()                              # once only, but the status is published
    assert again.publish_status and again.estimates == []
    values = session.status().values
    assert tuple(values) == STATUS_KEYS and values["final"] == "True"
    assert session.status().message.startswith(f"final estimate at t = {(cut - 1) * TS_NS * 1e-9:.3f} s")


def test_close_without_a_final_time_solves_with_what_came(readings):
    session = make_session(estimate_period=100.0)
    for k in range(600):
        session.joint_state(k * TS_NS, readings[k])
    assert session.counters["solves"] == 0 and session.status().values["final"] == "False"
    actions = session.close()
    assert len(actions.estimates) == 1 and actions.publish_status and session.final_done
    assert session.result.fit_samples + session.result.holdout_samples == session.counters["kept"]
    assert session.horizon_ns == HORIZON_NEVER_NS


def test_a_solver_failure_is_counted_and_the_next_batch_is_solved(readings, monkeypatch):
    session = make_session(apply=False)
    process = session.pipeline.process
    failures = iter([True, False, False])

    def sometimes_failing(batch):
        if next(failures, False):
            raise np.linalg.LinAlgError("SVD did not converge")
        return process(batch)

    monkeypatch.setattr(session.pipeline, "process", sometimes_failing)
    solved = []
    for k in range(800):
        solved += session.joint_state(k * TS_NS, readings[k]).solved
    assert solved[0] is None and all(o is not None for o in solved[1:]) and len(solved) == 3
    assert session.counters["solve_errors"] == 1 and session.counters["solves"] == 2


# -- solves in a child process -----------------------------------------------------------------------
def test_solves_in_a_child_process_give_the_same_run_bit_for_bit(readings):
    in_place = Lockstep(make_session(readings)).run(readings)
    runner = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    session = make_session(readings, runner=runner, solver_process=True)
    try:
        assert isinstance(session.pipeline, PipelineProcess)
        child = session.pipeline._process
        assert child.poll() is None and child.pid != os.getpid()
        remote = Lockstep(session, answer_rng=random.Random(5)).run(readings)
    finally:
        session.shutdown()
    assert child.poll() == 0                    # shutdown ends the child
    assert len(in_place.estimates) >= 20 and remote.estimates == in_place.estimates
    assert remote.horizons == in_place.horizons and remote.calls == in_place.calls
    assert remote.session.counters == in_place.session.counters
    timing = {"solve_s"}                        # wall time of the last solve
    assert ({k: v for k, v in remote.session.status().values.items() if k not in timing}
            == {k: v for k, v in in_place.session.status().values.items() if k not in timing})


def test_a_change_of_apply_min_improvement_reaches_the_child_before_its_next_solve(readings):
    def run(**changes):
        session = make_session(readings, solver_process=changes.pop("solver_process"))
        try:
            outcomes = []
            for k in range(len(readings)):
                if k == 1500:
                    session.configure({**session.values, "apply_min_improvement": 0.99})
                outcomes += session.joint_state(k * TS_NS, readings[k]).solved
            return [(o.adopted, o.holdout) for o in outcomes if o is not None]
        finally:
            session.shutdown()
    in_place, remote = run(solver_process=False), run(solver_process=True)
    assert remote == in_place
    assert not any(adopted for adopted, _ in in_place[-5:])    # nothing is 99 % better


def test_a_failing_or_dead_child_is_a_counted_solve_error_and_the_node_goes_on(readings):
    session = make_session(apply=False, solver_process=True)
    try:
        solved = []
        for k in range(300):
            solved += session.joint_state(k * TS_NS, readings[k]).solved
        assert solved and all(o is not None for o in solved)
        session.pipeline._process.kill()
        session.pipeline._process.wait()
        for k in range(300, 600):
            solved += session.joint_state(k * TS_NS, readings[k]).solved
    finally:
        session.shutdown()
    assert solved[-1] is None
    assert session.counters["solve_errors"] >= 1


def test_the_child_reports_a_solver_exception_as_the_solve_failing_and_takes_the_next_batch(readings):
    session = make_session(apply=False)
    child = PipelineProcess(session.pipeline)
    try:
        with pytest.raises(SolverProcessError, match="AttributeError"):
            child.process(None)                     # not a batch: the pipeline raises in the child
        solved = []
        for k in range(300):
            solved += session.joint_state(k * TS_NS, readings[k]).solved
        assert solved and child.process(solved[0].batch).result.parameters.shape == (28,)
    finally:
        child.close()
    assert child._process.returncode == 0


def test_an_estimate_adopted_too_late_to_take_effect_before_the_end_is_not_sent(readings):
    """With the final time set, an estimate whose apply time is not before it would only race
    the end of the run: it is adopted (and written) but sent to no target, and the status
    says so; the estimates adopted in time are sent as always."""
    delay = 2.0
    session = make_session(readings, apply_delay=delay)
    calls, solved = [], []
    for k, r in enumerate(readings):
        actions = session.joint_state(k * TS_NS, r)
        calls += actions.calls
        solved += [o for o in actions.solved if o is not None]
        for call in actions.calls:
            session.answered(call.target, call.close_ns, True)
    adopted = [o.batch.close_ns for o in solved if o.adopted]
    in_time = [t for t in adopted if t + delay * S < final_ns(readings)]
    print("\nadopted at", [t / S for t in adopted], "sent", sorted({c.close_ns / S for c in calls}))
    assert in_time and len(in_time) < len(adopted)
    for target in TARGETS:
        assert [c.close_ns for c in calls if c.target == target] == in_time
    assert session.counters["applied"] == len(in_time) < session.counters["adopted"]
    assert "adopted too late to apply" in session.status().message
    assert all(v.startswith("applied (from t = ") for v in session.apply_status.values())
