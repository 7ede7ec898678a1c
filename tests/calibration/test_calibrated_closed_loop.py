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


def plan(name, model):
    scenario = get_scenario(name)
    return plan_path(scenario.path(), scenario.limits, model, hold=scenario.hold).trajectory


@pytest.mark.timeout(240)
def test_calibrated_geometry_cuts_tracking_error_and_kinematic_floor_on_the_stadium():
    plant = load_plant()
    nominal = plant.nominal
    excitation = harness.run(plant, plan("calibration", nominal), ControllerSettings(strategy="idc"))
    assert excitation.error is None
    keep = DistinctSampleFilter(5e-4).select(excitation.positions)
    est = CalibrationEstimator(nominal.geometry, encoder_resolution=nominal.encoder_resolution)
    est.add_samples(excitation.positions[keep])
    result = est.solve()
    report = parameter_report(result.parameters, plant.model.geometry.to_vector(), nominal.geometry,
                              nominal.encoder_resolution)
    assert result.sufficient_excitation and report["accuracy_ratio"] <= 1.0
    calibrated = nominal.with_geometry(result.geometry(nominal.geometry.elbow))
    rows = {}
    exact = nominal.with_geometry(plant.model.geometry)
    for label, model in (("nominal", nominal), ("calibrated", calibrated), ("true geometry", exact)):
        run = harness.run(plant, plan("stadium", model), ControllerSettings(strategy="idc"), nominal=model)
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
