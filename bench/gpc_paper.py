"""Reproduce the GPC paper's claims, then go past them; prints the tables of docs/gpc.md.

All runs are closed loops of the in-process harness (crosshead_bringup.harness: plant
simulator, state estimation from the encoders, the controller core) on the planner's
scenarios (crosshead_planner.scenarios), metrics of DESIGN §7 (crosshead_bringup.metrics).

Tables:
1. the ``paper`` scenario: Ts = 10 ms, N = 10, lambda = 1e-10 in the paper's units,
   |u| <= 15 N m, the paper's law (no feedforward, prediction step = Ts);
2. the lambda sweep of paper 000 section 3.1 (1 ... 0) in the paper's units;
3. the horizon sweep (N = 5 ... 20);
4. paper 001 Fig. 10: SMC vs IDC vs GPC on one trajectory (tracking, torque TV);
5. stadium_fast: constrained GPC vs IDC with saturation (and GPC clipped).

Plants: ``perfect`` (the controller's model is the plant, as in the paper's simulation) and
``default`` (0.3 mm / 1 mrad geometric errors, quantised 2^18 encoders: a kinematic floor of
about 0.4 mm and 3 mrad that no controller using the nominal model can beat).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/gpc_paper.py [--figure docs/gpc_paper.png]``
"""
from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from crosshead_bringup.harness import run  # noqa: E402
from crosshead_bringup.metrics import metrics  # noqa: E402
from crosshead_controller.controller import Controller, ControllerSettings  # noqa: E402
from crosshead_model.geometry import load_robot  # noqa: E402
from crosshead_model.plant import load_plant, perfect_plant  # noqa: E402
from crosshead_planner.planner import PlannerSettings, plan_path  # noqa: E402
from crosshead_planner.scenarios import get_scenario  # noqa: E402

MODEL = load_robot()
PLANTS = {"perfect": perfect_plant, "default": load_plant}
#: the paper's law: prediction step = Ts, no feedforward, lambda in absolute units
PAPER_LAW = {"prediction_multiple": 1.0, "feedforward": 0.0, "paper_units": 1.0, "horizon": 10.0,
             "penalty": 1e-10}


def planned(name, period, torque_fraction=None):
    sc = get_scenario(name)
    frac = sc.torque_fraction if torque_fraction is None else torque_fraction
    settings = PlannerSettings(period=period, knot_period=period, torque_fraction=frac)
    return plan_path(sc.path(), sc.limits, MODEL, settings=settings, hold=sc.hold).trajectory


def closed_loop(plant, traj, strategy, period, gains=None, torque_limit=None):
    cs = ControllerSettings(strategy=strategy, period=period, torque_limit=torque_limit)
    if gains:
        cs = cs.with_gains(strategy, **gains)
    plant_spec = PLANTS[plant]()
    ctrl = Controller(plant_spec.nominal, cs)
    res = run(plant_spec, traj, cs, controller=ctrl)
    m = metrics(res)
    u = np.asarray(res.torques)
    d2 = np.diff(u, n=2, axis=0)
    m["extra"] = {
        "osc_Nm": float(np.sqrt(np.mean(d2 ** 2))) if len(d2) else 0.0,   # RMS second difference
        "overshoot_mm": overshoot(res, traj),
        "error": res.error,
    }
    m["diag"] = ctrl.strategy_diagnostics()
    return res, m


def overshoot(res, traj) -> float:
    """Largest distance of the true position from where it finally settles, after the
    reference has stopped (the stop's overshoot and ringing; the constant offset of the
    kinematic floor is not counted) [mm]."""
    t = np.asarray(res.t)
    motion_end = traj.end_time
    stop = np.flatnonzero(np.all(np.abs(traj.velocities) < 1e-9, axis=1) & (np.arange(traj.num_knots) > 0))
    if stop.size:
        # the first knot of the final rest
        rest = stop[-1]
        while rest > 0 and np.all(np.abs(traj.velocities[rest - 1]) < 1e-9):
            rest -= 1
        motion_end = traj.start_time + rest * traj.knot_period
    after = t >= motion_end - 1e-9
    if not np.any(after):
        return float("nan")
    pos = np.asarray(res.pose)[after, :2]
    return float(np.max(np.hypot(*(pos - pos[-1]).T)) * 1e3)


def row(label, m, extra=""):
    tr, tq, ex = m["tracking"], m["torque"], m["extra"]
    fail = f"  FAILED: {ex['error']}" if ex["error"] else ""
    return (f"| {label} | {tr['e_xy_max_mm']:.3f} | {tr['e_xy_rms_mm']:.3f} | {tr['e_psi_max_mrad']:.2f} | "
            f"{tq['peak_Nm']:.2f} | {tq['tv_per_s']:.0f} | {ex['osc_Nm']:.3f} | "
            f"{tq['saturated_fraction'] * 100:.1f} |{extra}{fail}")


HEADER = ("| {} | e_xy max [mm] | e_xy rms [mm] | e_psi max [mrad] | peak [N m] | TV [N m/s] | "
          "osc [N m] | sat [%] |{}")


def sigma_of_paper_setting():
    """sigma_max(G) at Ts = 10 ms, N = 10 at home, to convert lambda between units."""
    from crosshead_controller.gpc_model import PredictionModel
    pm = PredictionModel(MODEL.packed, 10, 0.01, "frozen")
    pm.update(np.zeros(3), np.zeros(3), np.zeros(4))
    return float(np.linalg.norm(pm.G, 2))


def table_paper(figure=None):
    period = 0.01
    traj = planned("paper", period)
    sig = sigma_of_paper_setting()
    print(f"\n## 1. The paper scenario (Ts 10 ms, N 10, lambda 1e-10 paper units = "
          f"{1e-10 / sig ** 2:.2e} relative, |u| <= 15 N m), stadium path {traj.duration:.2f} s")
    print(f"sigma_max(G) at home = {sig:.4e}\n")
    print(HEADER.format("plant", ""))
    print("|---|---|---|---|---|---|---|---|")
    results = {}
    for plant in PLANTS:
        res, m = closed_loop(plant, traj, "gpc", period, PAPER_LAW)
        results[plant] = res
        print(row(plant, m))
    if figure:
        draw(results["default"], traj, figure)


def table_lambda():
    period = 0.01
    traj = planned("paper", period)
    sig = sigma_of_paper_setting()
    lambdas = [1.0, 1e-2, 1e-4, 1e-6, 1e-8, 1e-9, 1e-10, 1e-11, 1e-12, 1e-14, 0.0]
    for plant in PLANTS:
        print(f"\n## 2. Lambda sweep, paper units, Ts 10 ms, N 10, {plant} plant")
        print(HEADER.format("lambda (relative)", ""))
        print("|---|---|---|---|---|---|---|---|")
        for lam in lambdas:
            _, m = closed_loop(plant, traj, "gpc", period, {**PAPER_LAW, "penalty": lam})
            print(row(f"{lam:g} ({lam / sig ** 2:.1e})", m))


def table_horizon():
    period = 0.01
    traj = planned("paper", period)
    print("\n## 3. Horizon sweep, lambda 1e-10 paper units, Ts 10 ms (step time: whole controller step)")
    print(HEADER.format("N", " step p50 [us] | step p99 [us] |"))
    print("|---|---|---|---|---|---|---|---|---|---|")
    for plant in PLANTS:
        for n in (5, 8, 10, 15, 20):
            _, m = closed_loop(plant, traj, "gpc", period, {**PAPER_LAW, "horizon": float(n)})
            lp = m["loop"]
            step = f" {lp['controller_step_us_p50']:.0f} | {lp['controller_step_us_p99']:.0f} |"
            print(row(f"{n} ({plant})", m, step))


def table_character():
    period = 0.002
    traj = planned("stadium", period)
    print("\n## 4. Paper 001 Fig. 10: SMC vs IDC vs GPC, stadium, Ts 2 ms (defaults of each)")
    for plant in PLANTS:
        print(f"\n{plant} plant\n")
        print(HEADER.format("strategy", ""))
        print("|---|---|---|---|---|---|---|---|")
        for label, strat, gains in [("smc", "smc", None), ("idc", "idc", None), ("gpc (defaults)", "gpc", None),
                                    ("gpc N 10 h = Ts (20 ms)", "gpc", {"prediction_multiple": 1.0}),
                                    ("gpc N 20 h = 5 Ts (200 ms)", "gpc", {"horizon": 20.0})]:
            _, m = closed_loop(plant, traj, strat, period, gains)
            print(row(label, m))


def table_fast():
    period = 0.002
    traj = planned("stadium_fast", period)
    print(f"\n## 5. stadium_fast ({traj.duration:.2f} s): constrained GPC vs IDC with saturation, "
          f"default plant, Ts 2 ms")
    for limit in (None, 10.0):
        what = "drive limit 15 N m" if limit is None else \
            f"controller torque limit {limit:g} N m (the plan needs up to 15 N m)"
        print(f"\n{what}\n")
        print(HEADER.format("strategy", " overshoot [mm] | QP solves | QP fallbacks |"))
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for label, strat, gains in [("idc (saturating)", "idc", None),
                                    ("gpc constrained", "gpc", None),
                                    ("gpc clipped", "gpc", {"constrained": 0.0}),
                                    ("gpc constrained, h = Ts", "gpc", {"prediction_multiple": 1.0}),
                                    ("gpc clipped, h = Ts", "gpc", {"prediction_multiple": 1.0, "constrained": 0.0})]:
            _, m = closed_loop("default", traj, strat, period, gains, torque_limit=limit)
            d = m["diag"]
            print(row(label, m, f" {m['extra']['overshoot_mm']:.3f} | {d.get('gpc.qp_solves', '-')} | "
                                f"{d.get('gpc.fallbacks', '-')} |"))


def draw(res, traj, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = np.asarray(res.t)
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax[0].plot(t, np.asarray(res.torques))
    ax[0].set_ylabel("torques [N m]")
    ax[0].legend([f"drive {i + 1}" for i in range(4)], ncol=4, fontsize=8)
    ax[1].plot(t, np.asarray(res.pose)[:, 0], t, np.asarray(res.pose)[:, 1], t, np.asarray(res.pose)[:, 2])
    ax[1].set_ylabel("x, y [m], psi [rad]")
    err = np.asarray(res.pose) - np.asarray(res.reference)
    ax[2].plot(t, np.hypot(err[:, 0], err[:, 1]) * 1e3, label="e_xy [mm]")
    ax[2].plot(t, np.abs(err[:, 2]) * 1e3, label="e_psi [mrad]")
    ax[2].set_ylabel("tracking error")
    ax[2].set_xlabel("t [s]")
    ax[2].legend(fontsize=8)
    fig.suptitle("GPC, paper setting (Ts 10 ms, N 10, lambda 1e-10), stadium, default plant")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    print(f"\nfigure: {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--figure", default=None, help="write the paper-scenario figure (PNG) here")
    ap.add_argument("--tables", default="12345", help="which tables to print, e.g. 14")
    args = ap.parse_args(argv)
    for key, fn in [("1", lambda: table_paper(args.figure)), ("2", table_lambda), ("3", table_horizon),
                    ("4", table_character), ("5", table_fast)]:
        if key in args.tables:
            fn()
            sys.stdout.flush()


if __name__ == "__main__":
    main()
