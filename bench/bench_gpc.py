"""Step time of the GPC strategy: p50/p99 for N = 5, 10, 15, 20 at Ts = 2 ms.

For each horizon three variants on the same closed loop (bench/gpc_loop.py, the default
plant, the stadium_fast stand-in whose torques reach the drive limit):

* ``unconstrained``: QR solve only, the optimum clipped at the limit;
* ``constrained``: the production path: QR, then OSQP only when the optimum leaves the box;
* ``qp_every_step``: OSQP on every step (``always_solve_qp``), the cost of the QP itself;
* ``binding``: h = Ts and a 10 N m torque limit, so that the limits bind often;
* ``binding_active_set``: the same with the exact active-set box solver instead of OSQP.

The step time is the strategy's ``step`` alone (the loop precomputes the reference so that
the preview costs a table lookup). A second table times the parts of one step. Prints
figures, asserts nothing. Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_gpc.py``.
OSQP stays silent (only the tables are printed); ``--qp-verbose`` lets it print its own output.
"""
from __future__ import annotations

import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from gpc_loop import run_closed_loop, stadium_fast_trajectory  # noqa: E402

from crosshead_controller.settings import make_strategy  # noqa: E402
from crosshead_model.geometry import load_robot  # noqa: E402

VARIANTS = {
    "unconstrained": {"constrained": False},
    "constrained": {},
    "qp_every_step": {"always_solve_qp": True},
    # h = Ts and a 10 N m limit: the limits bind on a sizeable share of the steps
    "binding": {"prediction_multiple": 1, "torque_limit": 10.0},
    "binding_active_set": {"prediction_multiple": 1, "torque_limit": 10.0, "qp_active_set": 1},
}
#: the strategy alone from a fresh reset at zero torque: no bumpless offset to decay
BASE = {"bumpless_time": 0.0}


def main(horizons=(5, 10, 15, 20), period=0.002, duration=None, *, qp_verbose=False, parts_repeat=400):
    model = load_robot()
    traj = stadium_fast_trajectory(model)
    print(f"GPC step time [us], Ts = {period * 1e3:g} ms, stadium_fast stand-in "
          f"({traj.duration:.2f} s), default plant, penalty 1e-5 relative")
    print("wall = perf_counter around step(); cpu = thread CPU time of the step (excludes preemption)")
    print(f"{'N':>3} {'variant':<18} {'wall p50':>8} {'wall p99':>8} {'cpu p50':>8} {'cpu p99':>8} "
          f"{'cpu max':>8} {'QP solves':>10} {'QP iter/solve':>13} {'fallbacks':>9} {'e_xy max mm':>11}")
    for n in horizons:
        for name, extra in VARIANTS.items():
            strat = make_strategy("gpc", model, {**BASE, "horizon": n, "qp_verbose": qp_verbose, **extra})
            res = run_closed_loop(strat, traj, period=period, duration=duration)
            d = res.tally.counts
            us, cpu = res.step_us, res.step_cpu_us
            solves = d["qp_solves"]
            it50 = d["qp_iterations"] / solves if solves else 0.0
            print(f"{n:>3} {name:<18} {np.percentile(us, 50):8.0f} {np.percentile(us, 99):8.0f} "
                  f"{np.percentile(cpu, 50):8.0f} {np.percentile(cpu, 99):8.0f} {cpu.max():8.0f} "
                  f"{solves:>10} {it50:>13.0f} {d['fallbacks']:>9} {res.metrics['e_xy_max_mm']:>11.3f}")
    parts(model, period, repeat=parts_repeat, qp_verbose=qp_verbose)


def far_input(model, period, ramp=0.03):
    """A ControlInput at rest whose reference leaves at once for a pose 3.6 cm away."""
    from crosshead_controller.strategy import ControlInput
    from crosshead_model.kinematics import drive_angles, jacobian
    from crosshead_model.trajectory import Trajectory
    target = np.array([0.03, -0.02, 0.2])
    x = np.linspace(0, 1, 6)[:, None]
    s = 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5
    sd = (30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4) / ramp
    sdd = (60 * x - 180 * x ** 2 + 120 * x ** 3) / ramp ** 2
    traj = Trajectory(0.0, ramp / 5, s * target, sd * target, sdd * target)
    g = model.geometry
    zero = np.zeros(3)
    cache = {}

    def preview(k, h):   # the step is always at t = 0: sample once (Trajectory.preview is slow)
        if (k, h) not in cache:
            cache[(k, h)] = traj.preview(0.0, k, h)
        return cache[(k, h)]

    return ControlInput(time=0.0, period=period, pose=zero, velocity=zero, drive_angles=drive_angles(g, zero),
                        drive_rates=np.zeros(4), jacobian=jacobian(g, zero), ref_pose=zero, ref_velocity=zero,
                        ref_acceleration=zero, preview=preview,
                        ref_drive_angles=drive_angles(g, zero), ref_drive_rates=np.zeros(4))


def parts(model, period, n=10, repeat=400, qp_verbose=False):
    """Time the parts of one step at N = 10 on a fixed state."""
    from crosshead_controller.gpc_model import assemble
    from crosshead_controller.gpc_qp import solve_min_norm, solve_qr
    strat = make_strategy("gpc", model, {**BASE, "horizon": n, "always_solve_qp": True, "qp_verbose": qp_verbose})
    inp = far_input(model, period)
    strat.reset(inp, np.zeros(4))
    strat.step(inp)
    ws = strat._ws
    m = ws.model
    s = strat.settings
    w = np.ascontiguousarray(inp.preview(n, ws.step)[0])

    def t_assemble():
        assemble(strat._packed, inp.pose, inp.velocity, np.zeros(4), m.mode_code, ws.step, m.dest, m.src,
                 strat.weights, w, ws.u_ff, False, np.zeros(4), s.penalty, 0.0, True, ws.power_vec, 3,
                 m.a_c, m.b_c, m.drift, m.phi, m.b_d, m.d_d, m.markov, m.free, m.G, ws.wg, ws.target,
                 ws.stacked)

    def t_qr():
        t_assemble()
        solve_qr(ws.stacked, 4 * n)

    def t_min_norm():
        solve_min_norm(ws.wg, ws.target, 1e-10)

    def t_step():
        strat.step(inp)

    print(f"\nparts of one step, N = {n} over {repeat} calls: wall p50, wall p99, cpu p50, cpu p99 [us]")
    for name, fn in [("linearise+discretise+G,f+stack (compiled)", t_assemble),
                     ("  + QR solve", t_qr), ("min-norm solve (lambda = 0, gelsy)", t_min_norm),
                     ("full step with OSQP (limits binding)", t_step)]:
        ts, cs = [], []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.thread_time()
            fn()
            ts.append(time.perf_counter() - t0)
            cs.append(time.thread_time() - c0)
        print(f"  {name:<45} {np.percentile(ts, 50) * 1e6:8.0f} {np.percentile(ts, 99) * 1e6:8.0f} "
              f"{np.percentile(cs, 50) * 1e6:8.0f} {np.percentile(cs, 99) * 1e6:8.0f}")


if __name__ == "__main__":
    main(qp_verbose="--qp-verbose" in sys.argv[1:])
