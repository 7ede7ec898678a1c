"""Self-calibration accuracy against time; prints markdown, asserts nothing, writes a figure.

For plant seeds the tests do not use (default 111-120), the plants' quantized encoder
readings along the planned motion (open loop, every 2 ms) go through the calibration node's
own session (``CalibrationSession``, its default settings, ``InlineRunner``, ``apply``
false, ``final_time`` at the end of the motion). After every solve the estimate is scored
(``scoring.report_section``: accuracy 1:N, N = aligned parameter RMS / 7.19 um, DESIGN §7).

Two motions over the same time: ``calibration``, the designed tour, with ``laps`` laps that
differ from each other (6 laps, about 5 minutes, by default), and ``calibration_legacy``,
whose laps repeat exactly, with as many laps as cover that time (its repeated readings are
skipped by the collector, so it stops learning after the first lap).

Prints:

1. N (median and worst over the seeds) at t = 10, 20, 30, 60, 120, 180, 240, 300 s for both
   motions: the estimate of the latest solve at or before t.
2. Per seed, for the designed tour: N at 20 s and at the end, from when on N stays below 10
   and below 1, the solves adopted and N of the last adopted estimate, the held-out error
   of the final estimate against the adopted one, fit samples, kept and repeats_skipped at
   the end (and the legacy motion's final N and repeats_skipped); then the time from which
   every seed stays below N = 10 and N = 1, and the adopted counts.
3. The wall time of the bench.

Writes ``docs/calibration_progress.png`` (N against time, log scale: a thin line per seed for
the designed tour, their median thick, the legacy motion's median dashed; N = 10 and N = 1
marked). ``--no-figure`` leaves it alone.

About 130 s per seed for both 5-minute motions on an idle core (100 .. 180 s on a shared
one), so 11 .. 13 min wall for 10 seeds on two worker processes; ``--minutes M`` runs a
shorter motion (``round(60 M / 50.4)`` laps of the tour, at least one).

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/calibration_progress.py [--seeds 111-120]
     [--minutes 5] [--workers 2] [--no-figure]
"""
from __future__ import annotations

import argparse
import concurrent.futures
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
for folder in ("crosshead_model", "calibration_node", "planner_node", "ros_ws/src/crosshead_bringup"):
    sys.path.append(str(ROOT / folder))

import numpy as np  # noqa: E402
from calibration_design import PERIOD, session_over  # noqa: E402

from crosshead_bringup.sweep import parse_seeds  # noqa: E402
from crosshead_calibration.scoring import report_section  # noqa: E402
from crosshead_model.plant import generate_plant  # noqa: E402
from crosshead_planner.scenarios import plan_scenario  # noqa: E402

START = 0.2
#: Sim time of one lap of the designed tour [s] (about; for choosing the laps).
TOUR_LAP = 50.4
CHECK_TIMES = (10, 20, 30, 60, 120, 180, 240, 300)
NAMES = ("calibration", "calibration_legacy")
FIGURE = ROOT / "docs" / "calibration_progress.png"

_POSES: dict[str, np.ndarray] = {}
_SECONDS = 0.0



def _plans(minutes: float) -> tuple[dict[str, np.ndarray], float, dict[str, int]]:
    """The poses every 2 ms of both motions over the designed tour's time, that time [s],
    and the laps of each."""
    tour_laps = max(1, round(60.0 * minutes / TOUR_LAP))
    tour = plan_scenario("calibration", period=PERIOD, start_time=START, laps=tour_laps).trajectory
    seconds = float(tour.end_time)
    one = plan_scenario("calibration_legacy", period=PERIOD, start_time=START, laps=1).trajectory
    two = plan_scenario("calibration_legacy", period=PERIOD, start_time=START, laps=2).trajectory
    lap = two.end_time - one.end_time
    legacy_laps = max(1, math.ceil((seconds - one.end_time) / lap) + 1)
    legacy = plan_scenario("calibration_legacy", period=PERIOD, start_time=START, laps=legacy_laps).trajectory
    times = np.arange(int(round(seconds / PERIOD)) + 1) * PERIOD
    poses = {"calibration": np.asarray(tour.sample_many(times)[0]),
             "calibration_legacy": np.asarray(legacy.sample_many(times)[0])}
    return poses, seconds, {"calibration": tour_laps, "calibration_legacy": legacy_laps}


def _init(poses: dict[str, np.ndarray], seconds: float) -> None:
    global _SECONDS
    _POSES.update(poses)
    _SECONDS = seconds


def _progress(plant, poses: np.ndarray, seconds: float) -> dict:
    """The node's session over the readings; one record per solve, and the counters at the end."""
    outcomes, session = session_over(plant, poses, seconds)
    rows = []
    for o in outcomes:
        r = report_section(o.result.parameters, plant, converged=o.converged)
        rows.append((o.batch.close_ns * 1e-9, r["accuracy_ratio"], o.state, o.converged, o.adopted,
                     o.result.fit_samples, o.holdout))
    counters = session.counters
    return {"rows": rows, "repeats_skipped": counters["repeats_skipped"], "kept": counters["kept"],
            "duplicates_skipped": counters["duplicates_skipped"]}


def _seed_task(seed: int) -> tuple[int, dict[str, dict], float]:
    start = time.perf_counter()
    plant = generate_plant(seed=seed)
    out = {name: _progress(plant, _POSES[name], _SECONDS) for name in NAMES}
    return seed, out, time.perf_counter() - start


def _at(rows: list[tuple], t: float) -> float:
    """N of the latest solve at or before t (NaN before the first)."""
    n = [row[1] for row in rows if row[0] <= t + 1e-9]
    return n[-1] if n else float("nan")


def _stays_below(rows: list[tuple], level: float) -> float:
    """The close time of the first solve from which every N is below level (inf: never)."""
    t = math.inf
    for close, n, *_ in reversed(rows):
        if not n < level:
            break
        t = close
    return t


def _fmt_time(t: float) -> str:
    return "never" if not math.isfinite(t) else f"{t:.0f} s"


def _figure(results: dict[int, dict[str, dict]], seconds: float, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.arange(2.0, seconds + 1e-9, 1.0)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    medians = {}
    for name in NAMES:
        curves = np.array([[_at(r[name]["rows"], t) for t in grid] for r in results.values()])
        medians[name] = np.nanmedian(curves, axis=0) if np.isfinite(curves).any() else curves[0]
        if name == "calibration":
            for curve in curves:
                ax.step(grid, curve, where="post", color="tab:blue", lw=0.6, alpha=0.45)
            adopted = np.array([row[:2] for r in results.values() for row in r[name]["rows"] if row[4]])
            if adopted.size:
                ax.plot(adopted[:, 0], adopted[:, 1], "o", ms=3.5, mfc="none", color="tab:green",
                        label="calibration: an adopted estimate")
    ax.step(grid, medians["calibration"], where="post", color="tab:blue", lw=2.2,
            label="calibration (designed tour): median; thin: each seed")
    ax.step(grid, medians["calibration_legacy"], where="post", color="tab:red", lw=1.6, ls="--",
            label="calibration_legacy (laps repeat): median")
    for level in (10.0, 1.0):
        ax.axhline(level, color="0.3", lw=0.8, ls=":")
        ax.annotate(f"N = {level:g}", (seconds, level), xytext=(-4, 3), textcoords="offset points",
                    ha="right", fontsize=8, color="0.3")
    ax.set_yscale("log")
    ax.set_xlim(0.0, seconds)
    ax.set_xlabel("sim time (batch close) [s]")
    ax.set_ylabel("accuracy ratio N (aligned param RMS / 7.19 um) [-]")
    ax.set_title(f"Self-calibration accuracy against time, {len(results)} plant seeds", fontsize=10)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="111-120", help="plant seeds A-B (default 111-120)")
    parser.add_argument("--minutes", type=float, default=5.0, help="length of the motion [min] (default 5)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes, one seed per task (default 2)")
    parser.add_argument("--no-figure", action="store_true", help="do not write docs/calibration_progress.png")
    args = parser.parse_args()
    wall = time.perf_counter()
    seeds = parse_seeds([args.seeds])
    poses, seconds, laps = _plans(args.minutes)
    print(f"# Self-calibration accuracy against time, plant seeds {args.seeds}\n")
    print(f"Open loop, {seconds:.1f} s of motion every {PERIOD * 1e3:g} ms: `calibration` with {laps['calibration']} "
          f"laps, `calibration_legacy` with {laps['calibration_legacy']} laps (planned in "
          f"{time.perf_counter() - wall:.0f} s); the node's session at its defaults, apply false.\n", flush=True)

    results: dict[int, dict[str, dict]] = {}
    seed_s: dict[int, float] = {}
    with concurrent.futures.ProcessPoolExecutor(max_workers=max(1, args.workers), initializer=_init,
                                                initargs=(poses, seconds)) as pool:
        for seed, out, spent in pool.map(_seed_task, seeds):
            results[seed], seed_s[seed] = out, spent
    results = dict(sorted(results.items()))

    times = [t for t in CHECK_TIMES if t <= seconds + 1e-9]
    print("## 1. N at time t (latest solve at or before t): median / worst over the seeds\n")
    print("| t [s] | " + " | ".join(f"{name} median | {name} worst" for name in NAMES) + " |")
    print("| --- |" + " --- | --- |" * len(NAMES))
    for t in [*times, seconds] if seconds not in times else times:
        cells = []
        for name in NAMES:
            n = np.array([_at(r[name]["rows"], t) for r in results.values()])
            cells += [f"{np.median(n):.2f}", f"{np.max(n):.2f}"]
        label = f"{t:g}" if t in times else f"{t:.1f} (final)"
        print(f"| {label} | " + " | ".join(cells) + " |")

    print("\n## 2. Per seed, the designed tour (`calibration`)\n")
    print("| seed | N at 20 s | N final | stays < 10 from | stays < 1 from | solves | adopted | N adopted (at) | "
          "final held-out: estimate / adopted [urad] | fit samples | kept | repeats_skipped | legacy N final | "
          "legacy repeats_skipped | seed wall [s] |")
    print("| --- |" + " --- |" * 14)
    below10, below1 = [], []
    for seed, r in results.items():
        d, g = r["calibration"], r["calibration_legacy"]
        rows = d["rows"]
        t10, t1 = _stays_below(rows, 10.0), _stays_below(rows, 1.0)
        below10.append(t10)
        below1.append(t1)
        adopted = [row for row in rows if row[4]]
        last = f"{adopted[-1][1]:.2f} ({adopted[-1][0]:.0f} s)" if adopted else "none"
        holdout = rows[-1][6]
        print(f"| {seed} | {_at(rows, 20):.2f} | {rows[-1][1]:.2f} | {_fmt_time(t10)} | {_fmt_time(t1)} | "
              f"{len(rows)} | {len(adopted)} | {last} | {holdout[0] * 1e6:.3f} / {holdout[1] * 1e6:.3f} | "
              f"{rows[-1][5]} | {d['kept']} | {d['repeats_skipped']} | "
              f"{g['rows'][-1][1]:.2f} | {g['repeats_skipped']} | {seed_s[seed]:.0f} |")
    converged = [next((row[0] for row in r["calibration"]["rows"] if row[3]), math.inf) for r in results.values()]
    adopted = {name: sum(sum(row[4] for row in r[name]["rows"]) for r in results.values()) for name in NAMES}
    print(f"\nEvery seed stays below N = 10 from {_fmt_time(max(below10))} and below N = 1 from "
          f"{_fmt_time(max(below1))} on (`calibration`); first converged by {_fmt_time(max(converged))} on every "
          f"seed. Adopted solves in total: {adopted['calibration']} (`calibration`), "
          f"{adopted['calibration_legacy']} (`calibration_legacy`).")
    n20 = [_at(r["calibration"]["rows"], 20.0) for r in results.values()]
    nend = [r["calibration"]["rows"][-1][1] for r in results.values()]
    print(f"N <= 10 at 20 s on every seed: {'yes' if max(n20) <= 10 else 'no'} (worst {max(n20):.2f}); "
          f"N <= 1 at {seconds:.0f} s on every seed: {'yes' if max(nend) <= 1 else 'no'} (worst {max(nend):.2f}).")

    if not args.no_figure:
        _figure(results, seconds, FIGURE)
        print(f"\nFigure: {FIGURE.relative_to(ROOT)} ({FIGURE.stat().st_size / 1e3:.0f} kB)")
    print(f"\nWall time {time.perf_counter() - wall:.0f} s with {args.workers} workers; wall time of one "
          f"seed (both motions) {min(seed_s.values()):.0f} .. {max(seed_s.values()):.0f} s.")


if __name__ == "__main__":
    main()
