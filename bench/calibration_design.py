"""The excitation design for self-calibration and what it gives; prints markdown, asserts nothing.

1. The D-optimal design over 0.95 of the soft limits (``crosshead_calibration.design``): the
   information of uniform and optimal shares, and the 30 heaviest poses in tour order (the
   planner's ``CALIBRATION_TOUR``).
2. The information of the first 20 s of the ``calibration`` scenario (the designed tour) and
   of ``calibration_legacy`` (two laps, as the suite runs it), at the nominal model.
3. Accuracy 1:N (DESIGN §7) after 20 s of each, for plant seeds the tests do not use: the
   plants' quantized encoder readings along the plan (open loop, 500 Hz) through the
   calibration node's own session (its default settings, nothing applied), the final estimate.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/calibration_design.py [--seeds 101-110]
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
from crosshead_calibration import design  # noqa: E402
from crosshead_calibration import settings as node_settings  # noqa: E402
from crosshead_calibration.sampling import encoder_samples  # noqa: E402
from crosshead_calibration.scoring import report_section  # noqa: E402
from crosshead_calibration.session import CalibrationSession, InlineRunner  # noqa: E402
from crosshead_model.crosshead_mechanism import CROSSHEAD  # noqa: E402
from crosshead_model.geometry import load_robot  # noqa: E402
from crosshead_model.plant import generate_plant  # noqa: E402
from crosshead_planner.scenarios import plan_scenario  # noqa: E402

PERIOD, SECONDS = 0.002, 20.0
#: The runs as the suite plans them: the designed tour once, the legacy scenario twice.
LAPS = {"calibration": 1, "calibration_legacy": 2}



def _poses(name: str) -> np.ndarray:
    trajectory = plan_scenario(name, period=PERIOD, start_time=0.2, laps=LAPS[name]).trajectory
    times = np.arange(int(round(SECONDS / PERIOD)) + 1) * PERIOD
    return np.asarray(trajectory.sample_many(times)[0])


def session_over(plant, poses: np.ndarray, seconds: float) -> tuple[list, CalibrationSession]:
    """The node's session (its default settings, nothing applied, the final solve at
    ``seconds``) over the plant's readings at poses stamped every 2 ms: every solve's
    outcome, and the session."""
    settings = {**node_settings.defaults(), "final_time": seconds, "apply": False}
    session = CalibrationSession(settings, plant.nominal, runner=InlineRunner())
    solved = []
    for k, angles in enumerate(encoder_samples(plant, poses)):
        solved += [o for o in session.joint_state(int(round(k * PERIOD * 1e9)), angles).solved if o is not None]
    solved += [o for o in session.close().solved if o is not None]
    return solved, session


def _accuracy(plant, poses: np.ndarray) -> dict:
    """The report of the session's last estimate over the readings of 20 s."""
    last = session_over(plant, poses, SECONDS)[0][-1]
    return report_section(last.result.parameters, plant, converged=last.converged)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="101-110", help="plant seeds A-B (default 101-110)")
    args = parser.parse_args()
    model = load_robot()
    sigma = model.encoder_resolution / np.sqrt(12.0)

    start = time.perf_counter()
    poses = design.candidate_poses(model, CROSSHEAD)
    rows = design.pose_rows(model, poses, sigma)
    w = design.d_optimal_weights(rows)
    uniform = design.information_figures(rows, np.full(len(rows), 1.0 / len(rows)))
    optimal = design.information_figures(rows, w)
    print(f"## 1. D-optimal design, {len(poses)} candidate poses over 0.95 of the soft limits "
          f"({time.perf_counter() - start:.1f} s)\n")
    print("| shares | smallest singular value per sample [1/m] | log det per sample |")
    print("| --- | --- | --- |")
    for label, f in (("uniform", uniform), ("D-optimal", optimal)):
        print(f"| {label} | {f.smallest_singular_value:.1f} | {f.log_det:.1f} |")
    order = np.argsort(-w)
    print(f"\n30 heaviest poses carry {w[order[:30]].sum():.0%} of the weight; in tour order:\n")
    print(", ".join(f"({q[0]:.3f}, {q[1]:.3f}, {q[2]:.3f})" for q in design.tour(poses, w, 30)))

    print(f"\n## 2. Information of the first {SECONDS:g} s (every 2 ms sample, nominal model)\n")
    print("| scenario | smallest singular value [1/m] | log det |")
    print("| --- | --- | --- |")
    paths = {name: _poses(name) for name in LAPS}
    for name, q in paths.items():
        f = design.information_figures(design.pose_rows(model, q, sigma))
        print(f"| {name} | {f.smallest_singular_value:.0f} | {f.log_det:.1f} |")

    seeds = parse_seeds([args.seeds])
    print(f"\n## 3. Accuracy after {SECONDS:g} s, plant seeds {args.seeds} (open loop, the node's session)\n")
    print("| seed | scenario | parameter RMS before -> after [um] | FK error before -> after [um] | 1:N |")
    print("| --- | --- | --- | --- | --- |")
    ratios: dict[str, list[float]] = {name: [] for name in LAPS}
    for seed in seeds:
        plant = generate_plant(seed=seed)
        for name, q in paths.items():
            r = _accuracy(plant, q)
            ratios[name].append(r["accuracy_ratio"])
            print(f"| {seed} | {name} | {r['param_rms_um_before']:.1f} -> {r['param_rms_um_after']:.1f} | "
                  f"{r['fk_err_um_before']:.1f} -> {r['fk_err_um_after']:.1f} | {r['accuracy_ratio']:.2f} |",
                  flush=True)
    print("\n| scenario | N median | N worst |")
    print("| --- | --- | --- |")
    for name, n in ratios.items():
        print(f"| {name} | {np.median(n):.2f} | {np.max(n):.2f} |")


if __name__ == "__main__":
    main()
