"""`crosshead run` end to end: the suite as separate processes in lockstep, recorded, reported;
and proof that the ROS layer only carries data: the same scenario stepped in-process by the
harness gives the same platform trajectory to 1e-9 m."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ros_helpers import crosshead_cli as _crosshead

VENV_BIN = Path(sys.executable).parent
DURATION = 1.0




@pytest.fixture(scope="module")
def harness_run():
    from crosshead_bringup.harness import run
    from crosshead_controller.controller import ControllerSettings
    from crosshead_model.plant import load_plant
    from crosshead_planner.scenarios import plan_scenario

    plan = plan_scenario("stadium", period=0.002, start_time=0.2)
    return run(load_plant(seed=1), plan.trajectory, ControllerSettings(strategy="idc", period=0.002),
               duration=DURATION)


@pytest.fixture(scope="module")
def process_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "stadium"
    proc = _crosshead("run", "--scenario", "stadium", "--duration", str(DURATION), "--seed", "1",
                      "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, proc


def _bag_truth(bag_dir):
    from crosshead_bringup.bag_data import read_suite_bag
    return read_suite_bag(bag_dir)


def _max_position_gap(bag, harness_run):
    truth = bag.ground_truth
    idx = np.searchsorted(truth.t, harness_run.t)
    idx = np.clip(idx, 0, len(truth) - 1)
    hit = np.abs(truth.t[idx] - harness_run.t) < 1e-9
    assert hit.sum() >= harness_run.t.size - 1      # every step is on the bag
    gap = truth.values[idx[hit], :2] - harness_run.pose[hit, :2]
    return float(np.max(np.linalg.norm(gap, axis=1))), float(np.max(np.abs(truth.values[idx[hit], 2]
                                                                            - harness_run.pose[hit, 2])))


def test_run_leaves_bag_report_and_figures(process_run):
    out, proc = process_run
    assert (out / "bag" / "metadata.yaml").exists() and list((out / "bag").glob("*.mcap"))
    report = json.loads((out / "report.json").read_text())
    for section, keys in {"tracking": ["e_xy_max_mm", "e_xy_rms_mm", "e_psi_max_mrad", "e_psi_rms_mrad",
                                       "kinematic_floor_mm"],
                          "torque": ["peak_Nm", "internal_rms_Nm", "saturated_fraction", "tv_per_s"],
                          "loop": ["rtf", "controller_step_us_p50", "controller_step_us_p99", "missed_steps"],
                          "calibration": ["converged", "param_rms_um_before", "param_rms_um_after",
                                          "fk_err_um_before", "fk_err_um_after", "accuracy_ratio"]}.items():
        assert set(keys) <= set(report[section]), section
    assert report["scenario"] == "stadium" and report["strategy"] == "idc"
    assert report["duration_s"] == pytest.approx(DURATION, abs=0.01)
    # the closed loop really tracked: within 0.2 mm of the kinematic floor
    assert report["tracking"]["e_xy_max_mm"] < report["tracking"]["kinematic_floor_mm"] + 0.2
    assert (out / "report.png").stat().st_size > 10_000
    assert "e_xy max" in proc.stdout
    for name in ("sim_node", "planner_node", "controller_node", "calibration_node", "recorder_node"):
        assert (out / "logs" / f"{name}.log").exists()


def test_ros_run_equals_in_process_harness_to_1e_9_m(process_run, harness_run):
    out, _ = process_run
    gap_xy, gap_psi = _max_position_gap(_bag_truth(out / "bag"), harness_run)
    assert gap_xy < 1e-9 and gap_psi < 1e-9


def test_report_of_the_bag_matches_the_harness_metrics(process_run, harness_run, tmp_path):
    from crosshead_bringup.metrics import metrics
    out, _ = process_run
    proc = _crosshead("report", str(out / "bag"), "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((tmp_path / "report.json").read_text())
    ref = metrics(harness_run)
    for key in ("e_xy_max_mm", "e_xy_rms_mm", "e_psi_max_mrad", "kinematic_floor_mm"):
        assert rep["tracking"][key] == pytest.approx(ref["tracking"][key], rel=1e-6, abs=1e-9)
    assert rep["torque"]["peak_Nm"] == pytest.approx(ref["torque"]["peak_Nm"], rel=1e-9)


def test_single_process_run_gives_the_same_trajectory(harness_run, tmp_path):
    out = tmp_path / "single"
    proc = _crosshead("run", "--scenario", "stadium", "--duration", str(DURATION), "--single-process",
                      "--no-calibration", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    gap_xy, gap_psi = _max_position_gap(_bag_truth(out / "bag"), harness_run)
    assert gap_xy < 1e-9 and gap_psi < 1e-9


def test_bad_arguments_are_refused_with_a_reason(tmp_path):
    proc = _crosshead("run", "--strategy", "telepathy", "--out", str(tmp_path / "x"))
    assert proc.returncode == 2 and "unknown strategy 'telepathy'" in proc.stderr and "idc" in proc.stderr
    proc = _crosshead("report", str(tmp_path / "no_bag"))
    assert proc.returncode == 1 and "not a bag directory" in proc.stderr


def test_compare_writes_table_csv_and_plot(tmp_path):
    proc = _crosshead("compare", "--scenario", "stadium", "--strategies", "idc", "pid_joint",
                      "--duration", "0.6", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    table = (tmp_path / "comparison.md").read_text()
    assert "| idc |" in table and "| pid_joint |" in table
    rows = (tmp_path / "comparison.csv").read_text().strip().splitlines()
    assert len(rows) == 3
    # the naive drive PIDs fight: internal torque far above the centralized law's
    idc, pid = (dict(zip(rows[0].split(","), r.split(","))) for r in rows[1:])
    assert float(pid["internal rms [N m]"]) > 100 * float(idc["internal rms [N m]"]) + 1e-3
    assert (tmp_path / "comparison.png").stat().st_size > 5_000


def test_a_node_that_cannot_start_stops_the_run_and_is_named(tmp_path):
    bad = tmp_path / "plant.yaml"
    bad.write_text("seed: 1\ncolour: red\n")
    proc = _crosshead("run", "--duration", "0.5", "--no-calibration", "--plant", str(bad),
                      "--out", str(tmp_path / "run"))
    assert proc.returncode == 1
    # the drive node starts unconfigured; configuring it fails, and the run says so with the
    # node's own reason, quoted from its log
    assert "/crosshead/sim_node: configure failed" in proc.stderr
    assert "unknown key plant.colour" in proc.stderr


def test_ctrl_c_stops_every_child(tmp_path):
    import signal
    import time

    exe = VENV_BIN / "crosshead"
    env = dict(os.environ, AMENT_PREFIX_PATH=str(Path(sys.prefix)))
    out = tmp_path / "run"
    proc = subprocess.Popen([str(exe), "run", "--duration", "60", "--no-calibration", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        sim_log = out / "logs" / "sim_node.log"
        while time.monotonic() < deadline and not (sim_log.exists() and "lockstep" in sim_log.read_text()):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.3)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted" in err
    # every child has gone: none of the run's executables still runs with this output folder
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out / "params.yaml") not in ps
    assert (out / "bag" / "metadata.yaml").exists()       # the recorder closed its bag


@pytest.mark.slow
def test_free_run_at_real_time_tracks_from_the_first_step_and_reports_its_loop(tmp_path):
    """`--mode free_run`: sim time follows the wall clock; the drives are enabled with the
    controller holding the pose before the reference moves, so the platform tracks within
    the kinematic floor + 0.05 mm over the whole run without saturating, and the fault monitor
    declares nothing; the loop's latency, deadline misses and watchdog trips reach report.json."""
    import yaml
    out = tmp_path / "free"
    proc = _crosshead("run", "--mode", "free_run", "--no-calibration", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((out / "report.json").read_text())
    tracking, loop = report["tracking"], report["loop"]
    assert tracking["e_xy_max_mm"] < tracking["kinematic_floor_mm"] + 0.05
    assert report["torque"]["saturated_fraction"] == 0.0
    assert loop["rtf"] == pytest.approx(1.0, abs=0.05)
    for key in ("latency_us_p50", "latency_us_p99", "latency_us_max", "deadline_misses", "watchdog_trips",
                "overrun_steps", "controller_answer_us_p99", "controller_answers_over_period"):
        assert key in loop, key
    assert loop["latency_us_p50"] <= loop["latency_us_p99"] <= loop["latency_us_max"]
    answered = loop["answered_on_time"] + loop["answered_late"]
    assert answered > 0.9 * (report["duration_s"] - 2.0) / 0.002   # every state of the active loop, about
    assert loop["missed_steps"] == loop["deadline_misses"]
    params = yaml.safe_load((out / "params.yaml").read_text())
    assert params["/crosshead/sim_node"]["ros__parameters"]["mode"] == "free_run"
    assert "horizon_nodes" not in params["/crosshead/sim_node"]["ros__parameters"]          # nothing holds a free run
    assert params["/crosshead/planner_node"]["ros__parameters"]["start_time"] == 2.0
    assert "free run  state -> command" in proc.stdout
    assert (out / "report.png").stat().st_size > 10_000
    # the fault monitor watches a free run too (late answers taken as the commands the drives
    # held) and finds nothing wrong with the healthy plant
    assert params["/crosshead/controller_node"]["ros__parameters"].get("fault_detection", 1.0) == 1.0
    assert report["faults"] == []


@pytest.mark.slow
def test_the_suite_over_emulated_cia402_drives_tracks_as_the_simulated_backend(process_run, tmp_path):
    """`--backend cia402`: the drive node talks CANopen (virtual bus) to four emulated CiA 402
    drives with the plant behind them; in lockstep the tracking is the simulated backend's
    to the bus's resolution (1 mN m torque steps, whole encoder counts)."""
    out = tmp_path / "cia402"
    proc = _crosshead("run", "--scenario", "stadium", "--duration", str(DURATION), "--seed", "1",
                      "--backend", "cia402", "--no-calibration", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    simulated = json.loads((process_run[0] / "report.json").read_text())["tracking"]
    bus = json.loads((out / "report.json").read_text())["tracking"]
    assert abs(bus["e_xy_max_mm"] - simulated["e_xy_max_mm"]) < 1e-3          # within 1 um
    assert abs(bus["e_xy_rms_mm"] - simulated["e_xy_rms_mm"]) < 1e-3
    log = (out / "logs" / "sim_node.log").read_text()
    assert "backend cia402" in log


@pytest.mark.slow
def test_over_cia402_with_the_bus_torque_step_in_the_plant_the_run_is_the_simulated_one(tmp_path):
    """With the plant's torque_resolution at the bus's 1 mN m and rates differenced from whole
    counts, the emulated drives change nothing: the platform moves as with the simulated
    backend to 1e-9 m, step for step."""
    import yaml
    plant = tmp_path / "plant.yaml"
    plant.write_text(yaml.safe_dump({"seed": 1, "velocity_source": "differenced", "torque_resolution": 1e-3}))
    bags = {}
    for backend in ("simulated", "cia402"):
        out = tmp_path / backend
        proc = _crosshead("run", "--scenario", "stadium", "--duration", str(DURATION), "--plant", str(plant),
                          "--backend", backend, "--no-calibration", "--no-report", "--out", str(out))
        assert proc.returncode == 0, proc.stdout + proc.stderr
        bags[backend] = _bag_truth(out / "bag").ground_truth
    a, b = bags["simulated"], bags["cia402"]
    assert len(a) == len(b) > 0.9 * DURATION / 0.002
    np.testing.assert_array_equal(a.t, b.t)
    assert np.abs(a.values - b.values).max() < 1e-9
