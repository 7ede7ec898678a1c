"""OSQP stays silent unless asked: nothing reaches stdout during a GPC run or bench_gpc.py.

OSQP 1.1 prints "Polishing not needed" from C, past Python's sys.stdout, whenever a polished
solve has no active constraint, whatever its ``verbose`` setting; so the checks capture file
descriptor 1 itself (capfd). The verbose run shows the capture would see it.
"""
import os
import sys

import numpy as np

from crosshead_bringup.harness import run
from crosshead_controller.controller import ControllerSettings
from crosshead_controller.settings import make_strategy
from crosshead_model.geometry import load_robot
from crosshead_model.plant import load_plant

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "bench"))
import bench_gpc  # noqa: E402
from gpc_loop import run_closed_loop, stadium_fast_trajectory  # noqa: E402

MODEL = load_robot()


def _qp_every_step(**extra):
    """The strategy and the QP counts of its steps (summed over the run)."""
    strategy = make_strategy("gpc", MODEL, {"horizon": 5, "always_solve_qp": True, "bumpless_time": 0.0, **extra})
    result = run_closed_loop(strategy, stadium_fast_trajectory(MODEL), period=0.002, duration=0.05)
    return strategy, result.tally.counts


def test_a_gpc_run_with_a_qp_every_step_prints_nothing(capfd):
    _, counts = _qp_every_step()
    out, _ = capfd.readouterr()
    assert counts["qp_solves"] == 25 and counts["qp_failures"] == 0
    assert out == ""


def test_asked_to_it_prints(capfd):
    _, counts = _qp_every_step(qp_verbose=True)
    out, _ = capfd.readouterr()
    assert counts["qp_solves"] == 25
    assert "Polishing not needed" in out      # what the silent runs hold back


def test_the_silent_and_the_verbose_solves_agree(capfd):
    quiet, _ = _qp_every_step()
    loud, _ = _qp_every_step(qp_verbose=True)
    capfd.readouterr()
    np.testing.assert_array_equal(quiet.plan, loud.plan)


def test_the_controller_prints_nothing_while_the_limits_bind(capfd):
    result = run(load_plant(), "stadium", ControllerSettings(strategy="gpc", torque_limit=1.0), duration=0.4)
    out, _ = capfd.readouterr()
    assert result.saturated.any()             # the QP was in use
    assert out == ""


def test_bench_gpc_prints_its_tables_only(capfd):
    bench_gpc.main(horizons=(5,), duration=0.02, parts_repeat=2)
    out, _ = capfd.readouterr()
    lines = out.splitlines()
    assert lines[0].startswith("GPC step time [us]") and len(lines) == 3 + len(bench_gpc.VARIANTS) + 6
    assert "Polishing" not in out and "OSQP v" not in out and "iter" not in out.lower().replace("iter/solve", "")
