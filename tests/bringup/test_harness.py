"""The in-process closed-loop harness and the DESIGN §7 metrics."""
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "controller"))

from controller_helpers import circle_trajectory  # noqa: E402

from crosshead_bringup.harness import run, run_many  # noqa: E402
from crosshead_bringup.metrics import metrics  # noqa: E402
from crosshead_controller.controller import ControllerSettings  # noqa: E402
from crosshead_model.geometry import load_robot  # noqa: E402
from crosshead_model.kinematics import drive_angles  # noqa: E402
from crosshead_model.plant import load_plant, perfect_plant  # noqa: E402


@pytest.fixture(scope="module")
def result():
    return run(load_plant(), circle_trajectory(cruise=0.4), ControllerSettings(strategy="idc"))


def test_run_records_every_series_per_step(result):
    n = result.steps
    traj_end = circle_trajectory(cruise=0.4).end_time
    assert n == int(round((traj_end + 0.2) / 0.002))
    np.testing.assert_allclose(result.t, np.arange(n) * 0.002)
    for name, shape in (("pose", (n, 3)), ("reference", (n, 3)), ("torques", (n, 4)), ("estimated_pose", (n, 3)),
                        ("positions", (n, 4)), ("fk_residual", (n,)), ("saturated", (n, 4)),
                        ("compute_time", (n,)), ("status", (n,))):
        assert getattr(result, name).shape == shape, name
    assert result.error is None and set(result.status) == {"ok"}
    assert np.all(result.compute_time > 0)
    # the reference is the trajectory at the same stamps
    traj = circle_trajectory(cruise=0.4)
    np.testing.assert_allclose(result.reference[:50], traj.sample_many(result.t[:50])[0], atol=1e-12)


def test_metrics_have_the_design_keys_and_sane_values(result):
    m = metrics(result)
    assert set(m) == {"tracking", "torque", "loop"}
    assert {"e_xy_max_mm", "e_xy_rms_mm", "e_psi_max_mrad", "e_psi_rms_mrad", "kinematic_floor_mm",
            "kinematic_floor_psi_mrad"} <= set(m["tracking"])
    assert {"peak_Nm", "internal_rms_Nm", "saturated_fraction", "tv_per_s"} <= set(m["torque"])
    assert {"rtf", "controller_step_us_p50", "controller_step_us_p99", "missed_steps"} <= set(m["loop"])
    t = m["tracking"]
    assert 0 < t["e_xy_rms_mm"] <= t["e_xy_max_mm"] < 1.0
    assert m["loop"]["missed_steps"] == 0 and m["loop"]["rtf"] > 0
    assert m["loop"]["controller_step_us_p50"] <= m["loop"]["controller_step_us_p99"]


def test_kinematic_floor_is_zero_on_a_perfect_plant_and_not_on_the_default():
    traj = circle_trajectory(cruise=0.2)
    perfect = metrics(run(perfect_plant(), traj, ControllerSettings(strategy="idc"), duration=0.8))
    default = metrics(run(load_plant(), traj, ControllerSettings(strategy="idc"), duration=0.8))
    assert perfect["tracking"]["kinematic_floor_mm"] < 1e-6
    assert default["tracking"]["kinematic_floor_mm"] > 0.1


def test_metrics_on_synthetic_series():
    """Known series: error of 1 mm in x and 2 mrad in psi, torques with a known variation and
    a pure null-space part."""
    model = load_robot()
    n = 101
    pose = np.zeros((n, 3))
    ref = np.zeros((n, 3))
    ref[:, 0] = 1e-3
    ref[:, 2] = -2e-3
    phi = np.tile(drive_angles(model.geometry, (0.0, 0.0, 0.0)), (n, 1))
    torques = np.zeros((n, 4))
    torques[:, :] = 0.5 * np.array([1.0, -1.0, 1.0, -1.0])      # null direction at home, |u| = 1
    torques[50:, 0] += 1.0                                       # one step of 1 N m
    sat = np.zeros((n, 4), dtype=bool)
    sat[:10, 0] = True
    series = SimpleNamespace(t=np.arange(n) * 0.01, pose=pose, reference=ref, torques=torques, positions=phi,
                             saturated=sat, compute_time=np.full(n, 1e-4), period=0.01, wall_time=0.5,
                             status=np.full(n, "ok"), nominal=model)
    m = metrics(series)
    assert m["tracking"]["e_xy_max_mm"] == pytest.approx(1.0)
    assert m["tracking"]["e_xy_rms_mm"] == pytest.approx(1.0)
    assert m["tracking"]["e_psi_max_mrad"] == pytest.approx(2.0)
    assert m["tracking"]["kinematic_floor_mm"] < 1e-9
    assert m["torque"]["tv_per_s"] == pytest.approx(1.0 / (n * 0.01))
    assert m["torque"]["peak_Nm"] == pytest.approx(1.5)
    # n = (1, -1, 1, -1)/2 at home: n . u is 1 before the step and 1.5 after
    assert m["torque"]["internal_max_Nm"] == pytest.approx(1.5, rel=1e-6)
    assert m["torque"]["internal_rms_Nm"] == pytest.approx(np.sqrt((50 * 1.0 + 51 * 2.25) / n), rel=1e-6)
    assert m["torque"]["saturated_fraction"] == pytest.approx(10 / n)
    assert m["loop"]["controller_step_us_p50"] == pytest.approx(100.0)
    assert m["loop"]["rtf"] == pytest.approx(n * 0.01 / 0.5)
    window = metrics(series, start=0.0, end=0.5)
    assert window["torque"]["peak_Nm"] == pytest.approx(0.5)


def test_events_run_before_their_step_and_run_many_compares_strategies():
    seen = []
    res = run(load_plant(), None, ControllerSettings(strategy="idc"), duration=0.1,
              events=[(0.05, lambda c: seen.append(c.counters["steps"]))])
    assert seen == [25] and res.events == [0.05]
    both = run_many(load_plant(), circle_trajectory(cruise=0.1), ["idc", "smc"], duration=0.2)
    assert set(both) == {"idc", "smc"} and both["smc"].strategy == "smc"


def test_a_run_that_leaves_the_workspace_stops_with_the_reason():
    """No feedback (zero gains) and a start at 3 m/s: the platform coasts out of its
    workspace; the series end there and the error says why."""
    settings = ControllerSettings(strategy="pid_joint").with_gains("pid_joint", kp=0.0, ki=0.0, kd=0.0)
    res = run(load_plant(), None, settings, duration=1.0, initial_velocity=(3.0, 0.0, 0.0))
    assert res.error is not None and "workspace" in res.error
    assert res.steps < 500 and res.pose.shape == (res.steps, 3)


def test_a_scenario_name_is_planned_at_the_control_period():
    res = run(load_plant(), "stadium", ControllerSettings(strategy="idc"), duration=0.6)
    assert res.error is None and res.steps == 300
    assert np.ptp(res.reference[:, 0]) > 0.01          # the approach to (-0.05, -0.05) has begun
    with pytest.raises(TypeError, match="reference must be"):
        run(load_plant(), 42, ControllerSettings(), duration=0.01)


def test_tracking_is_measured_against_the_plan_not_the_clamped_reference():
    """A plan beyond the soft limit: the controller follows the clamped reference, and the
    metrics show the distance to the plan."""
    from crosshead_model.trajectory import Trajectory
    settings = ControllerSettings(strategy="idc", workspace_upper=(0.005, 0.12, 0.6))
    res = run(load_plant(), Trajectory.hold((0.02, 0.0, 0.0), start_time=0.0), settings, duration=0.5,
              initial_pose=(0.0, 0.0, 0.0))
    assert np.allclose(res.planned[:, 0], 0.02) and np.allclose(res.reference[:, 0], 0.005)
    assert metrics(res)["tracking"]["e_xy_max_mm"] > 14.0
