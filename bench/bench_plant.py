"""Plant and lockstep benchmark: prints figures, asserts nothing.

    .venv/bin/python bench/bench_plant.py [--steps 5000] [--lockstep-steps 2000] [--no-ros]

1. Plant steps without ROS at Ts = 2 ms and the default substeps (step + read per period,
   as the sim node does): time per step p50/p99 [us] and the real-time factor; the same
   for the reference path (kernels.integrate_rk4 plus PlantSpec.encoder_readings, the
   simulator's first version) for comparison.
2. One forward-dynamics evaluation [us]: the compiled kernel called from Python, the
   checked Python wrapper, and the cost inside the compiled integrator (RK4 time / number
   of evaluations).
3. The lockstep loop through ROS between two processes: sim_node (its console script) and
   a scripted torque driver in this process (also listening to robot_markers, as a viewer
   or the recorder would); steps per second and the driver's round trip
   (command sent -> next state received) p50/p99, for the sim node's executors.
4. Free-run at real-time factor 1 with the driver answering: the wall-clock timer's tick
   interval p50/p99 (soft real-time jitter) and the achieved real-time factor, as the sim
   node reports them in /diagnostics.

Set OPENBLAS_NUM_THREADS=1 (DESIGN §3). Figures depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 0.002


def _profile(k: int) -> np.ndarray:
    t = k * PERIOD
    return np.array([0.8 * np.cos(9 * t), 0.6 * np.cos(13 * t + 1), -0.7 * np.cos(7 * t), 0.3 * np.cos(17 * t)])


def _percentiles(samples_ns: np.ndarray) -> tuple[float, float, float]:
    us = samples_ns / 1e3
    return float(np.percentile(us, 50)), float(np.percentile(us, 99)), float(us.mean())


def bench_plant(steps: int) -> None:
    from crosshead_model import kernels
    from crosshead_model.plant import load_plant
    from crosshead_model.plant_simulator import PlantSimulator

    plant = load_plant()
    sim = PlantSimulator(plant, period=PERIOD)
    torques = [_profile(k) for k in range(steps)]
    for k in range(200):                       # compile / warm caches
        sim.step(torques[k])
        sim.read()
    sim.reset()
    times = np.empty(steps)
    clock = time.perf_counter_ns
    for k in range(steps):
        t0 = clock()
        sim.step(torques[k])
        sim.read()
        times[k] = clock() - t0
    p50, p99, mean = _percentiles(times)
    print(f"plant step + read (Ts = {PERIOD * 1e3:.0f} ms, {sim.substeps} RK4 substeps, {steps} steps):")
    print(f"  p50 {p50:6.1f} us   p99 {p99:6.1f} us   mean {mean:6.1f} us   "
          f"real-time factor {PERIOD / (mean * 1e-6):6.1f}x (from the mean), {PERIOD / (p50 * 1e-6):6.1f}x (p50)")

    # the first version's path: integrate_rk4 then a dozen small numpy operations
    packed = kernels.pack_model(plant.model)
    y = np.zeros(8)
    table, jac = np.empty((4, kernels.L_SIZE)), np.empty((4, 3))
    rng = np.random.default_rng(0)
    lim = plant.model.drives.torque_limit
    for k in range(steps):
        t0 = clock()
        u = np.clip(torques[k], -lim, lim)
        kernels.integrate_rk4(packed, y, u, PERIOD, sim.substeps)
        kernels.leg_table(packed, y[0:3], table)
        plant.encoder_readings(table[:, kernels.L_ARM], rng)
        kernels.jacobian_from_table(table, jac)
        jac @ y[3:6]
        times[k] = clock() - t0
    p50, p99, mean = _percentiles(times)
    print(f"  reference path (integrate_rk4 + encoder_readings): p50 {p50:6.1f} us   p99 {p99:6.1f} us   "
          f"real-time factor {PERIOD / (mean * 1e-6):6.1f}x")


def bench_forward_dynamics(calls: int) -> None:
    from crosshead_model import kernels
    from crosshead_model import plant_simulator as ps
    from crosshead_model.dynamics import forward_dynamics
    from crosshead_model.plant import load_plant

    model = load_plant().model
    packed = kernels.pack_model(model)
    q, qd, u = np.array([0.02, -0.01, 0.1]), np.array([0.1, 0.05, -0.3]), np.array([1.0, -0.5, 0.3, 0.2])
    qdd, rates = np.empty(3), np.empty(2)
    clock = time.perf_counter_ns

    def per_call(fn, n):
        fn()
        t0 = clock()
        for _ in range(n):
            fn()
        return (clock() - t0) / n / 1e3

    kernel_us = per_call(lambda: kernels.forward_dynamics_into(packed, q, qd, u, qdd, rates), calls)
    wrapper_us = per_call(lambda: forward_dynamics(model, q, qd, u, packed=packed), calls)
    y = np.concatenate([q, qd, np.zeros(2)])
    work = np.zeros(ps.W_SIZE)
    substeps = 20                                  # long enough that the call overhead is negligible
    inner_us = per_call(lambda: ps._rk4(packed, y.copy(), u, PERIOD, substeps, work), calls // 10) / (4 * substeps)
    print("forward dynamics, one evaluation:")
    print(f"  compiled kernel called from Python {kernel_us:5.2f} us   Python wrapper (checked) {wrapper_us:5.2f} us"
          f"   inside the compiled integrator {inner_us:5.2f} us")


def _sim_command() -> list[str]:
    script = ROOT / ".venv" / "bin" / "sim_node"
    return [str(script)] if script.exists() else [sys.executable, "-m", "crosshead_sim.sim_node"]


def bench_lockstep(steps: int, sim_executor: str, driver_executor: str, domain: int) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from crosshead_sim.torque_driver import TorqueDriver

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), CROSSHEAD_EXECUTOR=sim_executor)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "crosshead_model"), str(ROOT / "sim_node"),
                                         env.get("PYTHONPATH", "")])
    duration = steps * PERIOD
    proc = subprocess.Popen([*_sim_command(), "--ros-args", "-p", f"duration:={duration}",
                             "-p", "command_timeout:=0.2", "-p", "publish_markers:=true"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = TorqueDriver(context=ctx)
    # a viewer (or the recorder) listening to the markers, so that their cost is included
    from visualization_msgs.msg import MarkerArray
    markers = []
    node.create_subscription(MarkerArray, "robot_markers", markers.append, 10)
    if driver_executor == "events":
        from rclpy.experimental import EventsExecutor
        ex = EventsExecutor(context=ctx)
    else:
        ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    first = None
    deadline = time.monotonic() + 120.0
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
            if first is None and node.answered:
                first = (time.monotonic(), len(node.answered))
        end = time.monotonic()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    if first is None or len(node.answered) < 10:
        print(f"  sim {sim_executor:6s} driver {driver_executor:6s}: no lockstep run (sim exit {proc.returncode})")
        return
    rate = (len(node.answered) - first[1]) / (end - first[0])
    rt = np.array(node.round_trips[50:]) * 1e9
    p50, p99, _ = _percentiles(rt)
    print(f"  sim {sim_executor:6s} driver {driver_executor:6s}: {rate:7.0f} steps/s "
          f"(real-time factor {rate * PERIOD:4.2f}x)   round trip p50 {p50:6.0f} us   p99 {p99:6.0f} us"
          f"   ({len(node.answered)} answers, {len(markers)} marker arrays)")


def bench_free_run(seconds: float, domain: int) -> None:
    """Free-run at real-time factor 1 with the torque driver answering: tick jitter from /diagnostics."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from crosshead_sim.torque_driver import TorqueDriver

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "crosshead_model"), str(ROOT / "sim_node"),
                                         env.get("PYTHONPATH", "")])
    proc = subprocess.Popen([*_sim_command(), "--ros-args", "-p", "mode:=free_run", "-p", f"duration:={seconds}",
                             "-p", "diagnostics_period:=0.5"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = TorqueDriver(context=ctx)
    diags = []
    node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    deadline = time.monotonic() + seconds + 60.0
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        for _ in range(10):
            ex.spin_once(timeout_sec=0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    running = [{kv.key: kv.value for kv in d.status[0].values} for d in diags]
    running = [v for v in running if v.get("state") == "running"]
    if not running:
        print("  free-run: no diagnostics received")
        return
    last = running[-1]
    rtfs = [float(v["rtf"]) for v in running[1:]] or [float(last["rtf"])]
    print(f"free-run at real-time factor 1, {seconds} s, controller answering every state:")
    print(f"  timer tick interval p50 {float(last['tick_interval_us_p50']):6.0f} us  "
          f"p99 {float(last['tick_interval_us_p99']):6.0f} us (nominal 2000 us)   achieved rtf "
          f"{min(rtfs):.3f} .. {max(rtfs):.3f}   overrun steps {last['overrun_steps']}   "
          f"watchdog trips {last['watchdog_trips']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="plant steps to time")
    parser.add_argument("--lockstep-steps", type=int, default=2000, help="steps of each lockstep run")
    parser.add_argument("--no-ros", action="store_true", help="skip the lockstep runs")
    parser.add_argument("--domain", type=int, default=17, help="ROS domain id of the lockstep runs")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    bench_plant(args.steps)
    bench_forward_dynamics(20000)
    if not args.no_ros:
        print(f"lockstep through ROS, two processes, {args.lockstep_steps} steps at Ts = 2 ms:")
        for sim_executor, driver_executor in (("events", "single"), ("single", "single"), ("events", "events")):
            bench_lockstep(args.lockstep_steps, sim_executor, driver_executor, args.domain)
        bench_free_run(4.0, args.domain)


if __name__ == "__main__":
    main()
