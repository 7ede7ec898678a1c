"""External-mode calibration of a robot without redundancy, the Delta 3-PRS, through the
mechanism interface alone (no ROS): the generic identification model, what a measured pose
can and cannot see, convergence on a simulated run, and the session running it.

Samples: the default Delta plant (seed 1: platform joints, bar lengths and encoder offsets
off nominal by about 0.3 mm / 0.1 mm, the columns exact) at poses along a Lissajous motion
through its workspace (``sampling.workspace_excitation``), readings from IK of the true
plant quantised at 1 um, measured poses with the tracker noise of ``external.position_sigma``
(10 um).
"""

import pickle

import numpy as np
import pytest
import yaml

from crosshead_calibration import settings as cfg
from crosshead_calibration.estimator import ConvergenceMonitor, EstimatorSettings, MechanismEstimator
from crosshead_calibration.mechanism_identification import LegIdentification, gauge_directions, parameter_names
from crosshead_calibration.pipeline import CalibrationPipeline
from crosshead_calibration.sampling import DistinctSampleFilter, plant_readings, workspace_excitation
from crosshead_calibration.scoring import mechanism_fk_errors, mechanism_parameter_report, workspace_poses
from crosshead_calibration.session import CalibrationSession, InlineRunner
from crosshead_model.delta_3prs import DELTA_3PRS
from crosshead_model.mechanism import get_mechanism, load_robot_file

D = DELTA_3PRS
SIGMA = 1e-5            # the tracker's position noise [m] (external.position_sigma)
TS_NS = 2_000_000
REASON = ("delta_3prs has no redundant drive: encoders alone cannot see its geometry; "
          "calibrating in external mode from ground_truth/pose")


@pytest.fixture(scope="module")
def plant():
    return D.load_plant()


@pytest.fixture(scope="module")
def run(plant):
    """Readings (n, 3) [m] and true poses (n, 3) [m] the node would keep along 60 s at 500 Hz."""
    poses = workspace_excitation(D, plant.model, 30000, duration=60.0)
    readings = plant_readings(plant, poses)
    keep = DistinctSampleFilter(5e-4).select(readings)
    return readings[keep], poses[keep]


def measured(poses, seed=11):
    return poses + np.random.default_rng(seed).normal(size=poses.shape) * SIGMA


# -- the identification model ------------------------------------------------------------------------
def test_leg_residual_derivatives_match_the_closed_form_of_the_delta(plant):
    model = plant.nominal
    ident = LegIdentification(D, model, encoder_sigma=1e-6 / np.sqrt(12), pose_sigma=np.full(3, SIGMA))
    assert ident.separate_legs            # leg i sees drive i's parameters and reading only
    poses = workspace_poses(D, model, 20, seed=3)
    readings = plant_readings(plant, poses)
    d_p, d_phi, d_q, ok = ident.derivatives(D.geometry_vector(model), readings, poses)
    assert ok.all()
    # r_i = |S_i - P_i| - l_i with S_i - P_i = (cx - px - x, cy - py - y, phi - off - z)
    dx = model.column_x - model.platform_x - poses[:, :1]
    dy = model.column_y - model.platform_y - poses[:, 1:2]
    dz = readings - model.encoder_offset - poses[:, 2:3]
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    legs = np.arange(3)
    expected = {"column_x": dx / length, "column_y": dy / length, "platform_x": -dx / length,
                "platform_y": -dy / length, "bar_length": -np.ones_like(dx), "encoder_offset": -dz / length}
    for k, field in enumerate(D.geometry_fields):
        np.testing.assert_allclose(d_p[:, legs, k * 3 + legs], expected[field], atol=2e-6, err_msg=field)
    own = np.zeros((3, 18), dtype=bool)
    own[legs[:, None], legs[:, None] + 3 * np.arange(6)] = True
    assert np.all(d_p[:, ~own] == 0.0)
    np.testing.assert_allclose(np.diagonal(d_phi, axis1=1, axis2=2), dz / length, atol=2e-6)
    np.testing.assert_allclose(d_q, -np.stack([dx, dy, dz], axis=2) / length[..., None], atol=2e-6)


def test_the_whitened_residuals_have_unit_covariance_under_the_measurement_noise(plant):
    """C_k = sigma_e^2 A A^T + B diag(sigma_q^2) B^T really is the residual's covariance."""
    model, sigma_e = plant.model, 3e-6
    ident = LegIdentification(D, model, encoder_sigma=sigma_e, pose_sigma=np.full(3, SIGMA))
    p = D.geometry_vector(model)
    rng = np.random.default_rng(5)
    for q in workspace_poses(D, model, 3, seed=8):
        exact = D.inverse_kinematics(model, q)
        count = 3000
        readings = exact + rng.normal(size=(count, 3)) * sigma_e
        poses = q + rng.normal(size=(count, 3)) * SIGMA
        lin = ident.linearise(p, np.tile(exact, (1, 1)), q[None])
        r, ok = ident.residuals(p, readings, poses)
        e = r @ lin.weight[0].T
        assert ok.all() and lin.ok.all()
        np.testing.assert_allclose(np.cov(e.T), np.eye(3), atol=0.1)
        np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=0.1)


def test_a_measured_pose_sees_everything_but_each_column_moved_with_its_platform_joint(plant, run):
    """The six unobservable directions are the column / platform-joint pairs; the datum (the
    columns) fixes exactly those, so the other 12 are identifiable."""
    readings, poses = run
    ident = LegIdentification(D, plant.nominal, encoder_sigma=1e-6, pose_sigma=np.full(3, SIGMA))
    gauge = gauge_directions(ident, D.geometry_vector(plant.nominal), readings[::50], poses[::50])
    assert gauge.shape == (18, 6)
    names = parameter_names(D)
    pairs = np.zeros((18, 6))
    for j, (column, platform) in enumerate((("column_x", "platform_x"), ("column_y", "platform_y"))):
        for i in range(3):
            pairs[names.index(f"{column}[{i + 1}]"), 3 * j + i] = 1.0
            pairs[names.index(f"{platform}[{i + 1}]"), 3 * j + i] = 1.0
    # the same subspace: each pair lies in it, and it holds nothing else
    np.testing.assert_allclose(gauge @ (gauge.T @ pairs), pairs, atol=1e-9)
    assert sorted(names[i] for i in D.datum_indices()) == sorted(
        f"column_{a}[{i}]" for a in "xy" for i in (1, 2, 3))
    assert np.linalg.matrix_rank(gauge[D.datum_indices()]) == 6


# -- the estimator ---------------------------------------------------------------------------------------
def test_external_calibration_of_the_delta_converges_on_a_simulated_run(plant, run):
    readings, poses = run
    est = MechanismEstimator(plant.nominal, settings=EstimatorSettings(pose_sigma=(SIGMA,) * 3))
    assert est.add_samples(readings, measured(poses)) == len(readings)
    result = est.solve()
    report = mechanism_parameter_report(result.parameters, plant)
    test = workspace_poses(D, plant.model, 100)
    before = mechanism_fk_errors(plant.nominal, plant, test)
    after = mechanism_fk_errors(D.with_geometry_vector(plant.nominal, result.parameters), plant, test)
    print(f"\nDelta external, {result.fit_samples} fit samples: {report}, rank {result.rank}/{result.free_count}, "
          f"cond {result.condition_number:.3g}, residual scale {result.residual_scale:.3f}; FK position error "
          f"{before.position_rms * 1e6:.1f} -> {after.position_rms * 1e6:.2f} um RMS "
          f"(max {after.position_max * 1e6:.2f} um)")
    assert result.sufficient_excitation and (result.rank, result.free_count) == (12, 12)
    assert 0.8 < result.residual_scale < 1.2       # pose noise and quantisation, nothing else left
    # the columns are the datum, held at nominal (exact in this plant); the identifiable
    # 12 land well below the seeded 0.3 mm and within a few of their std
    truth = D.geometry_vector(plant.model)
    np.testing.assert_array_equal(result.parameters[D.datum_indices()], truth[D.datum_indices()])
    assert report["identifiable"] == 12 and report["param_rms_um_before"] > 80.0
    assert report["param_rms_um_after"] < 15.0
    free = est.free
    z = (result.parameters[free] - truth[free]) / result.std[free]
    assert np.max(np.abs(z)) < 4.5
    assert before.position_rms > 100e-6 and after.position_rms < 3e-6
    # the held-out samples agree: the estimate explains them far better than nominal
    calibrated, nominal = est.holdout_error(result.parameters, D.geometry_vector(plant.nominal))
    assert calibrated < 0.2 * nominal


def test_convergence_and_adoption_rules_are_the_same_for_the_generic_estimator(plant, run):
    readings, poses = run
    readings, poses = readings[:3000], poses[:3000]
    est = MechanismEstimator(plant.nominal, settings=EstimatorSettings(pose_sigma=(SIGMA,) * 3))
    pipeline = CalibrationPipeline(est, ConvergenceMonitor(min_samples=1000), D.geometry_vector(plant.nominal),
                                   apply_min_improvement=0.05)
    from crosshead_calibration.collector import SampleCollector
    collector = SampleCollector(estimate_period_ns=500_000_000, min_step=0.0, external=True, num_drives=3,
                                pose_size=3)
    meas = measured(poses)
    outcomes = []
    for k in range(len(readings)):
        collector.add_state(k * TS_NS, readings[k])
        batch = collector.add_pose(k * TS_NS, meas[k])
        if batch is not None:
            outcomes.append(pipeline.process(batch))
    adopted = [o for o in outcomes if o is not None and o.adopted]
    assert adopted and all(o.state == "converged" for o in adopted)
    first = adopted[0]
    assert first.holdout[0] < 0.95 * first.holdout[1] and first.result.fit_samples >= 1000
    # once adopted, an estimate is compared with the adopted one: hardly better, not applied again
    assert len(adopted) <= 2
    assert len(first.result.parameters) == len(first.result.std) == 18
    np.testing.assert_array_equal(pipeline.current_parameters, adopted[-1].result.parameters)
    # the pipeline goes to a solver process by pickle
    clone = pickle.loads(pickle.dumps(pipeline))
    np.testing.assert_array_equal(clone.estimator.estimate, est.estimate)


def test_information_beyond_max_samples_is_folded_for_the_generic_estimator_too(plant, run):
    readings, poses = run
    est = MechanismEstimator(plant.nominal, settings=EstimatorSettings(pose_sigma=(SIGMA,) * 3, max_samples=500))
    meas = measured(poses)
    for chunk in np.array_split(np.arange(len(readings)), 6):
        est.add_samples(readings[chunk], meas[chunk])
        result = est.solve()
    assert result.fit_samples == est.fit_count > 3000 and len(est._fit) == 500
    assert mechanism_parameter_report(result.parameters, plant)["param_rms_um_after"] < 20.0


def test_bad_samples_are_refused_and_glitches_rejected_as_outliers(plant, run):
    readings, poses = run
    readings, poses = readings[:3000].copy(), poses[:3000]
    rng = np.random.default_rng(5)
    glitched = rng.choice(len(readings), 40, replace=False)
    readings[glitched, rng.integers(0, 3, 40)] += 500 * plant.model.encoder_resolution
    readings[7, 1] = np.nan
    est = MechanismEstimator(plant.nominal, settings=EstimatorSettings(pose_sigma=(SIGMA,) * 3))
    assert est.add_samples(readings, measured(poses)) == len(readings) - 1 and est.rejected_input == 1
    result = est.solve()
    fit_glitches = np.count_nonzero(np.isin(glitched, np.flatnonzero(np.arange(len(readings)) % 5 != 4)))
    assert fit_glitches - 2 <= result.outliers <= fit_glitches + 2
    assert mechanism_parameter_report(result.parameters, plant)["param_rms_um_after"] < 25.0
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        est.add_samples(np.zeros((2, 4)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="pose_sigma must have 3 entries"):
        MechanismEstimator(plant.nominal, settings=EstimatorSettings(pose_sigma=(SIGMA,) * 4))


# -- the mode and the session -------------------------------------------------------------------------------
def test_self_mode_needs_redundancy():
    assert cfg.effective_mode("self", D) == ("external", REASON)
    assert cfg.effective_mode("external", D) == ("external", "")
    crosshead = get_mechanism("crosshead")
    assert cfg.effective_mode("self", crosshead) == ("self", "")

    class Redundant:                      # a redundant robot this package cannot self-calibrate
        name, redundancy = "other", 1
    with pytest.raises(cfg.SettingsError, match="parameter 'mode': expected 'external' for mechanism other"):
        cfg.effective_mode("self", Redundant())
    np.testing.assert_array_equal(cfg.pose_sigma(cfg.defaults(), D), [1e-5, 1e-5, 1e-5])
    np.testing.assert_array_equal(cfg.pose_sigma(cfg.defaults(), crosshead), [1e-5, 1e-5, 1e-4])
    with pytest.raises(cfg.SettingsError, match="parameter 'mechanism': expected '' or one of crosshead, delta_3prs"):
        cfg.validate({**cfg.defaults(), "mechanism": "scara"})


class Log:
    def __init__(self):
        self.lines = []

    def info(self, message):
        self.lines.append(("info", message))

    def warning(self, message):
        self.lines.append(("warning", message))

    def error(self, message):
        self.lines.append(("error", message))


def test_a_session_on_the_delta_in_self_mode_runs_external_and_applies_its_geometry(plant, run, tmp_path):
    readings, poses = run
    readings, poses = readings[:3500], poses[:3500]
    output = tmp_path / "delta_calibrated.yaml"
    values = {**cfg.defaults(), "estimate_period": 0.5, "min_samples": 1000, "sample.min_step": 0.0,
              "external.add_noise": True, "external.noise_seed": 4, "output_file": str(output),
              "final_time": (len(readings) - 1) * TS_NS * 1e-9, "apply_delay": 0.1}
    log = Log()
    session = CalibrationSession(values, plant.nominal, runner=InlineRunner(), log=log)
    assert session.mode == "external" and session.mode_reason == REASON
    assert [line for line in log.lines if "redundant" in line[1]] == [("warning", REASON)]
    estimates, calls = [], []

    def take(actions):
        estimates.extend(actions.estimates)
        for call in actions.calls:         # the targets accept at once
            calls.append(call)
            take(session.answered(call.target, call.close_ns, True))

    for k in range(len(readings)):
        take(session.joint_state(k * TS_NS, readings[k]))
        take(session.pose(k * TS_NS, poses[k]))
    status = session.status()
    print(f"\nDelta session: {status.message}")
    assert session.final_done and status.values["converged"] == "True" and status.values["rank"] == "12/12"
    assert status.message.endswith("; external mode (no redundant drive)")
    assert estimates and all(e.shape == (36,) for e in estimates)
    np.testing.assert_array_equal(estimates[-1][:18], session.result.parameters)
    # one atomic call per target and adoption, with the Delta's six geometry arrays
    assert calls and {c.target for c in calls} == {"controller_node", "planner_node"}
    assert all(set(c.parameters) == {f"geometry.{f}" for f in D.geometry_fields} for c in calls)
    assert all(len(v) == 3 for c in calls for v in c.parameters.values())
    applied = D.geometry_vector(D.with_geometry_parameters(plant.nominal, calls[-1].parameters))
    np.testing.assert_array_equal(applied, session.current_parameters)
    assert mechanism_parameter_report(applied, plant)["param_rms_um_after"] < 20.0
    # the calibrated YAML is a Delta robot file with its calibration section
    robot = load_robot_file(output)
    np.testing.assert_array_equal(D.geometry_vector(robot), session.current_parameters)
    section = yaml.safe_load(output.read_text())["calibration"]
    assert section["mode"] == "external" and len(section["parameter_order"]) == 18
    assert set(section["datum"]) == {f"column_{a}[{i}]" for a in "xy" for i in (1, 2, 3)}
    assert np.array(section["covariance"]).shape == (18, 18) and "held_out_error_m" in section
