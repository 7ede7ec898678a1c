"""Encoder eccentricity: accuracy 1:N with the eccentricity terms off and on; prints markdown,
asserts nothing.

Samples: the plants' quantized encoder readings at 500 Hz along one lap of the planner's
``calibration`` tour (open loop, as planned for the nominal robot), near-duplicates
skipped as the node does (0.5 mrad); plant seeds the tests do not use (default 201-210),
eccentricity amplitudes 0 / 0.05 / 0.1 / 0.2 / 0.5 mrad with the plant's random phases.
Each plant is estimated twice by ``CalibrationEstimator`` with the node's default settings
(``max_samples`` raised to the sample count, so that every sample stays raw): without the
terms (28 parameters) and with them (36).

1. N (DESIGN §7, on the 28 geometry parameters, aligned over the 7 gauge freedoms): median
   and worst over the seeds, terms off and on; the error of the estimated terms (RMS over
   the 8, urad) and the largest in reported stds.
2. Std coverage, terms on: the share of the free parameters whose error lies within one
   reported std, in the gauge the covariance is in. That is the datum's: the datum
   quantities are held at nominal and have std 0, and the plants keep them exact, so the
   datum gauge is the plant's and the error is the estimate minus the truth as it stands
   (no alignment, which would move it into a least-squares gauge of its own). Counted over
   the 29 free parameters of each seed (21 geometry, 8 terms); a Gaussian gives 68 %.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_eccentricity.py [--seeds 201-210] [--seconds S]
[--laps L] [--amplitudes 0,0.2]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
for folder in ("crosshead_model", "calibration_node", "planner_node", "ros_ws/src/crosshead_bringup"):
    sys.path.append(str(ROOT / folder))

import numpy as np  # noqa: E402

from crosshead_bringup.sweep import parse_seeds  # noqa: E402
from crosshead_calibration.estimator import CalibrationEstimator, EstimatorSettings  # noqa: E402
from crosshead_calibration.identification import NUM_PARAMETERS  # noqa: E402
from crosshead_calibration.sampling import DistinctSampleFilter, encoder_samples  # noqa: E402
from crosshead_calibration.scoring import eccentricity_report, parameter_report, plant_eccentricity_terms  # noqa: E402
from crosshead_model.plant import generate_plant  # noqa: E402
from crosshead_planner.scenarios import plan_scenario  # noqa: E402

PERIOD, MIN_STEP = 0.002, 5e-4
SCENARIO = "calibration"
AMPLITUDES = (0.0, 5e-5, 1e-4, 2e-4, 5e-4)



def tour_poses(seconds: float | None, laps: int = 1) -> np.ndarray:
    """Poses (N, 3) at 500 Hz along ``laps`` laps of the tour (their first ``seconds`` when given)."""
    trajectory = plan_scenario(SCENARIO, period=PERIOD, start_time=0.0, laps=laps).trajectory
    duration = trajectory.duration if seconds is None else min(seconds, trajectory.duration)
    times = np.arange(int(round(duration / PERIOD)) + 1) * PERIOD
    return np.asarray(trajectory.sample_many(times)[0])


def estimate(plant, readings, terms: bool):
    # every sample kept raw: added in one go before any solve, samples past max_samples would
    # be folded in linearised at the nominal model (the node solves between its batches)
    settings = EstimatorSettings(max_samples=max(len(readings), EstimatorSettings().max_samples))
    est = CalibrationEstimator(plant.nominal.geometry, encoder_resolution=plant.model.encoder_resolution,
                               eccentricity_terms=terms, settings=settings)
    est.add_samples(readings)
    return est.solve()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="201-210", help="plant seeds A-B (default 201-210)")
    parser.add_argument("--seconds", type=float, default=None, help="use the tour's first S seconds (default all)")
    parser.add_argument("--laps", type=int, default=1, help="laps of the tour (default 1)")
    parser.add_argument("--amplitudes", default=",".join(f"{a * 1e3:g}" for a in AMPLITUDES),
                        help="eccentricity amplitudes [mrad], comma separated (default 0,0.05,0.1,0.2,0.5)")
    args = parser.parse_args()
    seeds = parse_seeds([args.seeds])
    amplitudes = [float(a) * 1e-3 for a in args.amplitudes.split(",")]
    poses = tour_poses(args.seconds, args.laps)
    print(f"## Encoder eccentricity, `{SCENARIO}` ({args.laps} lap{'s' if args.laps > 1 else ''}, "
          f"{len(poses) * PERIOD:.1f} s at 500 Hz), plant seeds {args.seeds}\n")
    rows = []
    coverage: dict[float, dict[str, list[bool]]] = {}
    samples, cost = [], {False: [], True: []}
    for amplitude in amplitudes:
        n_off, n_on, ecc_rms, ecc_std = [], [], [], []
        cover = {"geometry": [], "terms": [], "geometry_off": []}
        for seed in seeds:
            plant = generate_plant(seed=seed, eccentricity=amplitude)
            readings = encoder_samples(plant, poses)
            readings = readings[DistinctSampleFilter(MIN_STEP, drop_repeats=True).select(readings)]
            samples.append(len(readings))
            truth = np.concatenate([plant.model.geometry.to_vector(), plant_eccentricity_terms(plant)])
            for terms in (False, True):
                start = time.perf_counter()
                result = estimate(plant, readings, terms)
                cost[terms].append(time.perf_counter() - start)
                n = parameter_report(result.parameters, truth, plant.nominal.geometry,
                                     plant.model.encoder_resolution)["accuracy_ratio"]
                # the datum gauge, the covariance's and the plant's: the error as it stands
                err = result.parameters - truth[:len(result.parameters)]
                free = result.std > 0
                within = np.abs(err) <= result.std
                if terms:
                    n_on.append(n)
                    rep = eccentricity_report(result.parameters, plant, result.std)
                    ecc_rms.append(rep["eccentricity_rms_urad_after"])
                    ecc_std.append(rep["eccentricity_max_std"])
                    cover["geometry"] += list(within[:NUM_PARAMETERS][free[:NUM_PARAMETERS]])
                    cover["terms"] += list(within[NUM_PARAMETERS:])
                else:
                    n_off.append(n)
                    cover["geometry_off"] += list(within[free])
        coverage[amplitude] = cover
        rows.append((amplitude, n_off, n_on, ecc_rms, ecc_std))
        print(f"(amplitude {amplitude * 1e3:.2f} mrad done)", file=sys.stderr, flush=True)

    print(f"{int(np.median(samples))} distinct samples per plant; solve from nominal "
          f"{np.median(cost[False]):.2f} s without the terms, {np.median(cost[True]):.2f} s with them "
          f"(one core)\n")
    print("| eccentricity [mrad] | N terms off: median / worst | N terms on: median / worst | "
          "terms' error RMS [urad]: median / worst | terms' largest error [std] |")
    print("| --- | --- | --- | --- | --- |")
    for amplitude, n_off, n_on, ecc_rms, ecc_std in rows:
        print(f"| {amplitude * 1e3:.2f} | {np.median(n_off):.2f} / {np.max(n_off):.2f} | "
              f"{np.median(n_on):.2f} / {np.max(n_on):.2f} | {np.median(ecc_rms):.1f} / {np.max(ecc_rms):.1f} | "
              f"{np.max(ecc_std):.2f} |")

    print("\n## Std coverage: share of the free parameters within one reported std (datum gauge)\n")
    print("| eccentricity [mrad] | terms off: 21 geometry | terms on: 21 geometry | terms on: 8 terms | "
          "terms on: all 29 |")
    print("| --- | --- | --- | --- | --- |")
    for amplitude, c in coverage.items():
        every = c["geometry"] + c["terms"]
        print(f"| {amplitude * 1e3:.2f} | {np.mean(c['geometry_off']):.0%} | {np.mean(c['geometry']):.0%} | "
              f"{np.mean(c['terms']):.0%} | {np.mean(every):.0%} ({len(every)}) |")


if __name__ == "__main__":
    main()
