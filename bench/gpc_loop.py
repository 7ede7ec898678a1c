"""A bare closed loop for timing strategies (no ROS, no controller core).

The GPC's tests and ``gpc_paper.py`` use the suite's harness (crosshead_bringup.harness) and
the planner's scenarios; this loop stays for ``bench_gpc.py``, where only the strategy's own
step time should be measured (the reference comes from a precomputed table).

PlantSimulator (the true robot) <- strategy torques; the strategy sees only what the
controller node would: the encoder readings turned into a pose by forward kinematics of the
controller's model, velocity by least squares from the drive rates, and the reference with
its preview. Metrics follow DESIGN §7 (tracking from the sim's ground truth against the
reference by stamp; torque total variation per second).

Also a stand-in for the stadium scenario (DESIGN §9), written before the planner landed:
the stadium path with quintic speed ramps and psi = 0.3 sin(2 pi s / L);
``stadium_fast_trajectory`` picks the cruise speed whose nominal torques just reach the
drive limit (not time-scaled on the arcs as the planner's plan is, so it is harsher).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from crosshead_controller.strategy import ControlInput, StrategyTally
from crosshead_model.dynamics import inverse_dynamics_batch
from crosshead_model.geometry import RobotModel, load_robot
from crosshead_model.kinematics import drive_angles, forward_kinematics, jacobian, velocity_from_drive_rates
from crosshead_model.plant import PlantSpec, load_plant
from crosshead_model.plant_simulator import PlantError, PlantSimulator
from crosshead_model.redundancy import projector
from crosshead_model.trajectory import Trajectory


# -- the stadium stand-in --------------------------------------------------------------------
def _stadium_segments(laps: int = 2):
    """Segments as (kind, data, length): ('line', (p0, p1)) or ('arc', (centre, r, a0, sweep))."""
    segs = [("line", (np.zeros(2), np.array([-0.05, -0.05])))]
    for _ in range(laps):
        segs += [("line", (np.array([-0.05, -0.05]), np.array([0.05, -0.05]))),
                 ("arc", (np.array([0.05, 0.0]), 0.05, -np.pi / 2, np.pi)),
                 ("line", (np.array([0.05, 0.05]), np.array([-0.05, 0.05]))),
                 ("arc", (np.array([-0.05, 0.0]), 0.05, np.pi / 2, np.pi))]
    out = []
    for kind, data in segs:
        length = np.linalg.norm(data[1] - data[0]) if kind == "line" else data[1] * data[3]
        out.append((kind, data, float(length)))
    return out


def _path_point(segs, s: np.ndarray):
    """Position, d/ds and d2/ds2 (M, 2) each at path arc lengths s (M,)."""
    starts = np.concatenate([[0.0], np.cumsum([g[2] for g in segs])])
    idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(segs) - 1)
    p = np.zeros((s.size, 2))
    dp = np.zeros_like(p)
    ddp = np.zeros_like(p)
    for k, (kind, data, length) in enumerate(segs):
        m = idx == k
        if not np.any(m):
            continue
        loc = np.clip(s[m] - starts[k], 0.0, length)
        if kind == "line":
            t = (data[1] - data[0]) / length
            p[m] = data[0] + loc[:, None] * t
            dp[m] = t
        else:
            c, r, a0, _sw = data
            a = a0 + loc / r
            p[m] = c + r * np.column_stack([np.cos(a), np.sin(a)])
            dp[m] = np.column_stack([-np.sin(a), np.cos(a)])
            ddp[m] = -np.column_stack([np.cos(a), np.sin(a)]) / r
    return p, dp, ddp, starts


def _smoothstep(x):
    """Quintic 0 -> 1 on [0, 1] and its first two derivatives (clamped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return (10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5, 30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4,
            60 * x - 180 * x ** 2 + 120 * x ** 3)


def _speed_profile(times, length, v_max, ramp_time):
    """Arc length, speed and its rate (M,) of a rest-to-rest move: quintic speed ramps and cruise."""
    ramp_time = min(ramp_time, length / v_max)   # the two ramps cover at most the length
    ramp_dist = 0.5 * v_max * ramp_time
    cruise = (length - 2 * ramp_dist) / v_max

    def ramp(tau):   # speed smoothstep V, its integral S and derivative
        v, a, _ = _smoothstep(tau)
        tau = np.clip(tau, 0.0, 1.0)
        return 2.5 * tau ** 4 - 3 * tau ** 5 + tau ** 6, v, a

    s = np.full_like(times, length)
    sd = np.zeros_like(times)
    sdd = np.zeros_like(times)
    up = times <= ramp_time
    sr, vr, ar = ramp(times[up] / ramp_time)
    s[up], sd[up], sdd[up] = v_max * ramp_time * sr, v_max * vr, v_max * ar / ramp_time
    mid = (times > ramp_time) & (times <= ramp_time + cruise)
    s[mid] = ramp_dist + v_max * (times[mid] - ramp_time)
    sd[mid] = v_max
    down = (times > ramp_time + cruise) & (times <= 2 * ramp_time + cruise)
    sr, vr, ar = ramp(1.0 - (times[down] - ramp_time - cruise) / ramp_time)
    s[down] = length - v_max * ramp_time * sr
    sd[down] = v_max * vr
    sdd[down] = -v_max * ar / ramp_time
    return s, sd, sdd, 2 * ramp_time + cruise


def stadium_trajectory(*, v_max: float = 0.4, ramp_time: float = 0.5, laps: int = 2,
                       hold: float = 0.5, start_time: float = 0.0, knot_period: float = 0.01,
                       psi_amplitude: float = 0.3) -> Trajectory:
    """The stadium path of DESIGN §9 (a stand-in for the planner's scenario).

    From home a rest-to-rest move to (-0.05, -0.05) (the corner there is sharp), then the
    laps as one rest-to-rest move with quintic speed ramps of ``ramp_time`` [s] and cruise
    speed ``v_max`` [m/s]; psi = A sin(2 pi s / L) over the laps; then ``hold`` [s] at rest.
    """
    segs = _stadium_segments(laps)
    lead = segs[0][2]
    lap_len = sum(g[2] for g in segs[1:5])
    lead_time = max(0.2, np.sqrt(5.77 * lead / 2.0))        # peak acceleration ~2 m/s^2
    t_lead = np.arange(0.0, lead_time, knot_period)
    x, x1, x2 = _smoothstep(t_lead / lead_time)
    s_lead, sd_lead, sdd_lead = lead * x, lead * x1 / lead_time, lead * x2 / lead_time ** 2
    _, _, _, t_laps = _speed_profile(np.zeros(1), laps * lap_len, v_max, ramp_time)
    t_rest = np.arange(0.0, t_laps + hold + 1e-12, knot_period)
    s_l, sd_l, sdd_l, _ = _speed_profile(t_rest, laps * lap_len, v_max, ramp_time)
    s = np.concatenate([s_lead, lead + s_l])
    sd = np.concatenate([sd_lead, sd_l])
    sdd = np.concatenate([sdd_lead, sdd_l])
    p, dp, ddp, _ = _path_point(segs, s)
    pos = np.zeros((s.size, 3))
    vel = np.zeros_like(pos)
    acc = np.zeros_like(pos)
    pos[:, :2] = p
    vel[:, :2] = dp * sd[:, None]
    acc[:, :2] = ddp * (sd ** 2)[:, None] + dp * sdd[:, None]
    lap = np.arange(s.size) >= t_lead.size
    k = 2 * np.pi / lap_len
    sn, cs = np.sin(k * s_l), np.cos(k * s_l)
    pos[lap, 2] = psi_amplitude * sn
    vel[lap, 2] = psi_amplitude * k * cs * sd_l
    acc[lap, 2] = psi_amplitude * (-k * k * sn * sd_l ** 2 + k * cs * sdd_l)
    return Trajectory(start_time, knot_period, pos, vel, acc)


def peak_nominal_torque(model: RobotModel, traj: Trajectory, dt: float = 0.002) -> float:
    """Largest |u| of the nominal minimum-norm inverse dynamics along a trajectory [N m]."""
    t = np.arange(traj.start_time, traj.end_time, dt)
    q, qd, qdd = traj.sample_many(t)
    return float(np.nanmax(np.abs(inverse_dynamics_batch(model, q, qd, qdd))))


def stadium_fast_trajectory(model: RobotModel | None = None, *, fraction: float = 1.0) -> Trajectory:
    """Stadium at the cruise speed whose nominal peak torque is ``fraction`` of the drive limit."""
    model = model or load_robot()
    limit = float(np.min(model.drives.torque_limit)) * fraction
    lo, hi = 0.4, 3.0
    for _ in range(18):
        v = 0.5 * (lo + hi)
        tr = stadium_trajectory(v_max=v, ramp_time=max(0.1, 0.2 / v))
        if peak_nominal_torque(model, tr) > limit:
            hi = v
        else:
            lo = v
    return stadium_trajectory(v_max=lo, ramp_time=max(0.1, 0.2 / lo))


# -- the loop ---------------------------------------------------------------------------------
@dataclass
class LoopResult:
    """Arrays (K samples) and the DESIGN §7 metrics of one closed-loop run.

    ``step_us`` is the wall time of each strategy step, ``step_cpu_us`` its thread CPU time
    (the same without the time the OS gave to other processes: on a shared machine the wall
    p99 measures the neighbours as much as the code). ``tally`` holds the strategy's results
    over the run (its counts summed, its latest figures), as the controller keeps them.
    """

    time: np.ndarray
    pose: np.ndarray
    reference: np.ndarray
    torque: np.ndarray
    estimate: np.ndarray
    step_us: np.ndarray
    failed: str = ""
    step_cpu_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    metrics: dict = field(default_factory=dict)
    tally: StrategyTally = field(default_factory=StrategyTally)


def _metrics(res: LoopResult, model: RobotModel, limit: np.ndarray, period: float) -> dict:
    err = res.pose - res.reference
    exy = np.hypot(err[:, 0], err[:, 1]) * 1e3
    epsi = np.abs(err[:, 2]) * 1e3
    u = res.torque
    du = np.abs(np.diff(u, axis=0)).sum(axis=1)
    duration = max(period * len(u), period)
    internal = []
    for q, uk in zip(res.estimate[:: max(1, len(u) // 400)], u[:: max(1, len(u) // 400)]):
        jac = jacobian(model.geometry, q)
        internal.append(np.linalg.norm(uk - projector(jac) @ uk))
    return {
        "e_xy_max_mm": float(exy.max()), "e_xy_rms_mm": float(np.sqrt(np.mean(exy ** 2))),
        "e_psi_max_mrad": float(epsi.max()), "e_psi_rms_mrad": float(np.sqrt(np.mean(epsi ** 2))),
        "peak_Nm": float(np.abs(u).max()), "tv_per_s": float(du.sum() / duration),
        "saturated_fraction": float(np.mean(np.any(np.abs(u) >= limit - 1e-6, axis=1))),
        "internal_rms_Nm": float(np.sqrt(np.mean(np.square(internal)))),
        "step_us_p50": float(np.percentile(res.step_us, 50)) if len(res.step_us) else 0.0,
        "step_us_p99": float(np.percentile(res.step_us, 99)) if len(res.step_us) else 0.0,
        "steps": int(len(u)), "failed": res.failed,
    }


class GridPreview:
    """The reference sampled once on a grid of half the control period, looked up by index.

    ``Trajectory.preview`` costs ~0.3 ms a call on this machine (numpy overhead on small
    arrays), more than the GPC step itself; the loop precomputes the samples so that the
    measured step time is the strategy's. Lookups are exact for step periods that are
    multiples of period / 2 (every previewing strategy here asks for those).
    """

    def __init__(self, traj: Trajectory, start: float, period: float, duration: float, max_ahead: float):
        self.start = start
        self.dt = 0.5 * period
        count = int(np.ceil((duration + max_ahead) / self.dt)) + 2
        self.q, self.qd, self.qdd = traj.sample_many(start + self.dt * np.arange(count))
        self.traj = traj

    def preview(self, t: float, steps: int, step_period: float):
        base = (t - self.start) / self.dt
        stride = step_period / self.dt
        i0, si = int(round(base)), int(round(stride))
        if abs(base - i0) > 1e-6 or abs(stride - si) > 1e-6 or i0 + si * steps >= len(self.q):
            return self.traj.preview(t, steps, step_period)
        idx = i0 + si * np.arange(1, steps + 1)
        return self.q[idx], self.qd[idx], self.qdd[idx]


def run_closed_loop(strategy, traj: Trajectory, *, period: float = 0.002, duration: float | None = None,
                    plant: PlantSpec | None = None, model: RobotModel | None = None,
                    initial_pose=None, stop_on_error_m: float = 0.05, max_ahead: float = 1.0) -> LoopResult:
    """Run ``strategy`` against the simulated plant along ``traj``.

    Args:
        strategy: an object with the Strategy protocol (its step returns a StrategyResult).
        traj: the reference. duration: simulated time [s] (default: to the trajectory's end).
        plant: the true robot (default: the default plant file). model: the controller's
            model (default: the nominal robot).
        stop_on_error_m: abort (recorded in ``failed``) when the tracking error exceeds this.
        max_ahead: longest preview any strategy asks for [s] (sizes the sample grid).
    """
    plant = plant or load_plant()
    model = model or load_robot()
    geom = model.geometry
    start = traj.positions[0] if initial_pose is None else np.asarray(initial_pose, dtype=float)
    sim = PlantSimulator(plant, period=period, initial_pose=start)
    sim.reset(start, np.zeros(3), traj.start_time)
    duration = traj.end_time - traj.start_time if duration is None else duration
    steps = int(round(duration / period))
    grid = GridPreview(traj, traj.start_time, period, duration, max_ahead)
    out_t = np.zeros(steps)
    out_pose = np.zeros((steps, 3))
    out_ref = np.zeros((steps, 3))
    out_u = np.zeros((steps, 4))
    out_est = np.zeros((steps, 3))
    out_us = np.zeros(steps)
    out_cpu = np.zeros(steps)
    guess = None
    failed = ""
    first = True
    tally = StrategyTally()
    k = 0
    for k in range(steps):
        t = sim.time
        rd = sim.read()
        fk = forward_kinematics(geom, rd.positions, guess)
        guess = fk.pose
        jac = jacobian(geom, fk.pose)
        vel = velocity_from_drive_rates(jac, rd.velocities)
        k2 = 2 * k
        rq, rv, ra = grid.q[k2], grid.qd[k2], grid.qdd[k2]
        ref_jac = jacobian(geom, rq)
        inp = ControlInput(
            time=t, period=period, pose=fk.pose, velocity=vel, drive_angles=rd.positions,
            drive_rates=rd.velocities, jacobian=jac, ref_pose=rq, ref_velocity=rv,
            ref_acceleration=ra, preview=lambda n, h, _t=t: grid.preview(_t, n, h),
            ref_drive_angles=drive_angles(geom, rq), ref_drive_rates=ref_jac @ rv)
        if first:
            strategy.reset(inp, np.zeros(4))
            first = False
        t0, c0 = time.perf_counter(), time.thread_time()
        result = strategy.step(inp)
        out_us[k] = (time.perf_counter() - t0) * 1e6
        out_cpu[k] = (time.thread_time() - c0) * 1e6
        tally.add(result)
        u = result.torques
        out_t[k], out_pose[k], out_ref[k], out_u[k], out_est[k] = t, sim.pose, rq, u, fk.pose
        if not np.all(np.isfinite(u)):
            failed = f"non-finite torque at t = {t:.3f}"
            break
        if np.linalg.norm(sim.pose[:2] - rq[:2]) > stop_on_error_m:
            failed = f"tracking error above {stop_on_error_m} m at t = {t:.3f}"
            break
        try:
            sim.step(u)
        except PlantError as exc:
            failed = str(exc)
            break
    n = k + 1
    res = LoopResult(out_t[:n], out_pose[:n], out_ref[:n], out_u[:n], out_est[:n], out_us[:n], failed,
                     step_cpu_us=out_cpu[:n], tally=tally)
    res.metrics = _metrics(res, model, model.drives.torque_limit, period)
    return res
