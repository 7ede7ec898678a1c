"""Generalized predictive control of the redundant drive (paper 000; paper 001 eqs. 11-16).

Each step:

1. Linearise the platform dynamics about the estimated state (keeping the affine drift),
   discretise at the prediction step h = ``prediction_multiple`` * Ts and build the
   prediction y_hat = G u + f over N steps (``gpc_model``).
2. Minimise |W (G u + f - w)|^2 + lambda |u - u_ff|^2 + rho |D u - e|^2 over the stacked
   torques u = (u_0 .. u_(N-1)), with w the previewed reference at t + h .. t + N h, u_ff the
   nominal inverse-dynamics torques (zero unless ``feedforward``) and D u - e the torque
   increments (u_0 - u_prev, u_1 - u_0, ...). By QR of the stacked problem, or for lambda
   below the rank cut-off by the minimum-norm complete orthogonal decomposition
   (``gpc_qp``).
3. If ``constrained`` and that optimum leaves the torque box (or the increment or
   anti-backlash limits), solve the QP with OSQP in the variables z = R u (identity
   Hessian). On solver failure the saturated unconstrained solution is used and counted.
4. Apply u_0 (receding horizon).

Penalty units. ``paper_units``: lambda is taken as is, in the paper's units
(criterion in m^2 and rad^2, torques in N m; the paper's setting is 1e-10 at Ts = 10 ms,
N = 10). Its useful size scales with the fourth power of h, because G does. Otherwise
(the default) lambda = penalty * sigma_max(W G)^2, with sigma_max estimated each step by a warm-started
power iteration, so one number carries across Ts, N and output weights. The increment
weight rho follows the same units.

Diagnostics: the attribute ``diagnostics`` (a dict of counters and last values, see
``GpcStrategy.diagnostics``) for the node's /diagnostics and for tests.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from crosshead_model.dynamics import inverse_dynamics_batch
from crosshead_model.geometry import RobotModel

from .errors import SettingsError
from .gpc_model import FRICTION_MODES, PredictionModel, assemble, fill_stacked
from .gpc_qp import BoxActiveSet, TriangularQP, solve_min_norm, solve_qr, triangular_factor
from .strategy import ControlInput, GainSpec

QP_SOLVERS = ("osqp", "active_set")



@dataclass(frozen=True)
class GpcSettings:
    """Settings of the GPC strategy (keys of the settings mapping; all optional).

    Attributes:
        horizon: prediction horizon N (1..60) [steps].
        prediction_multiple: prediction step h as a multiple of the control period (1..20).
        penalty: input penalty lambda (>= 0), relative to sigma_max(W G)^2 unless
            ``paper_units``.
        paper_units: take ``penalty`` and ``increment_penalty`` in the paper's absolute units
            (criterion in m^2 and rad^2 against (N m)^2).
        increment_penalty: weight rho (>= 0) of the torque increments, same units.
        output_weights: W (3,) on the errors of x, y, psi (> 0).
        constrained: enforce the limits by QP (else the unconstrained optimum is clipped).
        feedforward: penalise u - u_ff (nominal inverse dynamics along the preview) instead
            of u, so the penalty no longer fights the torque the motion needs.
        increment_limit: |u_k - u_(k-1)| bound per prediction step [N m] (None or 0: off).
        friction: how friction enters the prediction: "frozen", "linearised" or "none".
        rank_tolerance: relative singular-value cut-off of the minimum-norm solve; a penalty
            with sqrt(lambda) below it times sigma_max counts as zero.
        qp_penalty_floor: relative lambda used in the QP when the penalty is below it (the
            QP needs R nonsingular; the Tikhonov solution tends to the minimum-norm one).
        qp_eps_abs, qp_eps_rel: OSQP tolerances (in the normalised z of ``gpc_qp``).
        qp_max_iter: OSQP iteration cap (reaching it is a failure: fallback, counted).
        qp_polish: OSQP polishing.
        qp_verbose: let OSQP print (off: nothing it prints reaches stdout).
        qp_solver: "osqp" (the default) or "active_set": an exact primal active-set solve of
            the torque box (``gpc_qp.BoxActiveSet``); with increment limits OSQP is used
            whatever this says.
        always_solve_qp: run OSQP even when the unconstrained optimum is feasible (for tests
            and benchmarks; the answer agrees within the stated tolerance).
        period: the controller's Ts [s] (informational; the step uses ``ControlInput.period``).
        torque_limit: |u| bound [N m], scalar or (4,); None = the model's drive limit.
        redundancy: the controller's redundancy resolution; "antibacklash" turns on the sign
            constraints below, every other value leaves the GPC's own (minimum-norm) choice.
        antibacklash_sign: (4,) of +1/-1: the sign each drive's torque keeps (paper 001
            eqs. 8-10) when ``redundancy`` is "antibacklash".
        antibacklash_min: smallest |u_i| in the sign's direction [N m] (>= 0).
        bumpless_time: after ``reset`` the first command equals the last one and the
            difference to the optimum decays with this time constant [s] (0: none).
    """

    horizon: int = 10
    prediction_multiple: int = 5
    penalty: float = 1e-5
    paper_units: bool = False
    increment_penalty: float = 0.0
    output_weights: tuple = (1.0, 1.0, 1.0)
    constrained: bool = True
    feedforward: bool = True
    increment_limit: Any = None
    friction: str = "frozen"
    rank_tolerance: float = 1e-10
    qp_penalty_floor: float = 1e-12
    qp_eps_abs: float = 1e-8
    qp_eps_rel: float = 1e-8
    qp_max_iter: int = 4000
    qp_polish: bool = True
    qp_verbose: bool = False
    qp_solver: str = "osqp"
    always_solve_qp: bool = False
    period: float = 0.002
    torque_limit: Any = None
    redundancy: str = "min_norm"
    antibacklash_sign: Any = (1.0, -1.0, 1.0, -1.0)
    antibacklash_min: float = 0.0
    bumpless_time: float = 0.0

    _INTS = ("horizon", "prediction_multiple", "qp_max_iter")
    _BOOLS = ("paper_units", "constrained", "feedforward", "qp_polish", "qp_verbose", "always_solve_qp")

    @classmethod
    def from_mapping(cls, settings: Mapping[str, Any] | None) -> "GpcSettings":
        """Validated settings from a mapping; unknown keys and bad values raise SettingsError.

        ROS parameters are doubles: integral floats are accepted for the integer fields and
        0/1 for the flags.
        """
        data = dict(settings or {})
        if "qp_active_set" in data:     # the numeric alias of qp_solver (ROS parameters are numbers)
            flag = data.pop("qp_active_set")
            if isinstance(flag, (bool, np.bool_, int, float, np.number)) and flag in (0, 1):
                data.setdefault("qp_solver", "active_set" if flag else "osqp")
            else:
                raise SettingsError(f"qp_active_set must be 0 or 1, got {flag!r}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise SettingsError(f"unknown gpc setting(s) {unknown}; valid: {', '.join(names)}")
        for key in cls._INTS:
            v = data.get(key)
            if isinstance(v, (float, np.floating)) and np.isfinite(v) and float(v).is_integer():
                data[key] = int(v)
        for key in cls._BOOLS:
            v = data.get(key)
            if not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, float, np.number)) and v in (0, 1):
                data[key] = bool(v)
        if isinstance(data.get("output_weights"), list):
            data["output_weights"] = tuple(data["output_weights"])
        obj = cls(**data)
        obj.validate()
        return obj

    def validate(self) -> None:
        def integer(name, lo, hi):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise SettingsError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")

        def nonneg(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not np.isfinite(v) or v < 0:
                raise SettingsError(f"{name} must be a finite number >= 0, got {v!r}")

        integer("horizon", 1, 60)
        integer("prediction_multiple", 1, 20)
        integer("qp_max_iter", 10, 100000)
        for name in ("penalty", "increment_penalty", "antibacklash_min", "rank_tolerance",
                     "qp_penalty_floor", "qp_eps_abs", "qp_eps_rel", "period", "bumpless_time"):
            nonneg(name)
        if self.qp_solver not in QP_SOLVERS:
            raise SettingsError(f"qp_solver must be one of {QP_SOLVERS}, got {self.qp_solver!r}")
        if self.friction not in FRICTION_MODES:
            raise SettingsError(f"friction must be one of {FRICTION_MODES}, got {self.friction!r}")
        for name in self._BOOLS:
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise SettingsError(f"{name} must be true or false (or 0/1), got {getattr(self, name)!r}")
        if not isinstance(self.redundancy, str):
            raise SettingsError(f"redundancy must be a name, got {self.redundancy!r}")
        w = np.asarray(self.output_weights, dtype=float) if _is_numeric(self.output_weights) else None
        if w is None or w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise SettingsError(f"output_weights must be 3 positive numbers, got {self.output_weights!r}")
        if self.torque_limit is not None:
            t = np.asarray(self.torque_limit, dtype=float) if _is_numeric(self.torque_limit) else None
            if t is None or t.shape not in ((), (4,)) or not np.all(np.isfinite(t)) or np.any(t <= 0):
                raise SettingsError(f"torque_limit must be a positive number or 4 of them [N m], "
                                    f"got {self.torque_limit!r}")
        if self.increment_limit is not None:
            d = np.asarray(self.increment_limit, dtype=float) if _is_numeric(self.increment_limit) else None
            if d is None or d.shape not in ((), (4,)) or not np.all(np.isfinite(d)) or np.any(d < 0):
                raise SettingsError(f"increment_limit must be a number >= 0 or 4 of them [N m per step], "
                                    f"got {self.increment_limit!r}")
        s = np.asarray(self.antibacklash_sign, dtype=float) if _is_numeric(self.antibacklash_sign) else None
        if s is None or s.shape != (4,) or not np.all(np.isin(s, (-1.0, 1.0))):
            raise SettingsError(f"antibacklash_sign must be 4 entries of +1 or -1, got {self.antibacklash_sign!r}")


#: The ``gains.gpc.*`` parameters the controller node declares (numbers only; the flags are
#: 0/1). The remaining settings keep their defaults unless a settings mapping sets them.
GAINS = {
    "horizon": GainSpec(10.0, "prediction horizon N [steps]", 1.0, 60.0),
    "prediction_multiple": GainSpec(5.0, "prediction step as a multiple of Ts", 1.0, 20.0),
    "penalty": GainSpec(1e-5, "input penalty lambda, relative to sigma_max(G)^2 (or paper units)", 0.0),
    "paper_units": GainSpec(0.0, "1: penalties in the paper's absolute units (m^2 per (N m)^2)", 0.0, 1.0),
    "increment_penalty": GainSpec(0.0, "weight of torque increments, same units as penalty", 0.0),
    "output_weights": GainSpec((1.0, 1.0, 1.0), "weights of the x, y, psi errors", 1e-9),
    "constrained": GainSpec(1.0, "1: torque limits by QP (OSQP); 0: clip the optimum", 0.0, 1.0),
    "feedforward": GainSpec(1.0, "1: penalise the deviation from nominal inverse dynamics", 0.0, 1.0),
    "increment_limit": GainSpec(0.0, "torque increment limit per prediction step [N m] (0: off)", 0.0),
    "qp_max_iter": GainSpec(4000.0, "OSQP iteration cap", 10.0, 100000.0),
    "qp_active_set": GainSpec(0.0, "1: exact active-set solve of the torque box instead of OSQP "
                                   "(not with increment limits)", 0.0, 1.0),
}


def _is_numeric(value) -> bool:
    try:
        np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return True


class _Workspace:
    """Arrays for one (period, horizon), allocated once; the hot path writes into them."""

    def __init__(self, strategy: "GpcStrategy", period: float):
        s = strategy.settings
        n_steps = s.horizon
        n = 4 * n_steps
        self.period = period
        self.step = period * s.prediction_multiple
        self.model = PredictionModel(strategy._packed, n_steps, self.step, s.friction)
        rows = 3 * n_steps + n + (n if s.increment_penalty > 0 else 0)
        self.stacked = np.zeros((rows, n + 1), order="F")
        self.wg = np.zeros((3 * n_steps, n))
        self.target = np.zeros(3 * n_steps)
        self.power_vec = np.ones(n) / np.sqrt(n)
        self.power_iters = 30          # first call; then 3 from the previous vector
        self.u_ff = np.zeros(n)
        self.lo: np.ndarray | None = None    # constant parts of the QP bounds
        self.hi: np.ndarray | None = None
        self.qp = None
        self.qp_previous_step = False
        if s.constrained and s.qp_solver == "active_set" and strategy.increment_limit is None:
            self.qp = BoxActiveSet(n, max_iter=max(50, min(s.qp_max_iter, 20 * n)))
        elif s.constrained:
            self.qp = TriangularQP(n, increments=strategy.increment_limit is not None,
                                   eps_abs=s.qp_eps_abs, eps_rel=s.qp_eps_rel,
                                   max_iter=s.qp_max_iter, polish=s.qp_polish, verbose=s.qp_verbose)


class GpcStrategy:
    """State-space GPC of the four drives; see the module docstring.

    Args:
        model: the controller's robot model (nominal or calibrated).
        settings: mapping of ``GpcSettings`` fields.

    Raises:
        SettingsError: a setting is invalid.
    """

    name = "gpc"
    GAINS = GAINS
    COMMON_SETTINGS = ("period", "torque_limit", "redundancy", "antibacklash_sign", "antibacklash_min",
                       "bumpless_time")

    def __init__(self, model: RobotModel, settings: Mapping[str, Any] | None = None):
        self.settings = GpcSettings.from_mapping(settings)
        self.model = model
        self._packed = model.packed
        s = self.settings
        limit = model.drives.torque_limit if s.torque_limit is None else s.torque_limit
        self.torque_limit = np.broadcast_to(np.asarray(limit, dtype=float), (4,)).copy()
        self.increment_limit = None
        if s.increment_limit is not None and np.any(np.asarray(s.increment_limit, dtype=float) > 0):
            self.increment_limit = np.broadcast_to(np.asarray(s.increment_limit, dtype=float), (4,)).copy()
        self.signs = np.asarray(s.antibacklash_sign, dtype=float) if s.redundancy == "antibacklash" else None
        if self.signs is not None and np.any(s.antibacklash_min >= self.torque_limit):
            raise SettingsError(f"antibacklash_min {s.antibacklash_min} must be below the torque limit "
                                f"{self.torque_limit.tolist()} [N m]")
        self.weights = np.asarray(s.output_weights, dtype=float)
        self._ws: _Workspace | None = None
        self._last_command = np.zeros(4)
        self._plan: np.ndarray | None = None     # last optimal sequence (4N,)
        self._offset = np.zeros(4)                # bumpless-transfer offset, decaying
        self._take_offset = False
        self.diagnostics: dict[str, Any] = {}
        self._reset_counters()

    # -- protocol ---------------------------------------------------------------------------
    def reset(self, inp: ControlInput, last_command: np.ndarray) -> None:
        """Forget the plan and warm starts; continue from ``last_command`` (bumpless)."""
        self._last_command = np.clip(np.asarray(last_command, dtype=float).reshape(4),
                                     -self.torque_limit, self.torque_limit)
        self._plan = None
        self._offset[:] = 0.0
        self._take_offset = self.settings.bumpless_time > 0
        if self._ws is not None:
            self._ws.qp_previous_step = False
            if self._ws.qp is not None:
                self._ws.qp.clear()

    def step(self, inp: ControlInput) -> np.ndarray:
        """Torques (4,) [N m] for this step, within the limits."""
        d = self.diagnostics
        d["steps"] += 1
        pose = np.asarray(inp.pose, dtype=float)
        vel = np.asarray(inp.velocity, dtype=float)
        if pose.shape != (3,) or vel.shape != (3,) or not (np.all(np.isfinite(pose)) and np.all(np.isfinite(vel))):
            d["bad_input"] += 1
            return self._last_command.copy()
        ws = self._workspace(float(inp.period))
        s = self.settings
        n_steps = s.horizon
        n = 4 * n_steps
        h = ws.step
        # reference w at t + h .. t + N h; feedforward torques at the interval midpoints
        try:
            if s.feedforward:
                poses, vels, accs = (np.asarray(a, dtype=float) for a in inp.preview(2 * n_steps, 0.5 * h))
                w = poses[1::2]
                u_ff = inverse_dynamics_batch(self.model, poses[0::2], vels[0::2], accs[0::2],
                                              packed=self._packed).reshape(-1)
                if u_ff.shape != (n,) or not np.all(np.isfinite(u_ff)):
                    d["feedforward_invalid"] += 1
                    u_ff = ws.u_ff
            else:
                w = np.asarray(inp.preview(n_steps, h)[0], dtype=float)
                u_ff = ws.u_ff
        except (ValueError, IndexError, TypeError):
            d["bad_input"] += 1
            return self._last_command.copy()
        if w.shape != (n_steps, 3) or not np.all(np.isfinite(w)):
            d["bad_input"] += 1
            return self._last_command.copy()
        m = ws.model
        bad, sigma, lam, rho = assemble(
            self._packed, pose, vel, self._last_command, m.mode_code, h, m.dest, m.src, self.weights,
            np.ascontiguousarray(w, dtype=float), u_ff, s.feedforward, self._last_command,
            s.penalty, s.increment_penalty, not s.paper_units, ws.power_vec, ws.power_iters,
            m.a_c, m.b_c, m.drift, m.phi, m.b_d, m.d_d, m.markov, m.free, m.G, ws.wg, ws.target, ws.stacked)
        ws.power_iters = 3
        if bad != 0:
            d["model_invalid"] += 1
            return self._last_command.copy()
        wg, target = ws.wg, ws.target
        d["lambda"] = lam
        d["sigma_max"] = sigma
        # unconstrained optimum
        u_prev = self._last_command
        full_rank = lam > (s.rank_tolerance * sigma) ** 2 or rho > 0
        if full_rank:
            plan, qr, info = solve_qr(ws.stacked, n)
            d["solver"] = "qr"
        else:
            plan, rank = solve_min_norm(wg, target, s.rank_tolerance)
            qr = None
            info = 0
            d["solver"] = "min_norm"
            d["rank"] = rank
        if info != 0 or not np.all(np.isfinite(plan)):
            d["unconstrained_failures"] += 1
            plan = np.tile(np.clip(u_prev, -self.torque_limit, self.torque_limit), n_steps)
        lo, hi = self._bounds(n_steps, u_prev)
        if s.constrained and (s.always_solve_qp or not self._feasible(plan, lo, hi)):
            plan = self._constrained(ws, wg, target, lam, rho, u_ff, u_prev, plan, qr, lo, hi, sigma)
            ws.qp_previous_step = True
        else:
            d["qp_skipped"] += 1
            ws.qp_previous_step = False
        self._plan = plan
        d["saturated_steps"] += int(np.any(np.abs(plan[:4]) > self.torque_limit + 1e-9))
        u0 = plan[:4]
        if self._take_offset:
            # bumpless transfer: start from the last command, approach the optimum
            self._offset = u_prev - u0
            self._take_offset = False
        elif self._offset.any():
            self._offset *= np.exp(-inp.period / self.settings.bumpless_time)
        u0 = np.clip(u0 + self._offset, lo[:4], hi[:4])
        self._last_command = u0
        return u0.copy()

    # -- internals ---------------------------------------------------------------------------
    def _reset_counters(self) -> None:
        self.diagnostics = {
            "steps": 0, "qp_solves": 0, "qp_skipped": 0, "qp_failures": 0, "qp_iterations": 0,
            "qp_last_iterations": 0, "qp_last_status": "", "qp_setups": 0, "fallbacks": 0,
            "unconstrained_failures": 0, "model_invalid": 0, "bad_input": 0,
            "feedforward_invalid": 0, "saturated_steps": 0, "lambda": 0.0, "sigma_max": 0.0,
            "solver": "", "rank": 0, "active_constraints": 0,
        }

    def _workspace(self, period: float) -> _Workspace:
        ws = self._ws
        if ws is not None and ws.period == period:
            return ws
        if not np.isfinite(period) or period <= 0:
            raise ValueError(f"period must be positive [s], got {period}")
        self._ws = _Workspace(self, period)
        return self._ws

    def _bounds(self, n_steps: int, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the QP's constraint rows: torques (with signs), then increments."""
        ws = self._ws
        if ws.lo is None:
            lo = np.tile(-self.torque_limit, n_steps)
            hi = np.tile(self.torque_limit, n_steps)
            if self.signs is not None:
                m = self.settings.antibacklash_min
                pos = np.tile(self.signs > 0, n_steps)
                lo = np.where(pos, m, lo)
                hi = np.where(pos, hi, -m)
            if self.increment_limit is not None:
                lo = np.concatenate([lo, np.tile(-self.increment_limit, n_steps)])
                hi = np.concatenate([hi, np.tile(self.increment_limit, n_steps)])
            ws.lo, ws.hi = lo, hi
        if self.increment_limit is None:
            return ws.lo, ws.hi
        # the first increment is taken from the previous command brought inside the box, so
        # that holding it is always feasible
        n = 4 * n_steps
        lo, hi = ws.lo.copy(), ws.hi.copy()
        start = np.clip(u_prev, lo[:4], hi[:4])
        lo[n:n + 4] += start
        hi[n:n + 4] += start
        return lo, hi

    def _feasible(self, plan: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
        n = plan.size
        if not ((plan >= lo[:n]) & (plan <= hi[:n])).all():
            return False
        if self.increment_limit is not None:
            inc = np.concatenate([plan[:4], plan[4:] - plan[:-4]])
            if np.any(inc < lo[n:]) or np.any(inc > hi[n:]):
                return False
        return True

    def _constrained(self, ws, wg, target, lam, rho, u_ff, u_prev, plan, qr, lo, hi, sigma):
        d = self.diagnostics
        s = self.settings
        n = plan.size
        floor = s.qp_penalty_floor * sigma * sigma
        if qr is None or lam < floor:
            fill_stacked(wg, target, max(lam, floor), rho, u_ff, s.feedforward, u_prev, ws.stacked)
            _u, qr, info = solve_qr(ws.stacked, n)
            if info != 0:
                return self._fallback(plan, lo, hi, "qr failed")
        r, c = triangular_factor(qr, n)
        guess = None
        if self._plan is not None:
            # the previous plan shifted by one step; its dual likewise if it came from the
            # QP, else zero (an interior optimum has no active constraint)
            guess = np.concatenate([self._plan[4:], self._plan[-4:]])
            if ws.qp_previous_step:
                ws.qp.shift()
            else:
                ws.qp.clear()
        if isinstance(ws.qp, BoxActiveSet) and not ws.qp_previous_step:
            # a fresh active set: guess the bounds the unconstrained optimum crosses
            guess = np.clip(plan, lo[:n], hi[:n])
            ws.qp.state[:] = np.where(plan < lo[:n], -1, np.where(plan > hi[:n], 1, 0))
        try:
            res = ws.qp.solve(r, c, lo, hi, guess)
        except (ValueError, RuntimeError) as exc:   # OSQP refusing the data (e.g. l > u)
            d["qp_solves"] += 1
            d["qp_failures"] += 1
            return self._fallback(plan, lo, hi, f"osqp: {exc}")
        d["qp_solves"] += 1
        d["qp_iterations"] += res.iterations
        d["qp_last_iterations"] = res.iterations
        d["qp_last_status"] = res.status
        d["qp_setups"] = getattr(ws.qp, "setups", 0)
        if not res.ok or not np.all(np.isfinite(res.u)):
            d["qp_failures"] += 1
            return self._fallback(plan, lo, hi, res.status)
        tol = 1e-6 * max(1.0, float(np.max(np.abs(hi))))
        d["active_constraints"] = int(np.sum(np.abs(res.u - lo[:n]) < tol) + np.sum(np.abs(res.u - hi[:n]) < tol))
        return res.u

    def _fallback(self, plan: np.ndarray, lo: np.ndarray, hi: np.ndarray, why: str) -> np.ndarray:
        """The unconstrained plan clipped into the torque (and sign) box, counted."""
        self.diagnostics["fallbacks"] += 1
        self.diagnostics["fallback_reason"] = why
        n = plan.size
        return np.clip(plan, lo[:n], hi[:n])
