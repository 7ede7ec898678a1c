"""Generalized predictive control of a parallel robot (paper 000; paper 001 eqs. 11-16).

Sizes come from the robot's mechanism: n drives, m task coordinates (the Crosshead: 4 and 3,
one redundant drive; the Delta 3-PRS: 3 and 3, none). The Crosshead's prediction model is
compiled on its packed model; any other mechanism's is linearised through the mechanism
interface (``gpc_model.MechanismPredictionModel``), then predicted and stacked by the same
compiled kernels.

Each step:

1. Linearise the platform dynamics about the estimated state (keeping the affine drift),
   discretise at the prediction step h = ``prediction_multiple`` * Ts and build the
   prediction y_hat = G u + f over N steps (``gpc_model``).
2. Minimise |W (G u + f - w)|^2 + lambda |u - u_ff|^2 + rho |D u - e|^2 over the stacked
   efforts u = (u_0 .. u_(N-1)) (nN,), with w the previewed reference at t + h .. t + N h,
   u_ff the nominal inverse-dynamics efforts at the intervals' midpoints, the first at the
   middle of the control period u_0 is applied over (zero unless ``feedforward``), D u - e the
   increments (u_0 - u_prev, u_1 - u_0, ...). By QR of the stacked problem, or for lambda
   below the rank cut-off by the minimum-norm complete orthogonal decomposition
   (``gpc_qp``).
3. If ``constrained`` and that optimum leaves the torque box (or the increment or
   anti-backlash limits), solve the QP with OSQP in the variables z = R u (identity
   Hessian), or the torque box by the exact active set (``qp_active_set``). On solver
   failure the saturated unconstrained solution is used and counted.
4. Apply u_0 (receding horizon).

Without redundancy (n = m) G is square: the minimum-norm choice and the anti-backlash signs
have no null space to act in, so ``redundancy`` has no effect (the drives cannot preload each
other) and every result names the resolution ``identity``, as the other strategies do.

A failed drive (``set_failed_drives``, from the controller's fault monitor) has its columns
of the stacked problem fixed at zero: the criterion, its QR and the QP are solved over the
other drives' efforts only (the Crosshead's three remaining drives leave no null space, so
the anti-backlash signs are dropped and the resolution is ``identity``), and the failed
drive is commanded zero.

Penalty units. ``paper_units``: lambda is taken as is, in the paper's units (criterion in
the squared task units, m^2 and rad^2, efforts in N m or N; the paper's setting for the
Crosshead is 1e-10 at Ts = 10 ms, N = 10). Its useful size scales with the fourth power of
h, because G does. Otherwise (the default) lambda = penalty * sigma_max(W G)^2, with
sigma_max estimated each step by a warm-started power iteration, so one number carries
across Ts, N, output weights and mechanisms. The increment weight rho follows the same units.

Result: each ``step`` returns a ``StrategyResult`` with the first move, its counts (QP
solves, iterations, failures, fallbacks to the clipped unconstrained plan, skipped QPs, bad
input) and figures (lambda, sigma_max, solver, rank, QP status, active constraints); see
``COUNTS`` and ``GpcStrategy.step``.
"""
from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from crosshead_model.dynamics import inverse_dynamics_batch
from crosshead_model.geometry import RobotModel
from crosshead_model.mechanism import mechanism_of

from .errors import SettingsError
from .gpc_model import FRICTION_MODES, MechanismPredictionModel, PredictionModel, fill_stacked
from .gpc_qp import BoxActiveSet, TriangularQP, solve_min_norm, solve_qr, triangular_factor
from .strategy import ControlInput, GainSpec, StrategyResult, StrategySettings

#: The GPC's settings: the ``gains.gpc.*`` parameters of the controller node (numbers only:
#: integers and 0/1 flags as doubles) and, with ``parameter=False``, settings reachable
#: through a settings mapping only. The controller's common settings come on top: period,
#: torque_limit, redundancy ("antibacklash" turns on the sign constraints with
#: antibacklash_sign and antibacklash_min; every other value leaves the GPC's own
#: minimum-norm choice; without redundant drives it has no effect) and bumpless_time (after
#: ``reset`` the first command equals the last one and the difference to the optimum decays
#: with this time constant; 0: none).
GAINS = {
    "horizon": GainSpec(10.0, "prediction horizon N [steps]", 1.0, 60.0, kind="integer"),
    "prediction_multiple": GainSpec(5.0, "prediction step as a multiple of Ts", 1.0, 20.0, kind="integer"),
    "penalty": GainSpec(1e-5, "input penalty lambda, relative to sigma_max(G)^2 (or paper units)", 0.0),
    "paper_units": GainSpec(0.0, "1: penalties in the paper's absolute units (m^2 per (N m)^2)", 0.0, 1.0,
                            kind="flag"),
    "increment_penalty": GainSpec(0.0, "weight of torque increments, same units as penalty", 0.0),
    "output_weights": GainSpec((1.0, 1.0, 1.0), "weights of the task errors (x, y, psi; the Delta: x, y, z)",
                               1e-9),
    "constrained": GainSpec(1.0, "1: torque limits by QP (OSQP); 0: clip the optimum", 0.0, 1.0, kind="flag"),
    "feedforward": GainSpec(1.0, "1: penalise the deviation from nominal inverse dynamics", 0.0, 1.0,
                            kind="flag"),
    "increment_limit": GainSpec(0.0, "effort increment limit per prediction step [N m or N] (0: off)", 0.0),
    "qp_max_iter": GainSpec(4000.0, "OSQP iteration cap", 10.0, 100000.0, kind="integer"),
    "qp_active_set": GainSpec(0.0, "1: exact active-set solve of the torque box instead of OSQP "
                                   "(not with increment limits)", 0.0, 1.0, kind="flag"),
    "friction": GainSpec("frozen", "how friction enters the prediction: frozen (held at the current "
                         "rates), linearised, none", kind="choice", choices=FRICTION_MODES, parameter=False),
    "rank_tolerance": GainSpec(1e-10, "relative singular-value cut-off of the minimum-norm solve; a "
                               "penalty with sqrt(lambda) below it times sigma_max counts as zero", 0.0,
                               parameter=False),
    "qp_penalty_floor": GainSpec(1e-12, "relative lambda the QP uses when the penalty is below it (the QP "
                                 "needs R nonsingular)", 0.0, parameter=False),
    "qp_eps_abs": GainSpec(1e-8, "OSQP absolute tolerance (in the normalised z of gpc_qp)", 0.0, parameter=False),
    "qp_eps_rel": GainSpec(1e-8, "OSQP relative tolerance", 0.0, parameter=False),
    "qp_polish": GainSpec(True, "OSQP polishing", kind="flag", parameter=False),
    "qp_verbose": GainSpec(False, "let OSQP print (off: nothing it prints reaches stdout)", kind="flag",
                           parameter=False),
    "always_solve_qp": GainSpec(False, "run the QP even when the unconstrained optimum is feasible (for "
                                "tests and benchmarks)", kind="flag", parameter=False),
}

#: The counts of every step's result (events of that step, summed by the controller):
#: QP solves and their iterations, QP failures (solver status or refused data), fallbacks to
#: the clipped unconstrained plan, steps whose unconstrained optimum was feasible (no QP),
#: failed unconstrained solves, invalid models (state outside the workspace: last command
#: held), bad input (non-finite state, malformed or non-finite preview: last command held),
#: invalid feedforward torques (zero feedforward instead), first moves clipped to the limits.
COUNTS = ("qp_solves", "qp_iterations", "qp_failures", "fallbacks", "qp_skipped", "unconstrained_failures",
          "model_invalid", "bad_input", "feedforward_invalid", "clipped_steps")


class _Workspace:
    """Arrays for one (period, horizon), allocated once; the hot path writes into them."""

    def __init__(self, strategy: GpcStrategy, period: float):
        s = strategy.settings
        n_steps = s.horizon
        drives, outputs = strategy.num_drives, strategy.num_task
        n = drives * n_steps
        self.period = period
        self.step = period * s.prediction_multiple
        self.model: PredictionModel | MechanismPredictionModel
        if strategy.compiled:
            self.model = PredictionModel(strategy._packed, n_steps, self.step, s.friction)
        else:
            self.model = MechanismPredictionModel(strategy.mechanism, strategy.model, n_steps, self.step,
                                                  s.friction)
        rows = outputs * n_steps + n + (n if s.increment_penalty > 0 else 0)
        self.stacked = np.zeros((rows, n + 1), order="F")
        self.wg = np.zeros((outputs * n_steps, n))
        self.target = np.zeros(outputs * n_steps)
        self.power_vec = np.ones(n) / np.sqrt(n)
        self.power_iters = 30          # first call; then 3 from the previous vector
        self.u_ff = np.zeros(n)
        self.lo: np.ndarray | None = None    # constant parts of the QP bounds
        self.hi: np.ndarray | None = None
        self.qp_previous_step = False
        self.qp = _qp_solver(strategy, n, drives)
        self.reduced: _Reduced | None = None


def _qp_solver(strategy: GpcStrategy, n: int, block: int):
    """The constrained solver for n efforts in steps of ``block`` drives (None: unconstrained)."""
    s = strategy.settings
    if s.constrained and s.qp_active_set and strategy.increment_limit is None:
        return BoxActiveSet(n, max_iter=max(50, min(s.qp_max_iter, 20 * n)), block=block)
    if s.constrained:
        return TriangularQP(n, increments=strategy.increment_limit is not None, eps_abs=s.qp_eps_abs,
                            eps_rel=s.qp_eps_rel, max_iter=s.qp_max_iter, polish=s.qp_polish,
                            verbose=s.qp_verbose, block=block)
    return None


class _Reduced:
    """The stacked problem without the failed drives' efforts (their columns fixed at zero).

    Attributes:
        failed: (n,) bool. keep: the free efforts' indices in the stacked u (N * free,).
        cols: ``keep`` and the right-hand side's column of the stacked matrix.
        rows: the constraint rows of the free efforts (torques, then increments).
        lo, hi: the constant bounds of every row, the failed drives' torques at zero and
            no anti-backlash signs (no null space is left for them).
        qp: the constrained solver of the free efforts.
    """

    def __init__(self, strategy: GpcStrategy, failed: np.ndarray, n_steps: int):
        nd = strategy.num_drives
        n = nd * n_steps
        self.failed = failed.copy()
        self.keep = np.flatnonzero(np.tile(~failed, n_steps))
        self.size = self.keep.size
        self.cols = np.append(self.keep, n)
        self.rows = self.keep if strategy.increment_limit is None else np.concatenate([self.keep, n + self.keep])
        self.lo, self.hi = strategy._constant_bounds(n_steps, None)
        zero = np.tile(failed, n_steps)
        self.lo[:n][zero] = 0.0
        self.hi[:n][zero] = 0.0
        self.qp = _qp_solver(strategy, self.size, int((~failed).sum()))
        self._n = n

    def stacked(self, full: np.ndarray) -> np.ndarray:
        """The free efforts' columns of the stacked [S | b] (a Fortran-ordered copy)."""
        return np.asfortranarray(full[:, self.cols])

    def expand(self, free: np.ndarray) -> np.ndarray:
        """The full plan (n N,) of the free efforts, zero for the failed drives."""
        plan = np.zeros(self._n)
        plan[self.keep] = free
        return plan


class GpcStrategy:
    """State-space GPC of the robot's drives; see the module docstring.

    Args:
        model: the controller's robot model (nominal or calibrated), of any mechanism.
        settings: validated settings (``crosshead_controller.settings``; ``GAINS`` here),
            trusted as they are.
        compiled: predict with the Crosshead's compiled kernels (None: whenever the model is
            a Crosshead ``RobotModel``); False runs the mechanism-interface prediction on the
            Crosshead too (for checking one against the other).

    Attributes:
        settings: the gains by name (``settings.horizon``, ...) with ``bumpless_time`` and
            ``antibacklash_min`` of the common settings.
        plan: the last optimal effort sequence (N, n) [N m or N] (None before the first step).
        resolution: ``min_norm`` or ``antibacklash`` (redundant drives), ``identity`` (none).

    Raises:
        SettingsError: ``output_weights`` of differing entries whose count is not the
            mechanism's task size (equal weights are spread over every task coordinate).
    """

    name = "gpc"
    GAINS = GAINS

    def __init__(self, model, settings: StrategySettings, *, compiled: bool | None = None):
        self.settings = SimpleNamespace(**settings.gains, bumpless_time=settings.bumpless_time,
                                        antibacklash_min=settings.antibacklash_min)
        self.model = model
        self.mechanism = mech = mechanism_of(model)
        self.num_drives = nd = mech.num_drives
        self.num_task = mech.num_task
        self.compiled = isinstance(model, RobotModel) if compiled is None else bool(compiled)
        if self.compiled and not isinstance(model, RobotModel):
            raise ValueError(f"the compiled GPC kernels are the Crosshead's; a {mech.name} model needs compiled=False")
        self._packed = model.packed if self.compiled else None
        s = self.settings
        self.torque_limit = np.array(settings.torque_limit, dtype=float)
        self.increment_limit = np.full(nd, s.increment_limit) if s.increment_limit > 0 else None
        # without a null space the signs would only forbid efforts the motion needs
        redundant = mech.redundancy > 0
        self.signs = (np.array(settings.antibacklash_sign, dtype=float)
                      if redundant and settings.redundancy == "antibacklash" else None)
        self.resolution = ("identity" if not redundant else "min_norm" if self.signs is None else "antibacklash")
        self.weights = self._task_weights(s.output_weights)
        self._ws: _Workspace | None = None
        self._last_command = np.zeros(nd)
        self._plan: np.ndarray | None = None     # last optimal sequence (nN,)
        self._offset = np.zeros(nd)               # bumpless-transfer offset, decaying
        self._take_offset = False
        #: (n,) bool of drives commanded zero, None while every drive works
        self.failed_drives: np.ndarray | None = None
        self._configured_resolution = self.resolution

    def set_failed_drives(self, failed: np.ndarray | None) -> None:
        """Fix the efforts of the drives of ``failed`` (n,) bool at zero from the next step on
        (None or none set: every drive works again); the plan and its warm starts restart."""
        mask = None if failed is None else np.asarray(failed, dtype=bool).reshape(self.num_drives)
        self.failed_drives = mask if mask is not None and mask.any() else None
        redundant_left = self.mechanism.redundancy - (0 if self.failed_drives is None else int(mask.sum()))
        self.resolution = self._configured_resolution if self.failed_drives is None else (
            "identity" if redundant_left <= 0 else "min_norm")
        if self.failed_drives is not None:
            self._offset[self.failed_drives] = 0.0
            self._last_command = np.where(self.failed_drives, 0.0, self._last_command)
        self._plan = None
        if self._ws is not None:
            self._ws.qp_previous_step = False
            if self._ws.qp is not None:
                self._ws.qp.clear()

    def _task_weights(self, weights) -> np.ndarray:
        w = np.array(weights, dtype=float).reshape(-1)
        m = self.num_task
        if w.size == m:
            return w
        if np.all(w == w[0]):
            return np.full(m, w[0])
        raise SettingsError(f"'gains.gpc.output_weights' has {w.size} entries {w.tolist()}, but the "
                            f"{self.mechanism.name} mechanism has {m} task coordinates "
                            f"({', '.join(self.mechanism.task_names)}); give equal weights or {m} entries")

    @property
    def plan(self) -> np.ndarray | None:
        return None if self._plan is None else self._plan.reshape(-1, self.num_drives).copy()

    # -- protocol ---------------------------------------------------------------------------
    def reset(self, inp: ControlInput, last_command: np.ndarray) -> None:
        """Forget the plan and warm starts; continue from ``last_command`` (bumpless)."""
        self._last_command = np.clip(np.asarray(last_command, dtype=float).reshape(self.num_drives),
                                     -self.torque_limit, self.torque_limit)
        self._plan = None
        self._offset[:] = 0.0
        self._take_offset = self.settings.bumpless_time > 0
        if self._ws is not None:
            self._ws.qp_previous_step = False
            if self._ws.qp is not None:
                self._ws.qp.clear()

    def step(self, inp: ControlInput) -> StrategyResult:
        """The first move (n,) [N m or N] of this step's optimal plan, within the limits.

        Counts: ``COUNTS``. Figures: ``lambda`` and ``sigma_max`` (absolute penalty and
        sigma_max(W G)), ``solver`` (qr or min_norm), ``rank`` (of the minimum-norm solve),
        ``qp_setups``; after a QP ``qp_last_status``, ``qp_last_iterations`` and
        ``active_constraints``; after a fallback ``fallback_reason``. The resolution is
        min_norm (antibacklash with the sign constraints); it falls back when the first move
        had to be clipped or the QP fell back. Without redundant drives the resolution is
        identity and never falls back (the counts still tell clipping and fallbacks).
        """
        counts = dict.fromkeys(COUNTS, 0)
        figures: dict[str, Any] = {}
        pose = np.asarray(inp.pose, dtype=float)
        vel = np.asarray(inp.velocity, dtype=float)
        nd, m = self.num_drives, self.num_task
        if pose.shape != (m,) or vel.shape != (m,) or not (np.all(np.isfinite(pose)) and np.all(np.isfinite(vel))):
            return self._hold("bad_input", counts)
        ws = self._workspace(float(inp.period))
        s = self.settings
        n_steps = s.horizon
        n = nd * n_steps
        h = ws.step
        # reference w at t + h .. t + N h; feedforward torques at the interval midpoints, the
        # first at the middle of the control period: u_0 is applied over Ts only, then the
        # plan is made again (with h > Ts the first interval's midpoint would lead it)
        try:
            if s.feedforward:
                poses, vels, accs = (np.asarray(a, dtype=float) for a in inp.preview(2 * n_steps, 0.5 * h))
                w = poses[1::2]
                # views; their first rows only are replaced, and w holds the other samples
                qs, qds, qdds = poses[0::2], vels[0::2], accs[0::2]
                if h > inp.period:
                    first = inp.preview(1, 0.5 * float(inp.period))
                    qs[0], qds[0], qdds[0] = (np.asarray(a, dtype=float)[0] for a in first)
                if self.compiled:
                    # without a failed drive's share: the others' feedforward makes the force
                    in_use = None if self.failed_drives is None else ~self.failed_drives
                    u_ff = inverse_dynamics_batch(self.model, qs, qds, qdds, packed=self._packed,
                                                  in_use=in_use).reshape(-1)
                else:
                    u_ff = ws.model.dynamics.inverse_dynamics(qs, qds, qdds).reshape(-1)
                if u_ff.shape != (n,) or not np.all(np.isfinite(u_ff)):
                    counts["feedforward_invalid"] += 1
                    u_ff = ws.u_ff
            else:
                w = np.asarray(inp.preview(n_steps, h)[0], dtype=float)
                u_ff = ws.u_ff
        except (ValueError, IndexError, TypeError):
            return self._hold("bad_input", counts)
        if w.shape != (n_steps, m) or not np.all(np.isfinite(w)):
            return self._hold("bad_input", counts)
        bad, sigma, lam, rho = ws.model.assemble(
            pose, vel, self._last_command, self.weights, np.ascontiguousarray(w, dtype=float), u_ff,
            s.feedforward, self._last_command, s.penalty, s.increment_penalty, not s.paper_units,
            ws.power_vec, ws.power_iters, ws.wg, ws.target, ws.stacked)
        ws.power_iters = 3
        if bad != 0:
            return self._hold("model_invalid", counts)
        wg, target = ws.wg, ws.target
        figures["lambda"] = lam
        figures["sigma_max"] = sigma
        red = self._reduced(ws, n_steps)
        # unconstrained optimum
        u_prev = self._last_command
        full_rank = lam > (s.rank_tolerance * sigma) ** 2 or rho > 0
        if full_rank:
            if red is None:
                plan, qr, info = solve_qr(ws.stacked, n)
            else:
                free, qr, info = solve_qr(red.stacked(ws.stacked), red.size)
                plan = red.expand(free)
            figures["solver"] = "qr"
        else:
            if red is None:
                plan, rank = solve_min_norm(wg, target, s.rank_tolerance)
            else:
                free, rank = solve_min_norm(wg[:, red.keep], target, s.rank_tolerance)
                plan = red.expand(free)
            qr = None
            info = 0
            figures["solver"] = "min_norm"
            figures["rank"] = rank
        if info != 0 or not np.all(np.isfinite(plan)):
            counts["unconstrained_failures"] += 1
            plan = np.tile(np.clip(u_prev, -self.torque_limit, self.torque_limit), n_steps)
            if red is not None:
                plan[~np.isin(np.arange(n), red.keep)] = 0.0
        lo, hi = self._bounds(n_steps, u_prev, red)
        if s.constrained and (s.always_solve_qp or not self._feasible(plan, lo, hi)):
            plan = self._constrained(ws, wg, target, lam, rho, u_ff, u_prev, plan, qr, lo, hi, sigma,
                                     counts, figures, red)
            ws.qp_previous_step = True
        else:
            counts["qp_skipped"] += 1
            ws.qp_previous_step = False
        self._plan = plan
        counts["clipped_steps"] += int(np.any(np.abs(plan[:nd]) > self.torque_limit + 1e-9))
        figures["qp_setups"] = getattr(ws.qp, "setups", 0)
        u0 = plan[:nd]
        if self._take_offset:
            # bumpless transfer: start from the last command, approach the optimum
            self._offset = u_prev - u0
            self._take_offset = False
        elif self._offset.any():
            self._offset *= np.exp(-inp.period / self.settings.bumpless_time)
        u0 = np.clip(u0 + self._offset, lo[:nd], hi[:nd])
        self._last_command = u0
        fell_back = self.resolution != "identity" and bool(counts["clipped_steps"] or counts["fallbacks"])
        return StrategyResult(u0.copy(), self._saturated(u0), self.resolution, fell_back, "", counts, figures)

    # -- internals ---------------------------------------------------------------------------
    def _saturated(self, u: np.ndarray) -> np.ndarray:
        return np.abs(u) >= self.torque_limit * (1 - 1e-9)

    def _hold(self, why: str, counts: dict[str, int]) -> StrategyResult:
        """The last command again, the step counted under ``why``."""
        counts[why] += 1
        u = self._last_command.copy()
        return StrategyResult(u, self._saturated(u), self.resolution, False, "", counts, {})

    def _workspace(self, period: float) -> _Workspace:
        ws = self._ws
        if ws is not None and ws.period == period:
            return ws
        if not np.isfinite(period) or period <= 0:
            raise ValueError(f"period must be positive [s], got {period}")
        self._ws = _Workspace(self, period)
        return self._ws

    def _reduced(self, ws: _Workspace, n_steps: int) -> _Reduced | None:
        """The problem without the failed drives' efforts (None while every drive works)."""
        failed = self.failed_drives
        if failed is None:
            return None
        if ws.reduced is None or not np.array_equal(ws.reduced.failed, failed):
            ws.reduced = _Reduced(self, failed, n_steps)
        return ws.reduced

    def _constant_bounds(self, n_steps: int, signs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The constant parts of the bounds: torques (with signs), then increments."""
        lo = np.tile(-self.torque_limit, n_steps)
        hi = np.tile(self.torque_limit, n_steps)
        if signs is not None:
            m = self.settings.antibacklash_min
            pos = np.tile(signs > 0, n_steps)
            lo = np.where(pos, m, lo)
            hi = np.where(pos, hi, -m)
        if self.increment_limit is not None:
            lo = np.concatenate([lo, np.tile(-self.increment_limit, n_steps)])
            hi = np.concatenate([hi, np.tile(self.increment_limit, n_steps)])
        return lo, hi

    def _bounds(self, n_steps: int, u_prev: np.ndarray, red: _Reduced | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the QP's constraint rows: torques (with signs), then increments (with a
        failed drive: its torques at zero, no signs)."""
        ws = self._ws
        if ws.lo is None:
            ws.lo, ws.hi = self._constant_bounds(n_steps, self.signs)
        base_lo, base_hi = (ws.lo, ws.hi) if red is None else (red.lo, red.hi)
        if self.increment_limit is None:
            return base_lo, base_hi
        # the first increment is taken from the previous command brought inside the box, so
        # that holding it is always feasible
        nd = self.num_drives
        n = nd * n_steps
        lo, hi = base_lo.copy(), base_hi.copy()
        start = np.clip(u_prev, lo[:nd], hi[:nd])
        lo[n:n + nd] += start
        hi[n:n + nd] += start
        return lo, hi

    def _feasible(self, plan: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
        n = plan.size
        if not ((plan >= lo[:n]) & (plan <= hi[:n])).all():
            return False
        if self.increment_limit is not None:
            nd = self.num_drives
            inc = np.concatenate([plan[:nd], plan[nd:] - plan[:-nd]])
            if np.any(inc < lo[n:]) or np.any(inc > hi[n:]):
                return False
        return True

    def _constrained(self, ws, wg, target, lam, rho, u_ff, u_prev, plan, qr, lo, hi, sigma, counts, figures,
                     red: _Reduced | None = None):
        s = self.settings
        full_plan, full_lo, full_hi = plan, lo, hi
        qp = ws.qp if red is None else red.qp
        n = plan.size if red is None else red.size
        floor = s.qp_penalty_floor * sigma * sigma
        if qr is None or lam < floor:
            fill_stacked(wg, target, max(lam, floor), rho, u_ff, s.feedforward, u_prev, ws.stacked)
            _u, qr, info = solve_qr(ws.stacked if red is None else red.stacked(ws.stacked), n)
            if info != 0:
                return self._fallback(full_plan, full_lo, full_hi, "qr failed", counts, figures)
        r, c = triangular_factor(qr, n)
        guess = None
        if self._plan is not None:
            # the previous plan shifted by one step; its dual likewise if it came from the
            # QP, else zero (an interior optimum has no active constraint)
            nd = self.num_drives
            guess = np.concatenate([self._plan[nd:], self._plan[-nd:]])
            if red is not None:
                guess = guess[red.keep]
            if ws.qp_previous_step:
                qp.shift()
            else:
                qp.clear()
        if red is not None:
            plan, lo, hi = plan[red.keep], lo[red.rows], hi[red.rows]
        if isinstance(qp, BoxActiveSet) and not ws.qp_previous_step:
            # a fresh active set: guess the bounds the unconstrained optimum crosses
            guess = np.clip(plan, lo[:n], hi[:n])
            qp.state[:] = np.where(plan < lo[:n], -1, np.where(plan > hi[:n], 1, 0))
        counts["qp_solves"] += 1
        try:
            res = qp.solve(r, c, lo, hi, guess)
        except (ValueError, RuntimeError) as exc:   # OSQP refusing the data (e.g. l > u)
            counts["qp_failures"] += 1
            return self._fallback(full_plan, full_lo, full_hi, f"osqp: {exc}", counts, figures)
        counts["qp_iterations"] += res.iterations
        figures["qp_last_iterations"] = res.iterations
        figures["qp_last_status"] = res.status
        if not res.ok or not np.all(np.isfinite(res.u)):
            counts["qp_failures"] += 1
            return self._fallback(full_plan, full_lo, full_hi, res.status, counts, figures)
        tol = 1e-6 * max(1.0, float(np.max(np.abs(hi))))
        figures["active_constraints"] = int(np.sum(np.abs(res.u - lo[:n]) < tol) + np.sum(np.abs(res.u - hi[:n]) < tol))
        return res.u if red is None else red.expand(res.u)

    def _fallback(self, plan, lo, hi, why, counts, figures) -> np.ndarray:
        """The unconstrained plan clipped into the effort (and sign) box, counted."""
        counts["fallbacks"] += 1
        figures["fallback_reason"] = why
        n = plan.size
        return np.clip(plan, lo[:n], hi[:n])
