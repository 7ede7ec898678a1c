"""Calibration figures: accuracy, N against samples, seeds, eccentricity, cost, and the node's
online schedule on sim time.

Prints markdown tables; asserts nothing. Samples are the plants' quantized encoder readings
at 500 Hz along the planner's `calibration_legacy` scenario (the Lissajous excitation when
the planner is missing), near-duplicates skipped as the node does; the closed-loop table
runs the in-process harness when crosshead_bringup is importable, on the `calibration`
tour. The schedule table feeds the stamped readings of the bringup's two laps of
`calibration_legacy` through the node's own session (what the node estimates and adopts,
solve by solve; it depends on the stamps only).

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_calibration.py [--quick]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
for folder in ("crosshead_model", "calibration_node", "planner_node", "sim_node", "controller_node",
               "ros_ws/src/crosshead_bringup"):
    sys.path.append(str(ROOT / folder))

import numpy as np  # noqa: E402

from crosshead_calibration import settings as node_settings  # noqa: E402
from crosshead_calibration.estimator import CalibrationEstimator, EstimatorSettings  # noqa: E402
from crosshead_calibration.sampling import (  # noqa: E402
    DistinctSampleFilter,
    encoder_samples,
    excitation_poses,
    poses_from_trajectory,
)
from crosshead_calibration.scoring import align, fk_pose_errors, held_out_poses, parameter_report  # noqa: E402
from crosshead_calibration.session import CalibrationSession, InlineRunner  # noqa: E402
from crosshead_model.geometry import load_robot  # noqa: E402
from crosshead_model.plant import generate_plant, load_plant  # noqa: E402

HELD_OUT = held_out_poses()
MIN_STEP = 5e-4


def scenario_poses(laps=None):
    try:
        from crosshead_planner.planner import plan_path
        from crosshead_planner.scenarios import get_scenario
    except ImportError:
        print("(planner not importable: Lissajous excitation instead of the calibration scenario)")
        return excitation_poses(30000 * (laps or 1))
    sc = get_scenario("calibration_legacy")
    plan = plan_path(sc.path(laps), sc.limits, load_robot(), hold=sc.hold)
    return poses_from_trajectory(plan.trajectory, int(round(plan.trajectory.duration * 500)) + 1)


def online_schedule(plant, readings, *, start_ns=0, period_ns=2_000_000) -> None:
    """Print what the node does with these readings stamped every period_ns from start_ns, with
    its default parameters: one row per solve, the final one last (the node's own session,
    solving inline)."""
    d = node_settings.defaults()
    last_ns = start_ns + (len(readings) - 1) * period_ns
    session = CalibrationSession({**d, "final_time": last_ns * 1e-9, "apply": False}, plant.nominal,
                                 runner=InlineRunner())
    print(f"estimate_period {d['estimate_period']} s, apply_delay {d['apply_delay']} s, min_samples "
          f"{d['min_samples']}, final_time {last_ns * 1e-9:.3f} s\n")
    print("| batch closed [s] | fit samples | rank | state | adopted (applied from [s]) | N |\n"
          "| --- | --- | --- | --- | --- | --- |")
    for k, angles in enumerate(readings):
        for outcome in session.joint_state(start_ns + k * period_ns, angles).solved:
            batch = outcome.batch
            n = parameter_report(outcome.result.parameters, plant.model.geometry.to_vector(),
                                 plant.nominal.geometry, plant.model.encoder_resolution)["accuracy_ratio"]
            applied = f"yes ({batch.close_ns * 1e-9 + d['apply_delay']:.3f})" if outcome.adopted else ""
            print(f"| {batch.close_ns * 1e-9:.3f}{' (final)' if batch.final else ''} | {outcome.result.fit_samples} | "
                  f"{outcome.result.rank}/{outcome.result.free_count} | {outcome.state} | {applied} | {n:.2f} |")


def calibrate(plant, readings, measured=None, settings=None):
    est = CalibrationEstimator(plant.nominal.geometry, encoder_resolution=plant.model.encoder_resolution,
                               external=measured is not None, settings=settings)
    est.add_samples(readings, measured)
    result = est.solve()
    rep = parameter_report(result.parameters, plant.model.geometry.to_vector(), plant.nominal.geometry,
                           plant.model.encoder_resolution)
    return est, result, rep


def expected_ratio(result, plant, draws=40):
    """N expected from the reported covariance (mean square over draws, aligned)."""
    rng = np.random.default_rng(0)
    chol = np.linalg.cholesky(result.covariance + 1e-30 * np.eye(28))
    truth = plant.model.geometry.to_vector()
    rms = [align(truth + chol @ rng.normal(size=28), truth, plant.nominal.geometry).rms for _ in range(draws)]
    return float(np.sqrt(np.mean(np.square(rms))) / (plant.model.encoder_resolution * 0.3))


def distinct(plant, poses):
    readings = encoder_samples(plant, poses)
    keep = DistinctSampleFilter(MIN_STEP).select(readings)
    return readings[keep], poses[keep]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer seeds")
    args = parser.parse_args()
    seeds = [1, 2, 3] if args.quick else list(range(1, 9))
    poses = scenario_poses()

    print("\n## Default plant (seed 1, 0.3 mm, 1 mrad, quantized), calibration_legacy scenario\n")
    plant = load_plant()
    readings, kept = distinct(plant, poses)
    est, result, rep = calibrate(plant, readings)
    before = fk_pose_errors(plant.nominal.geometry, plant, HELD_OUT)
    after = fk_pose_errors(result.geometry(plant.nominal.geometry.elbow), plant, HELD_OUT)
    print(f"{len(poses)} samples at 500 Hz, {len(readings)} distinct ({result.fit_samples} fit, "
          f"{result.holdout_samples} held out); rank {result.rank}/{result.free_count}, condition "
          f"{result.condition_number:.4g}, O1 {result.observability:.4g} 1/m, s_min "
          f"{result.min_singular_value:.4g} 1/m, residual scale {result.residual_scale:.3f}")
    print("| figure | before | after |\n| --- | --- | --- |")
    print(f"| param RMS, aligned [um] | {rep['param_rms_um_before']:.1f} | {rep['param_rms_um_after']:.1f} |")
    print(f"| param RMS, absolute [um] | {rep['param_abs_rms_um_before']:.1f} | {rep['param_abs_rms_um_after']:.1f} |")
    print(f"| FK held-out position RMS [um] | {before.position_rms * 1e6:.1f} | {after.position_rms * 1e6:.1f} |")
    print(f"| FK held-out position max [um] | {before.position_max * 1e6:.1f} | {after.position_max * 1e6:.1f} |")
    n_before = parameter_report(plant.nominal.geometry.to_vector(), plant.model.geometry.to_vector(),
                                plant.nominal.geometry, plant.model.encoder_resolution)["accuracy_ratio"]
    print(f"| accuracy ratio N (1:N) | {n_before:.1f} | {rep['accuracy_ratio']:.2f} |")

    print("\n## N against the number of samples (spread over the motion), seeds "
          f"{seeds[0]}..{seeds[-1]}\n")
    counts = [50, 200, 800, 1600, None]
    table = {c: [] for c in counts}
    expect = {c: [] for c in counts}
    for seed in seeds:
        p = generate_plant(seed=seed)
        r_all, _ = distinct(p, poses)
        for c in counts:
            pick = np.arange(len(r_all)) if c is None else np.linspace(0, len(r_all) - 1, c).astype(int)
            _, res, rp = calibrate(p, r_all[pick])
            table[c].append(rp["accuracy_ratio"])
            expect[c].append(expected_ratio(res, p))
    print("| samples | N mean | N worst | N expected from covariance |\n| --- | --- | --- | --- |")
    for c in counts:
        label = f"all distinct ({len(readings)})" if c is None else str(c)
        print(f"| {label} | {np.mean(table[c]):.2f} | {np.max(table[c]):.2f} | {np.mean(expect[c]):.2f} |")

    print("\n## Seeds (all distinct samples)\n")
    print("| seed | param RMS before [um] | after [um] | absolute after [um] | N | FK RMS before/after [um] |")
    print("| --- | --- | --- | --- | --- | --- |")
    for seed in seeds:
        p = generate_plant(seed=seed)
        r_all, _ = distinct(p, poses)
        _, res, rp = calibrate(p, r_all)
        fb = fk_pose_errors(p.nominal.geometry, p, HELD_OUT).position_rms
        fa = fk_pose_errors(res.geometry(p.nominal.geometry.elbow), p, HELD_OUT).position_rms
        print(f"| {seed} | {rp['param_rms_um_before']:.1f} | {rp['param_rms_um_after']:.1f} | "
              f"{rp['param_abs_rms_um_after']:.1f} | {rp['accuracy_ratio']:.2f} | {fb * 1e6:.0f} / {fa * 1e6:.0f} |")

    print("\n## Unmodelled encoder eccentricity (seed 1)\n")
    print("| amplitude [mrad] | param RMS after [um] | N | residual scale | FK RMS nominal / calibrated / "
          "true geometry [um] |\n| --- | --- | --- | --- | --- |")
    for ecc in (0.0, 5e-5, 1e-4, 2e-4, 5e-4):
        p = generate_plant(seed=1, eccentricity=ecc)
        r_all, _ = distinct(p, poses)
        _, res, rp = calibrate(p, r_all)
        f = [fk_pose_errors(g, p, HELD_OUT).position_rms * 1e6
             for g in (p.nominal.geometry, res.geometry(p.nominal.geometry.elbow), p.model.geometry)]
        print(f"| {ecc * 1e3:.2f} | {rp['param_rms_um_after']:.1f} | {rp['accuracy_ratio']:.2f} | "
              f"{res.residual_scale:.2f} | {f[0]:.0f} / {f[1]:.0f} / {f[2]:.0f} |")

    print("\n## External measurement mode (pose noise 10 um, 0.1 mrad; every 3rd sample)\n")
    r3, p3 = distinct(plant, poses[::3])
    sigma = np.array([1e-5, 1e-5, 1e-4])
    meas = p3 + np.random.default_rng(11).normal(size=p3.shape) * sigma
    _, res_e, rp_e = calibrate(plant, r3, meas, EstimatorSettings(pose_sigma=tuple(sigma)))
    _, res_s, rp_s = calibrate(plant, r3)
    print("| mode | param RMS aligned [um] | absolute [um] | N |\n| --- | --- | --- | --- |")
    print(f"| encoders only | {rp_s['param_rms_um_after']:.1f} | {rp_s['param_abs_rms_um_after']:.1f} | "
          f"{rp_s['accuracy_ratio']:.2f} |")
    print(f"| encoders + measured pose | {rp_e['param_rms_um_after']:.1f} | {rp_e['param_abs_rms_um_after']:.1f} | "
          f"{rp_e['accuracy_ratio']:.2f} |")

    print("\n## Online schedule on sim time: the bringup's two laps of `calibration_legacy` (kinematic readings; "
          "at home until the trajectory starts at 0.2 s)\n")
    laps = encoder_samples(plant, scenario_poses(laps=2))
    online_schedule(plant, np.vstack([np.repeat(laps[:1], 100, axis=0), laps]))

    print("\n## Cost (one core, OPENBLAS_NUM_THREADS=1)\n")
    t0 = time.perf_counter()
    est = CalibrationEstimator(plant.nominal.geometry, encoder_resolution=plant.model.encoder_resolution)
    est.add_samples(readings)
    add = (time.perf_counter() - t0) / len(readings)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        est.solve()
        times.append(time.perf_counter() - t0)
    p50, p99 = np.percentile(times, [50, 99])
    print(f"add_samples: {add * 1e6:.0f} us per sample (one FK, warm-started from the previous sample)")
    print(f"solve over {est.fit_count} samples, warm-started (10 runs, the first from nominal): "
          f"p50 {p50 * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms")

    try:
        from crosshead_bringup.harness import run
        from crosshead_bringup.metrics import metrics
        from crosshead_controller.controller import ControllerSettings
        from crosshead_planner.planner import plan_path
        from crosshead_planner.scenarios import get_scenario
    except ImportError as exc:
        print(f"\n(closed-loop table skipped: {exc})")
        return

    def plan(name, model):
        sc = get_scenario(name)
        return plan_path(sc.path(), sc.limits, model, hold=sc.hold).trajectory

    print("\n## Closed loop: calibrated from an idc run of `calibration`, then idc on `stadium`\n")
    nominal = plant.nominal
    loop = run(plant, plan("calibration", nominal), ControllerSettings(strategy="idc"))
    keep = DistinctSampleFilter(MIN_STEP).select(loop.positions)
    _, res_c, rp_c = calibrate(plant, loop.positions[keep])
    print(f"{len(keep)} closed-loop samples: param RMS {rp_c['param_rms_um_before']:.1f} -> "
          f"{rp_c['param_rms_um_after']:.1f} um, N {rp_c['accuracy_ratio']:.2f}\n")
    print("| geometry | e_xy max [mm] | e_xy rms [mm] | e_psi max [mrad] | e_psi rms [mrad] | kinematic floor [mm] |")
    print("| --- | --- | --- | --- | --- | --- |")
    calibrated = nominal.with_geometry(res_c.geometry(nominal.geometry.elbow))
    for label, model in (("nominal", nominal), ("calibrated", calibrated)):
        m = metrics(run(plant, plan("stadium", model), ControllerSettings(strategy="idc"), nominal=model),
                    model)["tracking"]
        print(f"| {label} | {m['e_xy_max_mm']:.4f} | {m['e_xy_rms_mm']:.4f} | {m['e_psi_max_mrad']:.4f} | "
              f"{m['e_psi_rms_mrad']:.4f} | {m['kinematic_floor_mm']:.4f} |")


if __name__ == "__main__":
    main()
