"""Scaling of ``crosshead sweep``: cases per second with 1 and with 2 Dask workers on one case list.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_sweep.py [--seeds N] [--scenarios ...]
                                                                 [--strategies ...] [--duration S]

The case list is scenarios x strategies x seeds 1..N (default stadium and stadium_fast, idc
and gpc, 10 seeds: 40 cases of full length). Measured in this one run:

- in-process: the same cases one after the other in this process, no Dask (after a warm-up):
  the work itself, per case;
- for 1 and then 2 workers, each on a fresh LocalCluster: the cluster's start, the warm-up of
  every worker (imports, numba kernels from the cache, each scenario and strategy once, pinned
  to that worker), then the sweep into an empty folder (submit, run, results back, one JSON
  per case written): cases per second warm, and "cold" with the start and warm-up included;
- the ratio of 2 workers to 1, and whether both gave the same metrics.

On this shared 2-core machine the figures move with whatever else runs; the load average is
printed with them. Nothing is asserted.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def _warm_workers(client, scenarios, strategies) -> float:
    """Warm every worker of the client's cluster (a short case of each scenario and strategy,
    pinned to it); returns the wall time [s]."""
    from crosshead_bringup.sweep import warm_up
    start = time.perf_counter()
    workers = list(client.scheduler_info(n_workers=-1)["workers"])
    futures = [client.submit(warm_up, scenarios, strategies, key=f"warm-{i}", workers=[w],
                             allow_other_workers=False, pure=False) for i, w in enumerate(workers)]
    client.gather(futures)
    return time.perf_counter() - start


def _measure(cases, workers: int, scenarios, strategies) -> dict:
    from dask.distributed import Client

    from crosshead_bringup.sweep import local_cluster, sweep

    start = time.perf_counter()
    with local_cluster(workers) as cluster, Client(cluster) as client:
        started = time.perf_counter() - start
        warm = _warm_workers(client, scenarios, strategies)
        with tempfile.TemporaryDirectory() as out:
            result = sweep(cases, Path(out), client=client)
    assert result.computed == len(cases)
    wall = result.wall_s
    n = len(cases)
    return {"workers": workers, "start": started, "warm": warm, "wall": wall, "rate": n / wall,
            "cold_rate": n / (started + warm + wall), "case_mean": sum(r["wall_s"] for r in result.records) / n,
            "cpu_mean": sum(r["cpu_s"] for r in result.records) / n,
            "records": result.records, "not_ok": result.not_ok}


def _in_process(cases) -> dict:
    from crosshead_bringup.sweep import run_case
    start = time.perf_counter()
    records = [run_case(c) for c in cases]
    wall = time.perf_counter() - start
    return {"wall": wall, "rate": len(cases) / wall, "records": records}


def _same(a, b) -> bool:
    from crosshead_bringup.sweep import WALL_CLOCK_KEYS
    for ra, rb in zip(a, b):
        if ra["key"] != rb["key"] or ra["status"] != rb["status"]:
            return False
        for section, values in (ra["metrics"] or {}).items():
            for key, value in values.items():
                if key not in WALL_CLOCK_KEYS and value != rb["metrics"][section][key]:
                    return False
    return True


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=["stadium", "stadium_fast"])
    parser.add_argument("--strategies", nargs="+", default=["idc", "gpc"])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 1..N (default 10)")
    parser.add_argument("--duration", type=float, default=None, help="sim time per case [s] (default: full)")
    parser.add_argument("--no-in-process", action="store_true", help="skip the in-process reference")
    args = parser.parse_args(argv)

    from crosshead_bringup.sweep import build_cases, warm_up
    cases = build_cases(args.scenarios, args.strategies, range(1, args.seeds + 1), duration=args.duration)
    print(f"{len(cases)} cases: {' '.join(args.scenarios)} x {' '.join(args.strategies)} x seeds 1-{args.seeds}"
          f"{f', {args.duration} s each' if args.duration else ''}; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} before", flush=True)
    local = None
    if not args.no_in_process:
        warm_up(args.scenarios, args.strategies)
        local = _in_process(cases)
        print(f"in-process, one after the other: {local['wall']:.1f} s, {local['rate']:.2f} cases/s, "
              f"{local['wall'] / len(cases) * 1e3:.0f} ms per case", flush=True)
    runs = []
    for workers in (1, 2):
        runs.append(_measure(cases, workers, args.scenarios, args.strategies))
        r = runs[-1]
        print(f"{workers} worker(s): cluster start {r['start']:.1f} s, warm-up {r['warm']:.1f} s, "
              f"sweep {r['wall']:.1f} s -> {r['rate']:.2f} cases/s warm, {r['cold_rate']:.2f} cases/s cold; "
              f"per case on its worker {r['case_mean'] * 1e3:.0f} ms wall, {r['cpu_mean'] * 1e3:.0f} ms CPU",
              flush=True)
    one, two = runs
    print()
    print("| | 1 worker | 2 workers | ratio |")
    print("|---|---|---|---|")
    print(f"| cases/s, warm workers | {one['rate']:.2f} | {two['rate']:.2f} | {two['rate'] / one['rate']:.2f} |")
    print(f"| cases/s, with start and warm-up | {one['cold_rate']:.2f} | {two['cold_rate']:.2f} | "
          f"{two['cold_rate'] / one['cold_rate']:.2f} |")
    print(f"| per case on its worker, wall [ms] | {one['case_mean'] * 1e3:.0f} | {two['case_mean'] * 1e3:.0f} | "
          f"{two['case_mean'] / one['case_mean']:.2f} |")
    print(f"| per case on its worker, CPU [ms] | {one['cpu_mean'] * 1e3:.0f} | {two['cpu_mean'] * 1e3:.0f} | "
          f"{two['cpu_mean'] / one['cpu_mean']:.2f} |")
    print(f"| overhead: sweep wall x workers / sum of case walls | "
          f"{one['wall'] * 1 / (one['case_mean'] * len(cases)):.3f} | "
          f"{two['wall'] * 2 / (two['case_mean'] * len(cases)):.3f} | |")
    print(f"| cluster start + warm-up [s] | {one['start']:.1f} + {one['warm']:.1f} | "
          f"{two['start']:.1f} + {two['warm']:.1f} | |")
    if local is not None:
        overhead = (one["wall"] - local["wall"]) / len(cases) * 1e3
        print(f"\nDask with 1 worker against in-process: {overhead:+.1f} ms per case "
              f"({one['wall']:.1f} s against {local['wall']:.1f} s)")
    same = _same(one["records"], two["records"]) and (local is None or _same(one["records"], local["records"]))
    print(f"metrics of 1 and 2 workers{' and in-process' if local else ''} identical (wall-clock figures aside): "
          f"{same}; cases not ok: {one['not_ok']}, {two['not_ok']}; load average {os.getloadavg()[0]:.2f} after")
    return 0


if __name__ == "__main__":
    sys.exit(main())
