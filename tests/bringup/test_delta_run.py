"""The second robot end to end: `crosshead run --mechanism delta_3prs` through the five nodes,
recorded and reported, equal to the in-process harness to 1e-9 m; `crosshead compare` on it;
and the CLI's refusal of a scenario made for the other robot."""
import json

import numpy as np
import pytest
import yaml

from ros_helpers import crosshead_cli as _crosshead

DURATION = 1.5
SCENARIO, STRATEGY = "delta_helix", "pd_computed_torque"




def _harness():
    from crosshead_bringup.harness import run
    from crosshead_bringup.suite import SCENARIOS
    from crosshead_controller.controller import ControllerSettings
    from crosshead_model.delta_3prs import DELTA_3PRS
    from crosshead_planner.scenarios import plan_scenario

    settings = SCENARIOS[SCENARIO]
    plan = plan_scenario(settings.planner_scenario, period=settings.period, start_time=settings.start_time)
    return run(DELTA_3PRS.load_plant(None, seed=1), plan.trajectory,
               ControllerSettings.for_mechanism(DELTA_3PRS, strategy=STRATEGY, period=settings.period),
               duration=DURATION)


@pytest.fixture(scope="module")
def delta_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "delta"
    proc = _crosshead("run", "--mechanism", "delta_3prs", "--scenario", SCENARIO, "--strategy", STRATEGY,
                      "--duration", str(DURATION), "--seed", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, proc


@pytest.mark.slow
def test_delta_run_leaves_a_report_with_the_z_errors_and_equals_the_harness(delta_run):
    from crosshead_bringup.bag_data import read_suite_bag
    from crosshead_model.delta_3prs import DELTA_3PRS

    out, proc = delta_run
    report = json.loads((out / "report.json").read_text())
    assert report["mechanism"] == "delta_3prs" and report["scenario"] == SCENARIO
    tracking = report["tracking"]
    assert {"e_xy_max_mm", "e_xy_rms_mm", "e_z_max_mm", "e_z_rms_mm", "kinematic_floor_mm"} <= set(tracking)
    assert "e_psi_max_mrad" not in tracking
    # tracked: within 0.1 mm of the kinematic floor (the nominal model's geometry error)
    assert tracking["e_xy_max_mm"] < tracking["kinematic_floor_mm"] + 0.1
    assert tracking["e_z_max_mm"] < tracking["kinematic_floor_z_mm"] + 0.1
    assert report["torque"]["internal_rms_Nm"] == 0.0       # three drives, three DOF: no fighting
    assert 0 < report["torque"]["peak_Nm"] < 50.0
    assert (out / "report.png").stat().st_size > 10_000
    assert "e_z max" in proc.stdout and "force" in proc.stdout
    run_settings = yaml.safe_load((out / "run.yaml").read_text())
    assert run_settings["mechanism"] == "delta_3prs"
    # no redundant drive: the calibration node calibrates from ground_truth/pose instead, and says why
    calibration = report["calibration"]
    assert calibration["estimates"] >= 1 and "external mode (no redundant drive)" in calibration["status"]
    assert calibration["fk_err_um_after"] < calibration["fk_err_um_before"]
    log = (out / "logs" / "calibration_node.log").read_text()
    assert log.count("no redundant drive") == 1

    bag = read_suite_bag(out / "bag", mechanism=DELTA_3PRS)
    harness = _harness()
    truth = bag.ground_truth
    idx = np.clip(np.searchsorted(truth.t, harness.t - 1e-9), 0, len(truth) - 1)
    hit = np.abs(truth.t[idx] - harness.t) < 1e-9
    assert hit.sum() >= harness.t.size - 1
    gap = np.linalg.norm(truth.values[idx[hit]] - harness.pose[hit], axis=1)
    assert gap.max() < 1e-9


def test_compare_runs_the_strategies_on_the_delta(tmp_path):
    from crosshead_bringup.compare import compare, write_comparison

    results = compare("delta_square", ["pd_computed_torque", "pid_cartesian"], duration=1.0)
    for name, (res, m) in results.items():
        assert res.torques.shape[1] == 3 and res.pose.shape[1] == 3, name
        assert m["tracking"]["e_xy_max_mm"] < 2.0 and np.isfinite(m["tracking"]["e_z_max_mm"]), name
    # the model-based law beats the model-free one
    assert (results["pd_computed_torque"][1]["tracking"]["e_xy_max_mm"]
            < results["pid_cartesian"][1]["tracking"]["e_xy_max_mm"])
    paths = write_comparison(results, tmp_path, "delta_square")
    text = paths[0].read_text()
    assert "e_z max [mm]" in text and "peak [N]" in text


def test_a_scenario_of_the_other_robot_is_refused():
    proc = _crosshead("run", "--mechanism", "delta_3prs", "--scenario", "stadium", "--no-report", timeout=60)
    assert proc.returncode == 2
    assert "scenario stadium is a crosshead scenario; delta_3prs runs delta_helix, delta_square" in proc.stderr
