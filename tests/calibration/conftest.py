"""Calibration tests: make the suite's packages importable from the source tree when the
editable installs are not in the virtual environment (they take precedence when they are)."""

import importlib.util
import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[2]
for _package, _folder in (("crosshead_model", "crosshead_model"), ("crosshead_calibration", "calibration_node"),
                          ("crosshead_planner", "planner_node"), ("crosshead_sim", "sim_node"),
                          ("crosshead_controller", "controller_node"),
                          ("crosshead_bringup", "ros_ws/src/crosshead_bringup")):
    if importlib.util.find_spec(_package) is None:
        sys.path.insert(0, str(_ROOT / _folder))


import numpy as np  # noqa: E402
import pytest  # noqa: E402

#: Sample rate of the kinematic sampler: the control rate of the suite [Hz].
SAMPLE_RATE = 500.0


def calibration_scenario_poses() -> np.ndarray:
    """Poses (N, 3) at 500 Hz along the planner's `calibration_legacy` scenario, as planned for the
    nominal robot; the Lissajous excitation of crosshead_calibration.sampling (60 s) if the
    planner is not importable."""
    from crosshead_calibration.sampling import excitation_poses, poses_from_trajectory
    try:
        from crosshead_model.geometry import load_robot
        from crosshead_planner.planner import plan_path
        from crosshead_planner.scenarios import get_scenario
    except ImportError:
        return excitation_poses(int(60 * SAMPLE_RATE))
    scenario = get_scenario("calibration_legacy")
    plan = plan_path(scenario.path(), scenario.limits, load_robot(), hold=scenario.hold)
    count = int(round(plan.trajectory.duration * SAMPLE_RATE)) + 1
    return poses_from_trajectory(plan.trajectory, count)


@pytest.fixture(scope="session")
def scenario_poses():
    return calibration_scenario_poses()
