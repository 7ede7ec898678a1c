"""The calibration node's ROS-free parts: message checks, stamp clock, tracker noise, batching by
stamps (pairing in either order), the sequential pipeline and the parameter rules."""
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crosshead_calibration import settings as cfg
from crosshead_calibration.collector import SampleCollector
from crosshead_calibration.estimator import CalibrationEstimator, ConvergenceMonitor
from crosshead_calibration.inputs import (
    MAX_DRIVE_ANGLE,
    REASONS,
    StampClock,
    parse_joint_state,
    parse_pose,
    tracker_noise,
)
from crosshead_calibration.pipeline import CalibrationPipeline
from crosshead_model.geometry import DRIVE_NAMES, load_robot
from crosshead_ros.conversions import stamp_ns
from crosshead_ros.errors import InputError

MS = 1_000_000
BAD = [math.inf, -math.inf, 1e308, -1e308]


def stamp(t_ns=0):
    return SimpleNamespace(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def joint_state(names, positions, velocities=(), efforts=(), t_ns=0):
    """An object with the fields of a sensor_msgs/JointState."""
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp(t_ns)), name=list(names), position=list(positions),
                           velocity=list(velocities), effort=list(efforts))


def pose_msg(position, orientation, t_ns=0):
    """An object with the fields of a geometry_msgs/PoseStamped."""
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp(t_ns)), pose=SimpleNamespace(
        position=SimpleNamespace(**dict(zip("xyz", position))),
        orientation=SimpleNamespace(**dict(zip("xyzw", orientation)))))


# -- joint_states ------------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(names=st.lists(st.sampled_from([*DRIVE_NAMES, "drive_5", ""]), max_size=6),
       positions=st.lists(st.one_of(st.floats(-10.0, 10.0), st.sampled_from([math.nan, *BAD])), max_size=6),
       velocities=st.sampled_from([0, 4, 3]))
def test_joint_states_are_accepted_exactly_when_well_formed_and_nan_is_a_missing_reading(names, positions,
                                                                                        velocities):
    well_formed = (sorted(names) == sorted(DRIVE_NAMES) and len(positions) == 4 and velocities != 3
                   and all(math.isnan(p) or (math.isfinite(p) and abs(p) <= MAX_DRIVE_ANGLE) for p in positions))
    try:
        t_ns, angles = parse_joint_state(joint_state(names, positions, [0.0] * velocities, t_ns=7 * MS))
    except InputError as exc:
        assert not well_formed, exc
        assert exc.reason in REASONS
        return
    assert well_formed and t_ns == 7 * MS
    for name, value in zip(names, positions):
        got = angles[DRIVE_NAMES.index(name)]
        assert (math.isnan(got) and math.isnan(value)) or got == value


def test_a_huge_joint_state_is_refused_by_its_length_with_a_short_message():
    with pytest.raises(InputError, match=r"100000 in all") as info:
        parse_joint_state(joint_state([f"drive_{k}" for k in range(100_000)], np.zeros(100_000)))
    assert info.value.reason == "wrong_names" and len(str(info.value)) < 300
    with pytest.raises(InputError, match="position must have 4 entries, got 100000"):
        parse_joint_state(joint_state(DRIVE_NAMES, np.zeros(100_000)))
    with pytest.raises(InputError, match="effort must have empty or 4 entries, got 100000"):
        parse_joint_state(joint_state(DRIVE_NAMES, np.zeros(4), (), np.zeros(100_000)))


def test_a_joint_state_with_a_bad_stamp_is_refused():
    msg = joint_state(DRIVE_NAMES, np.zeros(4))
    msg.header.stamp.nanosec = 1_000_000_000
    with pytest.raises(InputError, match="nanosec") as info:
        parse_joint_state(msg)
    assert info.value.reason == "bad_stamp"


# -- poses -------------------------------------------------------------------------------------------
def quaternion(psi):
    return (0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2))


@pytest.mark.parametrize("psi", [0.0, 0.3, -0.5, 3.0, -3.0])
def test_a_pose_and_its_negated_quaternion_give_the_same_psi(psi):
    q = quaternion(psi)
    t_ns, a = parse_pose(pose_msg((0.01, -0.02, 0.0), q, t_ns=4 * MS))
    _, b = parse_pose(pose_msg((0.01, -0.02, 0.0), tuple(-v for v in q)))
    assert t_ns == 4 * MS
    np.testing.assert_allclose(a, [0.01, -0.02, psi], atol=1e-15)
    assert b[2] == pytest.approx(a[2], abs=1e-12)


@pytest.mark.parametrize("position, orientation, reason", [
    ((math.nan, 0.0, 0.0), quaternion(0.0), "not_finite"),
    ((0.0, math.inf, 0.0), quaternion(0.0), "not_finite"),
    ((0.0, 0.0, 0.0), (0.0, 0.0, math.nan, 1.0), "not_finite"),
    ((1e308, 0.0, 0.0), quaternion(0.0), "out_of_range"),
    ((0.0, -11.0, 0.0), quaternion(0.0), "out_of_range"),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), "bad_orientation"),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.5, 0.5), "bad_orientation"),
    ((0.0, 0.0, 0.0), (0.6, 0.0, 0.0, 0.8), "bad_orientation"),
])
def test_malformed_poses_are_refused_with_a_reason(position, orientation, reason):
    with pytest.raises(InputError) as info:
        parse_pose(pose_msg(position, orientation))
    assert info.value.reason == reason


# -- stamps and noise ------------------------------------------------------------------------------------
def test_stamp_clock_takes_repeats_and_refuses_going_back_jumps_and_negative_stamps():
    clock = StampClock("joint_states", max_jump_ns=10 * 1000 * MS)
    assert clock.advance(5 * MS) is False and clock.advance(5 * MS) is True
    assert clock.advance(7 * MS) is False
    for bad, text in ((6 * MS, "before the last one"), (7 * MS + 10_001 * MS, "max_stamp_jump"), (-1, ">= 0")):
        with pytest.raises(InputError, match=text) as info:
            clock.advance(bad)
        assert info.value.reason == "bad_stamp" and clock.last_ns == 7 * MS       # nothing changed
    with pytest.raises(InputError, match="nanosec"):
        stamp_ns(SimpleNamespace(sec=1, nanosec=1_000_000_000))
    assert stamp_ns(SimpleNamespace(sec=2, nanosec=5)) == 2_000_000_005


def test_tracker_noise_depends_on_seed_and_stamp_only():
    sigma = np.array([1e-5, 1e-5, 1e-4])
    a = tracker_noise(3, 4 * MS, sigma)
    np.testing.assert_array_equal(a, tracker_noise(3, 4 * MS, sigma))
    assert not np.array_equal(a, tracker_noise(3, 6 * MS, sigma))
    assert not np.array_equal(a, tracker_noise(4, 4 * MS, sigma))
    draws = np.array([tracker_noise(1, k, sigma) for k in range(2000)]) / sigma
    assert abs(draws.std() - 1.0) < 0.1


# -- batching by stamps ------------------------------------------------------------------------------------
def moving(k):
    """Readings that move 1 mrad per step on every drive."""
    return np.full(4, 1e-3 * k)


def test_batches_close_at_the_first_stamp_on_or_after_each_due_time_and_a_gap_skips_due_times():
    c = SampleCollector(estimate_period_ns=10 * MS, min_step=0.0)
    closed = []
    for t in [0, 4, 8, 10, 12, 19, 20, 53, 55, 60]:
        batch = c.add_state(t * MS, moving(t))
        if batch is not None:
            closed.append((batch.close_ns // MS, (batch.stamps // MS).tolist()))
    assert closed == [(10, [0, 4, 8, 10]), (20, [12, 19, 20]), (53, [53]), (60, [55, 60])]
    assert c.counters["samples"] == 10 and not c.finished


def test_missing_readings_repeats_and_duplicates_are_counted_and_skipped_but_keep_sim_time():
    c = SampleCollector(estimate_period_ns=10 * MS, min_step=5e-4)
    c.add_state(0, moving(0))
    c.add_state(0, moving(0))                              # re-publish
    c.add_state(4 * MS, np.array([np.nan, 0.1, 0.2, 0.3]))   # dropout of drive 1
    c.add_state(6 * MS, moving(0) + 1e-4)                  # moved too little
    batch = c.add_state(10 * MS, np.array([0.5, np.nan, np.nan, 0.5]))
    assert batch is not None and batch.close_ns == 10 * MS and len(batch.angles) == 1
    assert c.counters == {"samples": 4, "kept": 1, "duplicates_skipped": 1, "repeats_skipped": 0,
                          "missing_readings": 2, "repeated_stamps": 1, "unmatched_dropped": 0,
                          "ignored_after_final": 0}


def test_readings_kept_before_are_skipped_from_the_encoders_alone_but_not_with_a_measured_pose():
    """A motion repeated on the same time grid reads the same counts again: from the
    encoders alone they tell nothing new and are skipped (counted apart from the samples
    too close to the last kept one); a reading one count away is new and kept. With a
    measured pose each repeat carries a new pose measurement and is kept."""
    lap = [moving(t) for t in range(0, 20, 2)]
    c = SampleCollector(estimate_period_ns=1000 * MS, min_step=5e-4)
    for k, angles in enumerate(lap + lap):
        c.add_state(2 * k * MS, angles)
    c.add_state(40 * MS, lap[3] + np.array([0.0, 0.0, 2.4e-5, 0.0]))
    # the repeat of the last kept reading is (also) too close to it
    assert c.counters["kept"] == len(lap) + 1 and c.counters["repeats_skipped"] == len(lap) - 1
    assert c.counters["duplicates_skipped"] == 1
    external = SampleCollector(estimate_period_ns=1000 * MS, min_step=5e-4, external=True)
    for k, angles in enumerate(lap + lap):
        external.add_state(2 * k * MS, angles)
        external.add_pose(2 * k * MS, np.array([0.0, 0.0, 1e-3 * k]))
    assert external.counters["kept"] == 2 * len(lap) and external.counters["repeats_skipped"] == 0


def test_the_final_batch_closes_at_final_time_and_later_input_is_ignored():
    c = SampleCollector(estimate_period_ns=10 * MS, min_step=0.0, final_time_ns=15 * MS)
    batches = [c.add_state(t * MS, moving(t)) for t in range(0, 30, 2)]
    closed = [b for b in batches if b is not None]
    assert [(b.close_ns // MS, b.final, len(b.angles)) for b in closed] == [(10, False, 6), (16, True, 3)]
    assert c.finished and c.counters["ignored_after_final"] == 6 and c.close() is None


def test_close_makes_the_final_batch_with_what_is_pending():
    c = SampleCollector(estimate_period_ns=10 * MS, min_step=0.0)
    for t in (0, 2, 4):
        c.add_state(t * MS, moving(t))
    batch = c.close()
    assert batch.final and batch.close_ns == 4 * MS and len(batch.angles) == 3
    assert c.add_state(6 * MS, moving(6)) is None and c.counters["ignored_after_final"] == 1


@settings(max_examples=60, deadline=None)
@given(order=st.lists(st.booleans(), min_size=120, max_size=120), repeats=st.sets(st.integers(0, 59), max_size=10))
def test_external_pairing_gives_the_same_batches_whichever_stream_comes_first(order, repeats):
    """60 stamps, each state and pose once (some twice), streams merged in any order that keeps
    each stream's own order: the batches are those of states and poses arriving together."""
    def run(arrivals):
        c = SampleCollector(estimate_period_ns=10 * MS, min_step=0.0, external=True)
        out = []
        for kind, k in arrivals:
            add = c.add_state if kind == "state" else c.add_pose
            batch = add(k * 2 * MS, moving(k) if kind == "state" else np.array([k, -k, 0.0]))
            if batch is not None:
                out.append((batch.close_ns, batch.angles.tolist(), batch.poses.tolist()))
        out.append(c.close())
        return out[:-1], out[-1].angles.tolist(), c.counters
    states = [("state", k) for k in range(60) for _ in range(2 if k in repeats else 1)]
    poses = [("pose", k) for k in range(60) for _ in range(2 if k in repeats else 1)]
    merged, i, j = [], 0, 0
    for take_state in order + [True] * len(states) + [False] * len(poses):
        if take_state and i < len(states):
            merged.append(states[i])
            i += 1
        elif not take_state and j < len(poses):
            merged.append(poses[j])
            j += 1
    together = [a for k in range(60) for a in (("state", k), ("pose", k))]
    got, expected = run(merged), run(together)
    assert got[:2] == expected[:2]
    assert got[2]["samples"] == 60 and got[2]["unmatched_dropped"] == 0


def test_external_partners_that_never_come_are_forgotten_once_a_later_sample_completes():
    c = SampleCollector(estimate_period_ns=10 * MS, min_step=0.0, external=True)
    c.add_state(0, moving(0))            # its pose never comes
    c.add_pose(2 * MS, np.zeros(3))      # its state never comes
    c.add_pose(4 * MS, np.zeros(3))
    c.add_state(4 * MS, moving(4))
    assert c.counters["samples"] == 1 and c.counters["unmatched_dropped"] == 2


# -- the pipeline ------------------------------------------------------------------------------------------
def make_pipeline():
    model = load_robot()
    estimator = CalibrationEstimator(model.geometry, encoder_resolution=model.encoder_resolution)
    return CalibrationPipeline(estimator, ConvergenceMonitor(min_samples=100), model.geometry.to_vector(),
                               apply_min_improvement=0.05)


def test_an_empty_batch_is_solved_only_when_it_can_matter_and_the_final_one_always():
    pipeline = make_pipeline()
    c = SampleCollector(estimate_period_ns=10 * MS, min_step=0.0)
    c.add_state(0, np.full(4, np.nan))
    empty = c.add_state(10 * MS, np.full(4, np.nan))
    assert len(empty.angles) == 0 and pipeline.process(empty) is None        # nothing to solve yet
    final = c.close()
    outcome = pipeline.process(final)
    assert outcome is not None and outcome.result.message == "no samples" and not outcome.adopted


def test_an_adopted_estimate_becomes_the_model_later_solves_are_compared_with(scenario_poses):
    from crosshead_calibration.sampling import encoder_samples
    from crosshead_model.plant import load_plant
    readings = encoder_samples(load_plant(), scenario_poses)
    pipeline, c = make_pipeline(), SampleCollector(estimate_period_ns=500 * MS, min_step=5e-4)
    nominal = pipeline.current_parameters.copy()
    adopted, compared, spread = None, [], pipeline.current_spread
    for k, r in enumerate(readings):
        batch = c.add_state(k * 2 * MS, r)
        outcome = pipeline.process(batch) if batch is not None else None
        if outcome is None:
            continue
        reference = nominal if adopted is None else adopted
        # the current model of each comparison: nominal until an estimate is adopted, then that one
        compared.append(outcome.holdout[1] == pipeline.estimator.holdout_error(reference)[0])
        if outcome.adopted:
            # better on the held-out samples, or no worse there with stds 5 % smaller
            assert outcome.state == "converged" and outcome.holdout[0] <= outcome.holdout[1]
            assert outcome.holdout[0] < 0.95 * outcome.holdout[1] or outcome.spread < 0.95 * spread
            adopted, spread = outcome.result.parameters.copy(), outcome.spread
            np.testing.assert_array_equal(pipeline.current_parameters, adopted)
    assert adopted is not None and all(compared) and len(compared) >= 10


# -- parameters -----------------------------------------------------------------------------------------
def test_the_defaults_are_valid_and_match_the_config_file():
    from pathlib import Path

    import yaml
    cfg.validate(cfg.defaults())
    path = Path(__file__).resolve().parents[2] / "calibration_node" / "config" / "calibration.yaml"
    node = yaml.safe_load(path.read_text())["calibration_node"]["ros__parameters"]

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out
    assert flat(node) == cfg.defaults()


@pytest.mark.parametrize("changes, field, text", [
    ({"mode": "laser"}, "mode", "one of self, external"),
    ({"estimate_period": 0.0}, "estimate_period", "a double in 0.01 .. 3600.0, got 0.0"),
    ({"estimate_period": math.nan}, "estimate_period", "got nan"),
    ({"min_samples": 10.5}, "min_samples", "an integer"),
    ({"apply": "yes"}, "apply", "a bool"),
    ({"reject_threshold": 2.0}, "reject_threshold", "more than huber_threshold"),
    ({"target_nodes": ["controller_node", ""]}, "target_nodes", "node names"),
    ({"target_nodes": ["a", "a"]}, "target_nodes", "each node once"),
    ({"target_nodes": ["n"] * 101}, "target_nodes", "at most 100"),
    ({"output_file": "/nonexistent/dir/x.yaml"}, "output_file", "does not exist"),
    ({"output_file": "/tmp"}, "output_file", "the folder"),
])
def test_invalid_settings_name_the_parameter(changes, field, text):
    values = {**cfg.defaults(), **changes}
    with pytest.raises(cfg.SettingsError, match=text) as info:
        cfg.validate(values)
    assert info.value.field == field and f"parameter '{field}'" in str(info.value)
