"""Fuzz the running suite and print what was sent per input and that nothing died.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/fuzz_suite.py [--bursts 3] [--duration 80]

Runs `crosshead run` (stadium, idc, five processes) and, while its loop runs, sends bursts
of every malformed message of crosshead_bringup.fuzz to every input topic, calls the
services repeatedly and sets every declared parameter of every node to wrong types and
out-of-range values (alone and in batches). Prints per input the messages or sets sent, the
receiving nodes' own refused-input counters from /diagnostics, whether every node still
published after the last burst, and the run's exit code.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from crosshead_bringup.fuzz import PARAMETER_NODES, SERVICE_INPUTS, TOPIC_INPUTS, run_fuzzed_suite

#: /diagnostics keys that count refused input, per node status name part.
REFUSED_KEYS = ("refused", "dropped", "malformed", "rejected", "internal_errors", "missing_readings")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bursts", type=int, default=3)
    parser.add_argument("--duration", type=float, default=80.0, help="sim time of the run [s]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    args = parser.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fuzz-suite-")) / "run"
    start = time.monotonic()
    result = run_fuzzed_suite(out, duration=args.duration, bursts=args.bursts, seed=args.seed)
    wall = time.monotonic() - start
    print(f"fuzzed run: exit code {result.exit_code}, {wall:.1f} s wall, output {out}")
    print("\n| input | read by | sent |")
    print("| --- | --- | --- |")
    for topic, _, _, reader in TOPIC_INPUTS:
        print(f"| topic {topic} | {reader} | {result.counts.messages[topic]} messages |")
    for name in SERVICE_INPUTS:
        print(f"| service {name} | | {result.counts.service_calls[name]} calls |")
    for name in PARAMETER_NODES:
        print(f"| parameters of {name} | {name} | {result.counts.parameter_sets[name]} sets, "
              f"{result.counts.parameter_accepted[name]} accepted, "
              f"{result.counts.parameter_unanswered[name]} unanswered |")
    print("\n| fuzzing step | silent afterwards |")
    print("| --- | --- |")
    for step, silent in result.silent_after.items():
        print(f"| {step} | {', '.join(silent) or 'none: every node published'} |")
    print("\n| node status | refused-input counters at the end |")
    print("| --- | --- |")
    for name, values in sorted(result.diagnostics.items()):
        counters = ", ".join(f"{k} {v}" for k, v in values.items()
                             if any(part in k for part in REFUSED_KEYS) and v not in ("0", ""))
        print(f"| {name} | {counters or '-'} |")
    if result.counts.accepted_details:
        print("\naccepted invalid parameters:\n  " + "\n  ".join(result.counts.accepted_details))
    if result.not_taken:
        print(f"\nsteps not taken (the run ended first; give a longer --duration): {', '.join(result.not_taken)}")
    died = any(result.silent_after.values())
    print(f"\nnodes that died or fell silent: {'some, see above' if died else 'none'}")
    return 0 if result.exit_code == 0 and not result.counts.accepted_details and not died else 1


if __name__ == "__main__":
    raise SystemExit(main())
