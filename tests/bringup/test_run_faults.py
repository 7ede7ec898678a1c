"""`crosshead run --fault`: the options become plant-file entries, checked against the
mechanism; the run's plant file (given or default, with the faults) lands in the run directory
and reaches the drive node; a malformed option is refused with its syntax; end to end the
drive with the fault reports its command and delivers nothing."""
import json

import numpy as np
import pytest
import yaml

from crosshead_bringup.run import listed_faults, parse_fault_options, write_fault_plant
from crosshead_model.errors import GeometryError
from crosshead_model.mechanism import get_mechanism, load_plant_file
from ros_helpers import crosshead_cli as _crosshead


def test_fault_options_become_checked_plant_file_entries():
    entries = parse_fault_options(["torque_loss:2@1.0", "encoder_jump:3@2.0=0.01", "locked:1@0.5+0.25=4"],
                                  "crosshead")
    assert entries == [{"kind": "torque_loss", "drive": 2, "time": 1.0},
                       {"kind": "encoder_jump", "drive": 3, "time": 2.0, "value": 0.01},
                       {"kind": "locked", "drive": 1, "time": 0.5, "duration": 0.25, "value": 4.0}]
    assert parse_fault_options([], "crosshead") == []


@pytest.mark.parametrize("spec, mechanism, message", [
    ("torque_loss", "crosshead", r"--fault torque_loss: 'torque_loss' is not KIND:DRIVE@TIME\[\+DURATION\]\[=VALUE\]"),
    ("torque_loss:2@x", "crosshead", r"is not KIND:DRIVE@TIME\[\+DURATION\]\[=VALUE\] \(e.g. torque_loss:2@1.0"),
    ("torque_loss:4@1.0", "delta_3prs", r"--fault torque_loss:4@1.0: drive must be 1..3, got 4"),
    ("torque_loss:5@1.0", "crosshead", r"drive must be 1..4, got 5"),
    ("melt:1@1.0", "crosshead", r"kind must be one of torque_loss, torque_gain, locked"),
    ("torque_gain:1@1.0", "crosshead", r"--fault torque_gain:1@1.0: value is required for torque_gain"),
    ("encoder_noise:1@1.0+0=1e-4", "crosshead", r"duration must be > 0"),
    ("encoder_freeze:1@1.0=2", "crosshead", r"value is not taken by encoder_freeze"),
])
def test_a_bad_fault_option_is_refused_naming_it(spec, mechanism, message):
    with pytest.raises(ValueError, match=message):
        parse_fault_options([spec], mechanism)


@pytest.mark.parametrize("mechanism", ["crosshead", "delta_3prs"])
def test_the_default_plant_gets_the_faults(tmp_path, mechanism):
    entries = parse_fault_options(["torque_loss:2@0.5", "encoder_dropout:1@0.2+0.1"], mechanism)
    path = tmp_path / "plant.yaml"
    listed = write_fault_plant(path, "", mechanism, entries)
    assert listed == entries
    plant = load_plant_file(path, mechanism=mechanism)
    default = load_plant_file(None, mechanism=mechanism)
    mech = get_mechanism(mechanism)
    np.testing.assert_array_equal(mech.geometry_vector(plant.model), mech.geometry_vector(default.model))
    assert plant.seed == default.seed and plant.failed_effort == default.failed_effort
    assert [f.kind for f in plant.faults] == ["torque_loss", "encoder_dropout"]
    assert path.read_text().startswith("# the default plant of")


def test_a_given_plant_keeps_its_own_faults_first_and_its_nominal_robot(tmp_path):
    from crosshead_model import save_robot
    from crosshead_model.geometry import load_robot
    source = tmp_path / "source"
    source.mkdir()
    save_robot(load_robot(), source / "robot.yaml")
    (source / "plant.yaml").write_text(yaml.safe_dump({"nominal": "robot.yaml", "seed": 4, "failed_effort": "zero",
                                                       "faults": [{"drive": 1, "time": 0.3}]}))
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    entries = parse_fault_options(["torque_gain:3@0.1=0.5"], "crosshead")
    listed = write_fault_plant(run_dir / "plant.yaml", str(source / "plant.yaml"), "crosshead", entries)
    assert listed == [{"kind": "torque_loss", "drive": 1, "time": 0.3}, entries[0]]
    written = yaml.safe_load((run_dir / "plant.yaml").read_text())
    assert written["nominal"] == str(source / "robot.yaml") and written["failed_effort"] == "zero"
    assert load_plant_file(run_dir / "plant.yaml").faults[1].value == 0.5
    assert listed_faults(str(source / "plant.yaml"), "crosshead") == listed[:1]
    assert listed_faults("", "crosshead") == []


def test_a_plant_of_another_mechanism_is_refused(tmp_path):
    (tmp_path / "delta.yaml").write_text(yaml.safe_dump({"mechanism": "delta_3prs"}))
    with pytest.raises(GeometryError, match="describes mechanism 'delta_3prs', not 'crosshead'"):
        write_fault_plant(tmp_path / "plant.yaml", str(tmp_path / "delta.yaml"), "crosshead",
                          parse_fault_options(["torque_loss:1@0.1"], "crosshead"))


def test_a_malformed_fault_is_refused_with_exit_code_2_and_the_syntax(tmp_path):
    out = tmp_path / "run"
    proc = _crosshead("run", "--fault", "torque_loss:2@1.0", "--fault", "torque_loss@2", "--duration", "0.5",
                      "--out", str(out))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "--fault torque_loss@2" in proc.stderr and "KIND:DRIVE@TIME[+DURATION][=VALUE]" in proc.stderr
    assert not out.exists()                                  # refused before anything started
    proc = _crosshead("run", "--mechanism", "delta_3prs", "--fault", "locked:4@1.0", "--duration", "0.5",
                      "--out", str(out))
    assert proc.returncode == 2 and "drive must be 1..3, got 4" in proc.stderr


@pytest.mark.slow
def test_a_run_with_a_torque_loss_reports_the_command_and_the_plant_gets_nothing(tmp_path):
    from crosshead_bringup.bag_data import read_suite_bag
    from crosshead_bringup.harness import run
    from crosshead_controller.controller import ControllerSettings
    from crosshead_model.plant import load_plant
    from crosshead_planner.scenarios import plan_scenario

    out = tmp_path / "faulty"
    proc = _crosshead("run", "--fault", "torque_loss:2@0.5", "--duration", "1.0", "--no-calibration",
                      "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "faults torque_loss:2@0.5" in proc.stdout
    settings = yaml.safe_load((out / "run.yaml").read_text())
    assert settings["faults"] == [{"kind": "torque_loss", "drive": 2, "time": 0.5}]
    assert settings["plant_file"] == str(out / "plant.yaml") and settings["plant_source"] == ""
    plant = load_plant_file(out / "plant.yaml", seed=1)
    assert [(f.kind, f.drive, f.time) for f in plant.faults] == [("torque_loss", 1, 0.5)]

    bag = read_suite_bag(out / "bag")
    efforts, commands = bag.applied_torques, bag.commands
    # the state stamped t_k reports the period from t_(k-1): the command stamped then
    index = np.searchsorted(commands.t, efforts.t - 0.002 + 1e-9) - 1
    after = (efforts.t > 0.5 + 1e-9) & (index >= 0)
    assert after.sum() > 200
    matched = np.abs(commands.t[index[after]] - (efforts.t[after] - 0.002)) < 1e-9
    assert matched.mean() > 0.95
    np.testing.assert_array_equal(efforts.values[after][matched, 1], commands.values[index[after][matched], 1])
    assert np.abs(efforts.values[after][matched, 1]).max() > 0.01          # a command, not zero

    # the plant behind the drive node felt nothing from drive 2: it moved as the faulty plant
    # stepped in-process, not as the healthy one
    trajectory = plan_scenario("stadium", period=0.002, start_time=0.2).trajectory
    control = ControllerSettings(strategy="idc", period=0.002)
    faulty, healthy = (run(p, trajectory, control, duration=1.0) for p in (plant, load_plant(seed=1)))
    truth = bag.ground_truth
    idx = np.clip(np.searchsorted(truth.t, faulty.t), 0, len(truth) - 1)
    hit = np.abs(truth.t[idx] - faulty.t) < 1e-9
    assert hit.sum() >= faulty.t.size - 1
    gap_faulty = np.abs(truth.values[idx[hit]] - faulty.pose[hit]).max()
    gap_healthy = np.abs(truth.values[idx[hit]] - healthy.pose[hit]).max()
    assert gap_faulty < 1e-9 < 1e-6 < gap_healthy

    # the report names the fault, when it was injected and when the controller found it
    report = json.loads((out / "report.json").read_text())
    (fault,) = report["faults"]
    assert (fault["kind"], fault["drive"], fault["time_injected"]) == ("torque_loss", 2, 0.5)
    assert fault["detected_kind"] == "torque_loss" and 0.5 < fault["time_detected"] < 0.6
    assert "fault     torque_loss on drive 2 injected at 0.500 s, detected as torque_loss at" in proc.stdout


@pytest.mark.slow
def test_a_torque_loss_on_stadium_fast_has_the_planner_retime_the_rest(tmp_path):
    from crosshead_bringup.bag_data import read_suite_bag
    from crosshead_planner.retime import DEFAULT_LEAD, switch_knot
    from crosshead_planner.scenarios import plan_scenario

    out = tmp_path / "fast"
    proc = _crosshead("run", "--scenario", "stadium_fast", "--fault", "torque_loss:1@1.0", "--no-calibration",
                      "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    planned = plan_scenario("stadium_fast", period=0.002, start_time=0.2).trajectory
    settings = yaml.safe_load((out / "run.yaml").read_text())
    assert settings["duration_s"] > planned.end_time + 0.3         # long enough for the slower rest
    report = json.loads((out / "report.json").read_text())
    (fault,) = report["faults"]
    assert (fault["detected_kind"], fault["drive"]) == ("torque_loss", 1)
    bag = read_suite_bag(out / "bag")
    first, second = bag.trajectories
    assert first.start_time == pytest.approx(planned.start_time)
    # the re-timed rest takes over at the first knot 40 ms after the state that showed the
    # fault (the loop's time, whatever the planner's), within 50 ms of the detection, and ends
    # later at the same pose
    assert second.start_time == pytest.approx(switch_knot(first, fault["time_detected"] + DEFAULT_LEAD), abs=1e-9)
    assert 0.0 < second.start_time - fault["time_detected"] <= 0.050
    assert second.end_time > first.end_time + 0.2
    np.testing.assert_allclose(second.positions[-1], first.positions[-1], atol=1e-12)
    planner_log = (out / "logs" / "planner_node.log").read_text()
    assert "re-timed from t =" in planner_log and "for drives 2, 3, 4" in planner_log
    tracking = report["tracking"]
    controller_log = (out / "logs" / "controller_node.log").read_text()
    if "received late" not in controller_log:
        # measured in process: 0.1 mm above the floor (8.3 mm without the re-timing)
        assert tracking["e_xy_max_mm"] - tracking["kinematic_floor_mm"] < 1.0
    else:
        # a machine too busy to deliver it in 40 ms of sim time: it took over at once, off
        # the reference by what the slower clock had fallen behind; still in the workspace
        assert tracking["e_xy_max_mm"] < 30.0
