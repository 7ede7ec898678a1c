"""Closed loop: calibrate from the encoders of an `idc` run of the `calibration` scenario, then
track the `stadium` with the nominal, the calibrated and the plant's true geometry (DESIGN §7
figures). The true geometry is the best any calibration can do: what is left with it is the
controller's own error.

Uses the in-process harness of crosshead_bringup (plant simulator + controller, lockstep
without messages); the samples are what the drives reported during that run.
"""

import numpy as np
import pytest

from crosshead_bringup import harness
from crosshead_bringup.metrics import metrics  # noqa: E402
from crosshead_calibration.estimator import CalibrationEstimator  # noqa: E402
from crosshead_calibration.sampling import DistinctSampleFilter  # noqa: E402
from crosshead_calibration.scoring import parameter_report  # noqa: E402
from crosshead_controller.controller import ControllerSettings  # noqa: E402
from crosshead_model.plant import load_plant  # noqa: E402
from crosshead_planner.planner import plan_path  # noqa: E402
from crosshead_planner.scenarios import get_scenario  # noqa: E402


def plan(name, model, laps=None):
    scenario = get_scenario(name)
    return plan_path(scenario.path(laps), scenario.limits, model, hold=scenario.hold).trajectory


def estimate(nominal, readings):
    """The estimate from closed-loop readings, filtered as the node does from the encoders
    alone; the filter too (its ``repeats``)."""
    keep = DistinctSampleFilter(5e-4, drop_repeats=True)
    rows = readings[keep.select(readings)]
    est = CalibrationEstimator(nominal.geometry, encoder_resolution=nominal.encoder_resolution)
    est.add_samples(rows)
    return est, est.solve(), keep


@pytest.mark.timeout(240)
def test_calibrated_geometry_cuts_tracking_error_and_kinematic_floor_on_the_stadium():
    plant = load_plant()
    nominal = plant.nominal
    excitation = harness.run(plant, plan("calibration", nominal), ControllerSettings(strategy="idc"))
    assert excitation.error is None
    _, result, _ = estimate(nominal, excitation.positions)
    report = parameter_report(result.parameters, plant.model.geometry.to_vector(), nominal.geometry,
                              nominal.encoder_resolution)
    assert result.sufficient_excitation and report["accuracy_ratio"] <= 1.0
    calibrated = nominal.with_geometry(result.geometry(nominal.geometry.elbow))
    rows = {}
    exact = nominal.with_geometry(plant.model.geometry)
    default, stiff = ControllerSettings(strategy="idc"), stiff_idc()
    for label, model, settings in (("nominal", nominal, default), ("calibrated", calibrated, default),
                                   ("true geometry", exact, default), ("calibrated, stiff idc", calibrated, stiff),
                                   ("true geometry, stiff idc", exact, stiff)):
        run = harness.run(plant, plan("stadium", model), settings, nominal=model)
        assert run.error is None
        rows[label] = metrics(run, model)["tracking"]
    print(f"\ncalibrated from {result.fit_samples} closed-loop samples: N = {report['accuracy_ratio']:.2f}, "
          f"param RMS {report['param_rms_um_before']:.1f} -> {report['param_rms_um_after']:.1f} um")
    print("| idc, stadium | e_xy max [mm] | e_xy rms [mm] | e_psi max [mrad] | kinematic floor [mm] |")
    print("| --- | --- | --- | --- | --- |")
    for label, m in rows.items():
        print(f"| {label} | {m['e_xy_max_mm']:.4f} | {m['e_xy_rms_mm']:.4f} | {m['e_psi_max_mrad']:.4f} "
              f"| {m['kinematic_floor_mm']:.4f} |")
    nom, cal, best = rows["nominal"], rows["calibrated"], rows["true geometry"]
    assert cal["kinematic_floor_mm"] < 0.03 * nom["kinematic_floor_mm"]
    assert cal["e_xy_max_mm"] < 0.1 * nom["e_xy_max_mm"]
    assert cal["e_psi_max_mrad"] < 0.05 * nom["e_psi_max_mrad"]
    # the calibration leaves less than 5 um of the error: the rest is the controller's
    assert cal["e_xy_max_mm"] < best["e_xy_max_mm"] + 0.005
    assert cal["kinematic_floor_mm"] < 0.02
    assert np.isfinite(cal["e_xy_rms_mm"])
    # idc with the default gains tracks to about 0.02 mm even with the exact geometry; with a
    # stiffer loop the calibrated robot is within 0.02 mm, still a few um from the exact one
    stiff_cal, stiff_best = rows["calibrated, stiff idc"], rows["true geometry, stiff idc"]
    assert stiff_cal["e_xy_max_mm"] <= 0.02 and stiff_best["e_xy_max_mm"] < best["e_xy_max_mm"]
    assert stiff_cal["e_xy_max_mm"] < stiff_best["e_xy_max_mm"] + 0.005


def stiff_idc() -> ControllerSettings:
    """idc with omega 100 rad/s, critically damped (the default: 60 rad/s)."""
    base = ControllerSettings(strategy="idc")
    return base.replace(gains={**base.gains, "idc": {**base.gains.get("idc", {}), "kp": (1e4,) * 3,
                                                     "kd": (200.0,) * 3}})


def _report(plant, result):
    nominal = plant.nominal
    return parameter_report(result.parameters, plant.model.geometry.to_vector(), nominal.geometry,
                            nominal.encoder_resolution)


@pytest.mark.timeout(240)
def test_repeated_laps_add_no_false_confidence():
    """Three laps of the legacy motion in closed loop read most counts of the first lap again:
    those are skipped, so the estimate is no worse and its stds are not shrunk by repeats
    (counted as new samples, the 2.2 times as many rows would shrink them by 1.7)."""
    plant = load_plant()
    nominal = plant.nominal
    one = plan("calibration_legacy", nominal, laps=1)
    run = harness.run(plant, plan("calibration_legacy", nominal, laps=3), ControllerSettings(strategy="idc"))
    assert run.error is None
    first_lap = run.t <= one.end_time
    est_1, res_1, _ = estimate(nominal, run.positions[first_lap])
    est_3, res_3, keep = estimate(nominal, run.positions)
    later = int(np.count_nonzero(~first_lap))
    n_1, n_3 = _report(plant, res_1)["accuracy_ratio"], _report(plant, res_3)["accuracy_ratio"]
    std_1, std_3 = np.mean(res_1.std[est_1.free]), np.mean(res_3.std[est_3.free])
    print(f"\nlap 1: {res_1.fit_samples} fit samples, N {n_1:.2f}, mean std {std_1:.3g}; three laps: "
          f"{res_3.fit_samples} fit samples, {keep.repeats} repeats skipped, N {n_3:.2f}, mean std {std_3:.3g}")
    assert keep.repeats > 0.5 * later
    assert res_3.fit_samples < 1.3 * res_1.fit_samples
    assert n_3 <= n_1
    assert std_3 > 0.85 * std_1


@pytest.mark.timeout(240)
@pytest.mark.parametrize("strategy", ["idc", "gpc"])
def test_applying_an_estimate_during_motion_gives_no_torque_step(strategy):
    """The estimate of the tour's first 20 s applied at 21 s, while the platform moves: the
    largest change of a torque from one step to the next around that moment stays within
    0.5 N m and the run's ordinary steps (the controller restarts its law from the last
    command on the new model; without that idc steps by 0.58 N m)."""
    plant = load_plant()
    nominal = plant.nominal
    tour = plan("calibration", nominal)
    first = harness.run(plant, tour, ControllerSettings(strategy="idc"), duration=20.0)
    _, result, _ = estimate(nominal, first.positions)
    geometry = result.geometry(nominal.geometry.elbow)
    apply_at = 21.0
    run = harness.run(plant, tour, ControllerSettings(strategy=strategy), duration=apply_at + 0.5,
                      events=[(apply_at, lambda c: c.set_geometry(geometry))])
    assert run.error is None and run.events == [apply_at]
    step = np.abs(np.diff(run.torques, axis=0)).max(axis=1)
    k = int(np.searchsorted(run.t, apply_at))
    around = step[k - 3:k + 5].max()
    ordinary = np.percentile(np.delete(step, np.r_[k - 3:k + 5]), 99.9)
    print(f"\n{strategy}: largest torque step at the apply {around:.3f} N m, ordinary p99.9 {ordinary:.3f} N m")
    assert around <= 0.5 and around <= 1.5 * ordinary
