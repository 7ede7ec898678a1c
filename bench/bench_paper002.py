"""Paper 002's claim on the Delta 3-PRS, measured: prints figures, asserts nothing.

How closely the suite's PD with model compensation makes each drive error obey
e'' + k_D e' + k_P e = 0.

    .venv/bin/python bench/bench_paper002.py [--duration 0.8] [--reference sine|helix]

The law is the real strategy (``make_strategy("pd_computed_torque", ...)``) on a moving
reference, started a few mm off it. Three ways of running it, for each gain set:

1. per stage: exact model, no friction, perfect plant, the law evaluated at every RK stage
   (``DeltaPlantSimulator.step_law``): the closed form holds up to the integrator's error;
2. held: the same, with the law evaluated once per 2 ms period and its efforts held over
   the period (``sim.step``, zero-order hold), as a real drive does;
3. on the plant: the nominal robot controlling the default plant (seeded geometry and
   encoder offset deviations, friction, 1 um quantisation) through the controller's state
   estimator, efforts held.

Each figure is the departure max over time and drives of |e - e_closed|, e_closed the
closed form with the run's own e(0) and e'(0), as a fraction of max|e(0)| and in um. The
paper's eq. 14 writes the solution as A exp(-delta t) sin(omega t + alpha) with
omega^2 = k_P; the closed form here has the damped frequency sqrt(k_P - k_D^2 / 4) and no
oscillation at all for k_D >= 2 sqrt(k_P).

The test tests/controller/test_paper002_delta.py uses these functions; it does not run this
table.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from crosshead_controller.estimator import StateEstimator  # noqa: E402
from crosshead_controller.settings import make_strategy  # noqa: E402
from crosshead_controller.strategy import ControlInput  # noqa: E402
from crosshead_model.delta_3prs import DELTA_3PRS, DeltaPlant, DeltaRobot, perfect_plant  # noqa: E402

MECH = DELTA_3PRS
PERIOD = 0.002
#: (name, k_P [1/s^2], k_D [1/s]): the same k_P, damping ratio 0.25, 1 and 5/3
GAIN_CASES = (("under-damped", 3600.0, 30.0), ("critical", 3600.0, 120.0), ("over-damped", 3600.0, 200.0))
#: where the platform starts relative to the reference start [m], and its velocity relative
#: to the reference velocity [m/s]
START_OFFSET = np.array([0.003, -0.002, 0.002])
START_VELOCITY = np.array([0.0, 0.04, -0.03])
#: RK4 substeps of the per-stage runs: one (the simulator's own choice here) leaves 1-5e-6 of
#: e(0) at these gains, and RK4's error falls 16-fold with each halving of the substep
STAGE_SUBSTEPS = 4

#: a reference: time [s] -> (pose, velocity, acceleration), each (3,)
Reference = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


# -- the closed form --------------------------------------------------------------------------
def closed_form(t, e0, ed0, kp: float, kd: float) -> np.ndarray:
    """The solution of e'' + kd e' + kp e = 0 with e(0) = e0, e'(0) = ed0 at times t.

    t (T,) and e0, ed0 (n,) give (T, n). With delta = kd / 2 and gap = delta^2 - kp:
    under-damped (gap < 0) exp(-delta t) (e0 cos(w t) + (ed0 + delta e0) sin(w t) / w) with
    the damped frequency w = sqrt(-gap); critical (gap = 0) the limit exp(-delta t) (e0 +
    (ed0 + delta e0) t); over-damped (gap > 0) cosh and sinh of r t, r = sqrt(gap), in place of
    cos and sin: the two real exponentials, written so that nothing cancels near critical.
    """
    t = np.asarray(t, dtype=float).reshape(-1, 1)
    e0 = np.asarray(e0, dtype=float).reshape(1, -1)
    ed0 = np.asarray(ed0, dtype=float).reshape(1, -1)
    delta = 0.5 * kd
    gap = delta * delta - kp
    slope = ed0 + delta * e0
    if abs(gap) <= 1e-12 * kp:
        return np.exp(-delta * t) * (e0 + slope * t)
    if gap < 0.0:
        omega = math.sqrt(-gap)
        return np.exp(-delta * t) * (e0 * np.cos(omega * t) + slope * np.sin(omega * t) / omega)
    r = math.sqrt(gap)
    slow, fast = np.exp((r - delta) * t), np.exp((-r - delta) * t)
    # exp(-delta t) sinh(r t) / r = slow (1 - exp(-2 r t)) / (2 r), which tends to t as r -> 0
    return 0.5 * e0 * (slow + fast) + slope * slow * (-np.expm1(-2.0 * r * t)) / (2.0 * r)


def paper_eq14(t, e0, ed0, kp: float, kd: float) -> np.ndarray:
    """Paper 002's eq. 14 fitted to e(0), e'(0): A exp(-delta t) sin(omega t + alpha) with
    delta = kd / 2 and omega = sqrt(kp) as its eq. 13 defines them."""
    t = np.asarray(t, dtype=float).reshape(-1, 1)
    e0 = np.asarray(e0, dtype=float).reshape(1, -1)
    ed0 = np.asarray(ed0, dtype=float).reshape(1, -1)
    delta, omega = 0.5 * kd, math.sqrt(kp)
    # A sin(alpha) = e0, A omega cos(alpha) - delta A sin(alpha) = ed0
    return np.exp(-delta * t) * (e0 * np.cos(omega * t) + (ed0 + delta * e0) / omega * np.sin(omega * t))


# -- references ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SineReference:
    """centre + amplitude sin(omega t + phase) per axis [m]: smooth at every time."""

    centre: tuple[float, float, float] = (0.0, 0.0, 0.10)
    amplitude: tuple[float, float, float] = (0.02, 0.015, 0.01)
    omega: tuple[float, float, float] = (2 * math.pi * 1.0, 2 * math.pi * 1.3, 2 * math.pi * 0.7)
    phase: tuple[float, float, float] = (0.3, 1.2, -0.5)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, w = np.array(self.amplitude), np.array(self.omega)
        arg = w * t + np.array(self.phase)
        return (np.array(self.centre) + a * np.sin(arg), a * w * np.cos(arg), -a * w * w * np.sin(arg))


def helix_reference() -> tuple[Reference, float]:
    """The planned ``delta_helix`` (its quintic knots every 2 ms, on the control periods) and
    a start time [s] inside its turns."""
    from crosshead_planner.scenarios import plan_scenario
    trajectory = plan_scenario("delta_helix", period=PERIOD).trajectory
    return trajectory.sample, trajectory.start_time + 0.5


def drive_reference(model: DeltaRobot, data, reference: Reference, t: float):
    """h_ref = IK(q_ref) (offsets included), h_dot_ref = J q_dot_ref and h_ddot_ref =
    J q_ddot_ref + J_dot q_dot_ref at time t, with the pose reference (q, q_dot, q_ddot)."""
    q, qd, qdd = reference(t)
    if not MECH.kinematics_into(model, data, q, qd):
        MECH.raise_unreachable(model, q)
    return (data.drive_positions.copy(), data.drive_rates.copy(), data.jacobian @ qdd + data.jdot_qdot,
            (q, qd, qdd))


def control_input(model: DeltaRobot, data, reference: Reference, t: float, pose, velocity,
                  readings=None, rates=None, jacobian=None) -> ControlInput:
    """The strategy's input at time t: the state (the model's drive positions, rates and J at
    the pose, unless readings, rates and jacobian are given) and the reference with its
    drive-space terms."""
    h_ref, hd_ref, hdd_ref, (q, qd, qdd) = drive_reference(model, data, reference, t)
    if readings is None:
        if not MECH.kinematics_into(model, data, pose, velocity):
            MECH.raise_unreachable(model, pose)
        readings, rates, jacobian = data.drive_positions.copy(), data.drive_rates.copy(), data.jacobian.copy()

    def preview(steps: int, step: float):
        samples = [reference(t + k * step) for k in range(1, steps + 1)]
        return tuple(np.array([s[i] for s in samples]).reshape(steps, 3) for i in range(3))

    return ControlInput(float(t), PERIOD, np.asarray(pose, dtype=float), np.asarray(velocity, dtype=float),
                        np.asarray(readings, dtype=float), np.asarray(rates, dtype=float), jacobian,
                        q, qd, qdd, preview, h_ref, hd_ref, hdd_ref)


def pd_strategy(model: DeltaRobot, kp: float, kd: float):
    """The suite's pd_computed_torque with these gains; no bumpless offset (it is zero until a
    reset, and bumpless_time 0 drops it at once), so each step is a function of its input."""
    return make_strategy("pd_computed_torque", model, {"kp": kp, "kd": kd, "bumpless_time": 0.0})


def exact_model() -> DeltaRobot:
    """The default plant's true robot without friction: its geometry is not symmetric and its
    encoder offsets are not zero, so nothing agrees by symmetry or by a missing offset."""
    return dataclasses.replace(MECH.load_plant().model, viscous=0.0, coulomb=0.0)


# -- runs ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    """One run: the drive errors e (T, 3) [m] at times (T,) [s] (t = 0 at the start), their
    initial values e0, ed0 (3,), and whether a drive saturated."""

    times: np.ndarray
    errors: np.ndarray
    e0: np.ndarray
    ed0: np.ndarray
    saturated: bool
    kp: float
    kd: float

    def departure(self) -> float:
        """max |e - e_closed| over time and drives [m]."""
        return float(np.max(np.abs(self.errors - closed_form(self.times, self.e0, self.ed0, self.kp, self.kd))))

    def scale(self) -> float:
        return float(np.max(np.abs(self.e0)))

    def relative_departure(self) -> float:
        return self.departure() / self.scale()

    def final_error(self, window: float = 0.1) -> float:
        """max |e| over the last ``window`` seconds [m]."""
        return float(np.max(np.abs(self.errors[self.times >= self.times[-1] - window - 1e-12])))


def _true_error(plant: DeltaPlant, control_model: DeltaRobot, data, reference: Reference, t: float,
                pose, velocity) -> tuple[np.ndarray, np.ndarray]:
    """e = (true encoder value, unquantised) - h_ref of the controller's model, and its rate."""
    h_ref, hd_ref, _, _ = drive_reference(control_model, data, reference, t)
    terms = MECH.dynamics_terms(plant.model, pose, velocity)
    return MECH.inverse_kinematics(plant.model, pose) - h_ref, terms.drive_rates - hd_ref


def run(kp: float, kd: float, *, mode: str, reference: Reference | None = None, start_time: float = 0.0,
        duration: float = 0.8, start_offset=START_OFFSET, start_velocity=START_VELOCITY,
        substeps: int | None = None) -> Run:
    """Run the PD from a pose off the reference start.

    mode: "stage" (exact frictionless model, perfect plant, the law at every RK stage),
    "held" (the same, efforts held over each period) or "plant" (the nominal robot on the
    default plant, estimated from its readings, efforts held).
    """
    reference = SineReference() if reference is None else reference
    if mode == "plant":
        plant = MECH.load_plant()
        model = plant.nominal
    else:
        model = exact_model()
        plant = perfect_plant(model)
    strategy = pd_strategy(model, kp, kd)
    data = MECH.create_data(model)
    q_ref, qd_ref, _ = reference(start_time)
    start = q_ref + np.asarray(start_offset, dtype=float)
    velocity = qd_ref + np.asarray(start_velocity, dtype=float)
    if substeps is None and mode == "stage":
        substeps = STAGE_SUBSTEPS
    sim = MECH.create_plant_simulator(plant, period=PERIOD, substeps=substeps)
    sim.reset(start, velocity, time=start_time)
    saturated = False

    def law(t, h, hd, pose, velocity):
        nonlocal saturated
        result = strategy.step(control_input(model, data, reference, t, pose, velocity))
        saturated |= bool(result.saturated.any())
        return result.torques

    estimator = StateEstimator(model) if mode == "plant" else None
    steps = int(round(duration / PERIOD))
    times = np.empty(steps + 1)
    errors = np.empty((steps + 1, 3))
    e0, ed0 = _true_error(plant, model, data, reference, start_time, sim.pose, sim.velocity)
    times[0], errors[0] = 0.0, e0
    for k in range(steps):
        t = sim.time
        if mode == "stage":
            sim.step_law(law)
        elif estimator is None:
            sim.step(law(t, None, None, sim.pose, sim.velocity))
        else:
            read = sim.read()
            est = estimator.update(t, read.positions, read.velocities)
            inp = control_input(model, data, reference, t, est.pose, est.velocity, read.positions,
                                read.velocities, est.jacobian)
            result = strategy.step(inp)
            saturated |= bool(result.saturated.any())
            sim.step(result.torques)
        times[k + 1] = sim.time - start_time
        errors[k + 1] = _true_error(plant, model, data, reference, sim.time, sim.pose, sim.velocity)[0]
    return Run(times, errors, e0, ed0, saturated, kp, kd)


# -- the table ------------------------------------------------------------------------------------------
def main(duration: float = 0.8, reference_name: str = "sine") -> None:
    if reference_name == "helix":
        reference, start_time = helix_reference()
    else:
        reference, start_time = SineReference(), 0.0
    print(f"paper 002's PD with model compensation (pd_computed_torque) on the Delta 3-PRS, {reference_name} "
          f"reference, {duration:.2f} s per run")
    print(f"start: q_ref(0) + {(START_OFFSET * 1e3).round(1).tolist()} mm, q_dot_ref(0) + "
          f"{START_VELOCITY.tolist()} m/s; per stage with {STAGE_SUBSTEPS} RK4 substeps per 2 ms period")
    print("departure max over t and drives of |e - e_closed|: fraction of max|e(0)|  [um]")
    header = (f"{'gains':12s} {'k_P':>5s} {'k_D':>4s} {'zeta':>5s} {'max|e0|':>8s}  {'per stage':>17s}  "
              f"{'held 2 ms':>17s}  {'nominal on plant':>17s}  {'|e(end)| held, plant':>20s}  {'eq. 14':>8s}")
    print(header)
    print("-" * len(header))
    for name, kp, kd in GAIN_CASES:
        runs = [run(kp, kd, mode=m, reference=reference, start_time=start_time, duration=duration)
                for m in ("stage", "held", "plant")]
        stage, held, plant = runs
        paper = float(np.max(np.abs(stage.errors - paper_eq14(stage.times, stage.e0, stage.ed0, kp, kd))))
        cells = "  ".join(f"{r.relative_departure():8.2e} [{r.departure() * 1e6:7.3g}]" for r in runs)
        ends = f"{held.final_error() * 1e6:6.2f}, {plant.final_error() * 1e6:6.2f} um"
        flag = "  (saturated)" if any(r.saturated for r in runs) else ""
        print(f"{name:12s} {kp:5.0f} {kd:4.0f} {kd / (2 * math.sqrt(kp)):5.2f} {stage.scale() * 1e3:5.2f} mm  "
              f"{cells}  {ends:>20s}  {paper / stage.scale():8.2e}{flag}")
    print("|e(end)|: max |e| over the last 0.1 s; held: the hold's lag on the moving reference; plant: mostly the "
          "Coulomb compensation held over the period (its tanh is steep near rest)")
    print("eq. 14: the departure of the paper's A exp(-k_D t / 2) sin(sqrt(k_P) t + alpha), fitted to the same "
          "e(0), e'(0), from the per-stage run")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=0.8, help="length of each run [s]")
    parser.add_argument("--reference", choices=("sine", "helix"), default="sine",
                        help="a sinusoid about home or the planned delta_helix")
    args = parser.parse_args()
    main(args.duration, args.reference)
