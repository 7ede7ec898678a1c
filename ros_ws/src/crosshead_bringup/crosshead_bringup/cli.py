"""The ``crosshead`` command: run the suite, report on a bag, replay it, compare strategies.

    crosshead run [--scenario NAME] [--strategy NAME] [--duration S] [--seed N] [--out DIR]
    crosshead report BAG [--out DIR]
    crosshead play BAG [--rate R] [--topics T ...]
    crosshead bag recover BAG      (an unfinished bag, its recorder killed, made readable)
    crosshead compare [--scenario NAME] [--strategies A B ...] [--out DIR]
    crosshead sweep --scenarios A B ... [--strategies A B ...] [--seeds A-B] [--out DIR]
    crosshead workspace antibacklash|conditioning [options]   (PNG maps)

Exit codes: 0 success; 1 a run, recovery or report failed or a node died (the message says
why); 2 bad arguments; 130 interrupted (SIGINT); 143 terminated (SIGTERM).
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def _add_run(sub) -> None:
    from crosshead_model.mechanism import mechanism_names

    from .suite import MODES, SCENARIOS
    p = sub.add_parser("run", help="run the whole suite on a scenario and record it",
                       description="Start sim, planner, controller, calibration and recorder on a private "
                                   "ROS domain, in lockstep; write the bag, report.json and figures.")
    p.add_argument("--mechanism", default=None, choices=mechanism_names(),
                   help="the robot: crosshead (default) or delta_3prs; picks its default robot, plant and "
                        "scenario (default: the scenario's)")
    p.add_argument("--scenario", default=None, choices=sorted(SCENARIOS),
                   help="scenario (default: stadium; delta_square with --mechanism delta_3prs)")
    p.add_argument("--strategy", default=None,
                   help="control strategy (default: the scenario's: idc; gpc for paper, pd_computed_torque on the "
                        "Delta)")
    p.add_argument("--duration", type=float, default=None,
                   help="sim time to run [s] (default: the planned trajectory plus its hold); a longer run "
                        "repeats the scenario's lap until it ends (unless --laps is given)")
    p.add_argument("--laps", type=int, default=None,
                   help="laps of the scenario's path (default: the scenario's; --duration follows)")
    p.add_argument("--seed", type=int, default=1, help="seed of the plant's deviations (default 1)")
    p.add_argument("--out", default=None, help="output directory (default runs/<time>-<scenario>-<strategy>)")
    p.add_argument("--plant", default="", help="plant YAML file (default: the default plant)")
    p.add_argument("--robot", default="", help="robot YAML the controller and planner use (default nominal)")
    p.add_argument("--no-calibration", action="store_true", help="do not start the calibration node")
    p.add_argument("--single-process", action="store_true", help="run every node in this process")
    p.add_argument("--mode", default="lockstep", choices=MODES,
                   help="lockstep on sim time (default; deterministic) or free_run: the drive node follows the "
                        "wall clock at real time, as real drives do")
    p.add_argument("--backend", default="simulated",
                   help="the drive node's backend: simulated (default) or cia402 (CiA 402 drives over CANopen; "
                        "on the default virtual bus, emulated drives with the plant behind them)")
    p.add_argument("--no-pinning", action="store_true",
                   help="let every node run on any CPU (default: the drive node and the controller get one of "
                        "their own, the other nodes the rest)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS domain id (default: a random private one)")
    p.add_argument("--no-report", action="store_true", help="skip report.json and figures")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:DRIVE@TIME[=VALUE]",
                   help="a fault of the plant (repeatable): KIND:DRIVE@TIME[+DURATION][=VALUE], drive 1-based, "
                        "times [s], e.g. torque_loss:2@1.0 or encoder_jump:3@2.0=0.01; kinds torque_loss, "
                        "torque_gain, locked, encoder_freeze, encoder_jump, encoder_noise, encoder_dropout "
                        "(the run's plant file, with them, is written to plant.yaml in the run directory)")


def _add_report(sub) -> None:
    p = sub.add_parser("report", help="metrics and figures from a recorded bag")
    p.add_argument("bag", help="bag directory")
    p.add_argument("--out", default=None, help="where report.json and figures go (default: beside the bag)")
    p.add_argument("--scenario", default=None, help="scenario name for the report (default: from the run's settings)")
    p.add_argument("--strategy", default=None, help="strategy name for the report")


def _add_compare(sub) -> None:
    from crosshead_model.mechanism import mechanism_names
    p = sub.add_parser("compare", help="run several strategies on one scenario in-process and compare")
    p.add_argument("--mechanism", default=None, choices=mechanism_names(),
                   help="the robot (default: the scenario's; crosshead when no scenario is named)")
    p.add_argument("--scenario", default=None, help="scenario (default: the mechanism's, stadium on the Crosshead)")
    p.add_argument("--strategies", nargs="+", default=None, help="default: every registered strategy")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--out", default=None, help="output directory (default runs/compare-<scenario>)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crosshead", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub)
    _add_report(sub)
    from .player import add_play_arguments
    add_play_arguments(sub.add_parser("play", help="republish a bag with its original timing"))
    _add_compare(sub)
    from .sweep import add_sweep_arguments
    add_sweep_arguments(sub.add_parser("sweep", help="a grid of in-process runs (scenarios x strategies x seeds) "
                                                     "on Dask, with statistics"))
    from .bag_recover import add_bag_arguments
    add_bag_arguments(sub.add_parser("bag", help="bag tools: recover an unfinished bag"))
    ws = sub.add_parser("workspace", help="anti-backlash regions and conditioning maps (PNG)",
                        add_help=False)
    ws.add_argument("rest", nargs=argparse.REMAINDER)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["workspace"]:
        from crosshead_controller.workspace_tool import main as workspace_main
        return int(workspace_main(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    try:
        if args.command == "run":
            from .run import run_suite
            return run_suite(args)
        if args.command == "report":
            from .report import report_command
            return report_command(args)
        if args.command == "play":
            from .player import run_play
            return int(run_play(args) or 0)
        if args.command == "compare":
            from .compare import compare_command
            return compare_command(args)
        if args.command == "sweep":
            from .sweep import sweep_command
            return sweep_command(args)
        if args.command == "bag":
            from .bag_recover import bag_command
            return bag_command(args)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130
    return 2


def console_main() -> None:
    """The ``crosshead`` console script: ``main``, then out without the interpreter's
    teardown (crosshead_ros.main.leave_process), which a report's imports make slow."""
    from crosshead_ros.main import leave_process
    leave_process(main())


if __name__ == "__main__":
    console_main()
