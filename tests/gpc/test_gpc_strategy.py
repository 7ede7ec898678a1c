"""The GPC strategy at single steps: settings, limits, QP against the unconstrained law.

Checked against independent facts: the constrained plan lies inside every limit and has a
lower criterion value than the clipped unconstrained plan (it is the optimum, not a clip);
with inactive constraints the QP and the QR solution agree to 1e-4 N m; anti-backlash signs
and increment limits hold over the whole plan; lambda = 0 gives a finite minimum-norm plan;
solver failures fall back and are counted; bad input holds the last command.
"""
import numpy as np
import pytest

from crosshead_controller.errors import SettingsError
from crosshead_controller.gpc import GpcSettings, GpcStrategy
from crosshead_controller.strategy import ControlInput, make_strategy
from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import drive_angles, jacobian
from crosshead_model.trajectory import Trajectory

MODEL = load_robot()
LIMIT = float(MODEL.drives.torque_limit[0])

#: the tolerance stated in docs/gpc.md for QP against unconstrained with no active limit
AGREEMENT_NM = 1e-4


def _input(pose, velocity, target, *, period=0.002, time=0.0, ramp=0.05):
    """A ControlInput whose reference moves from ``pose`` towards ``target`` in ``ramp`` s."""
    pose = np.asarray(pose, float)
    target = np.asarray(target, float)
    knots = np.linspace(0, 1, 6)[:, None]
    s = 10 * knots ** 3 - 15 * knots ** 4 + 6 * knots ** 5
    sd = (30 * knots ** 2 - 60 * knots ** 3 + 30 * knots ** 4) / ramp
    sdd = (60 * knots - 180 * knots ** 2 + 120 * knots ** 3) / ramp ** 2
    traj = Trajectory(time, ramp / 5, pose + s * (target - pose), sd * (target - pose), sdd * (target - pose))
    rq, rv, ra = traj.sample(time)
    geom = MODEL.geometry
    return ControlInput(time=time, period=period, pose=pose, velocity=np.asarray(velocity, float),
                        drive_angles=drive_angles(geom, pose), drive_rates=jacobian(geom, pose) @ velocity,
                        jacobian=jacobian(geom, pose), ref_pose=rq, ref_velocity=rv, ref_acceleration=ra,
                        preview=lambda n, h: traj.preview(time, n, h),
                        ref_drive_angles=drive_angles(geom, rq), ref_drive_rates=jacobian(geom, rq) @ rv)


def _criterion(strategy, plan):
    """|W (G u + f - w)|^2 + lambda |u|^2 of the last step, recomputed from the strategy's arrays."""
    ws = strategy._ws
    resid = ws.wg @ plan - ws.target
    return float(resid @ resid + strategy.diagnostics["lambda"] * plan @ plan)


# -- settings ---------------------------------------------------------------------------------
def test_defaults_validate():
    s = GpcSettings.from_mapping({})
    assert s.horizon == 10 and not s.paper_units
    # ROS parameters are doubles: integral floats and 0/1 flags are accepted
    s = GpcSettings.from_mapping({"horizon": 12.0, "paper_units": 1.0, "output_weights": [1, 2, 3]})
    assert s.horizon == 12 and s.paper_units is True and s.output_weights == (1, 2, 3)
    assert GpcSettings.from_mapping({"qp_active_set": 1.0}).qp_solver == "active_set"
    assert GpcSettings.from_mapping({"qp_active_set": 0.0}).qp_solver == "osqp"


@pytest.mark.parametrize("settings, match", [
    ({"horizn": 5}, "unknown gpc setting"),
    ({"horizon": 0}, "horizon must be an integer"),
    ({"horizon": 2.5}, "horizon must be an integer"),
    ({"penalty": -1.0}, "penalty must be a finite number >= 0"),
    ({"penalty": float("nan")}, "penalty must be a finite number"),
    ({"paper_units": 2}, "paper_units must be true or false"),
    ({"friction": "coulomb"}, "friction must be one of"),
    ({"qp_solver": "quadprog"}, "qp_solver must be one of"),
    ({"qp_active_set": 0.5}, "qp_active_set must be 0 or 1"),
    ({"output_weights": [1, 1]}, "output_weights must be 3 positive numbers"),
    ({"torque_limit": -2.0}, "torque_limit must be a positive number"),
    ({"antibacklash_sign": [1, 0, 1, -1]}, "antibacklash_sign must be 4 entries"),
    ({"constrained": "yes"}, "constrained must be true or false"),
])
def test_invalid_settings_are_refused_with_a_reason(settings, match):
    with pytest.raises(SettingsError, match=match):
        GpcStrategy(MODEL, settings)


def test_antibacklash_minimum_at_the_limit_is_refused():
    with pytest.raises(SettingsError, match="antibacklash_min 15.0 must be below the torque limit"):
        GpcStrategy(MODEL, {"redundancy": "antibacklash", "antibacklash_min": 15.0})


def test_registry_and_controller_settings_build_the_strategy():
    s = make_strategy("gpc", MODEL, {"horizon": 5})
    assert isinstance(s, GpcStrategy) and s.settings.horizon == 5
    # what the controller hands over: the common settings GPC declares plus its gains
    from crosshead_controller.controller import ControllerSettings
    cs = ControllerSettings(strategy="gpc").with_gains("gpc", horizon=8.0, penalty=1e-6, paper_units=0.0)
    g = cs.validate(MODEL)
    assert isinstance(g, GpcStrategy) and g.settings.horizon == 8 and g.settings.penalty == 1e-6


# -- limits -----------------------------------------------------------------------------------
def _far_step(settings):
    """A step whose unconstrained optimum needs far more than the drive limit."""
    g = GpcStrategy(MODEL, settings)
    inp = _input([0, 0, 0], [0, 0, 0], [0.03, -0.02, 0.2], ramp=0.03)
    g.reset(inp, np.zeros(4))
    u = g.step(inp)
    return g, inp, u


def test_constrained_plan_respects_the_limits_and_beats_clipping():
    g, inp, u = _far_step({"penalty": 1e-5})
    free = GpcStrategy(MODEL, {"penalty": 1e-5, "constrained": False})
    free.reset(inp, np.zeros(4))
    free.step(inp)
    unconstrained = free._plan
    assert np.max(np.abs(unconstrained)) > 2 * LIMIT         # the limits bind hard
    plan = g._plan
    assert g.diagnostics["qp_solves"] == 1 and g.diagnostics["fallbacks"] == 0
    assert np.all(np.abs(plan) <= LIMIT + 1e-6)
    assert np.all(np.abs(u) <= LIMIT)
    assert g.diagnostics["active_constraints"] > 0
    clipped = np.clip(unconstrained, -LIMIT, LIMIT)
    assert _criterion(g, plan) < _criterion(g, clipped)


def test_active_set_option_gives_the_osqp_plan():
    g_osqp, _, u_osqp = _far_step({"penalty": 1e-5})
    g_as, _, u_as = _far_step({"penalty": 1e-5, "qp_solver": "active_set"})
    assert g_as.diagnostics["qp_solves"] == 1 and g_as.diagnostics["fallbacks"] == 0
    assert np.all(np.abs(g_as._plan) <= LIMIT)
    assert _criterion(g_as, g_as._plan) <= _criterion(g_osqp, g_osqp._plan) * (1 + 1e-6)
    np.testing.assert_allclose(u_as, u_osqp, atol=1e-3)


def test_tighter_torque_limit_and_anti_backlash_signs_hold_over_the_plan():
    signs = np.array([1.0, -1.0, 1.0, -1.0])
    g, _, u = _far_step({"penalty": 1e-5, "torque_limit": 8.0, "redundancy": "antibacklash",
                         "antibacklash_sign": signs.tolist(), "antibacklash_min": 0.5})
    plan = g._plan.reshape(-1, 4)
    assert g.diagnostics["fallbacks"] == 0
    assert np.all(np.abs(plan) <= 8.0 + 1e-6)
    assert np.all(plan * signs >= 0.5 - 1e-6)


def test_increment_limits_hold_from_the_last_command():
    g = GpcStrategy(MODEL, {"penalty": 1e-5, "increment_limit": 0.5})
    inp = _input([0, 0, 0], [0, 0, 0], [0.01, 0.0, 0.0], ramp=0.04)
    last = np.array([1.0, -1.0, 0.5, 0.0])
    g.reset(inp, last)
    u = g.step(inp)
    plan = g._plan.reshape(-1, 4)
    assert g.diagnostics["qp_solves"] == 1 and g.diagnostics["fallbacks"] == 0
    assert np.all(np.abs(u - last) <= 0.5 + 1e-6)
    assert np.all(np.abs(np.diff(plan, axis=0)) <= 0.5 + 1e-6)


@pytest.mark.parametrize("penalty", [1e-4, 1e-6, 1e-8])
def test_qp_agrees_with_qr_when_no_limit_is_active(penalty):
    inp = _input([0.01, 0.0, 0.05], [0.02, 0.0, 0.0], [0.0105, 0.0, 0.05], ramp=0.1)
    plans = []
    for qp in (False, True):
        g = GpcStrategy(MODEL, {"penalty": penalty, "always_solve_qp": qp})
        g.reset(inp, np.zeros(4))
        g.step(inp)
        plans.append(g._plan)
        if qp:
            assert g.diagnostics["qp_solves"] == 1 and g.diagnostics["fallbacks"] == 0
    assert np.max(np.abs(plans[0])) < 0.5 * LIMIT
    np.testing.assert_allclose(plans[1], plans[0], atol=AGREEMENT_NM)


def test_solver_failure_falls_back_to_the_saturated_plan_and_counts():
    g, _, u = _far_step({"penalty": 1e-7, "qp_max_iter": 10, "qp_polish": False})
    assert g.diagnostics["qp_failures"] == 1 and g.diagnostics["fallbacks"] == 1
    assert np.all(np.abs(g._plan) <= LIMIT) and np.all(np.abs(u) <= LIMIT)


# -- lambda = 0 and bad input -------------------------------------------------------------------
@pytest.mark.parametrize("constrained", [False, True])
def test_zero_penalty_gives_a_finite_min_norm_plan(constrained):
    g = GpcStrategy(MODEL, {"penalty": 0.0, "constrained": constrained})
    inp = _input([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.002, 0.001, 0.01], ramp=0.1)
    g.reset(inp, np.zeros(4))
    u = g.step(inp)
    assert g.diagnostics["solver"] == "min_norm"
    assert g.diagnostics["rank"] == 3 * g.settings.horizon
    assert np.all(np.isfinite(g._plan)) and np.all(np.abs(u) <= LIMIT)
    # the plan reaches the previewed reference exactly (3N equations, 4N unknowns)
    ws = g._ws
    if not g.diagnostics["qp_solves"]:
        np.testing.assert_allclose(ws.wg @ g._plan, ws.target, atol=1e-12)


def test_nan_state_holds_the_last_command():
    g = GpcStrategy(MODEL, {})
    inp = _input([0, 0, 0], [0, 0, 0], [0.001, 0, 0])
    g.reset(inp, np.array([0.5, 0.1, -0.2, 0.3]))
    inp.pose = np.array([np.nan, 0.0, 0.0])
    u = g.step(inp)
    np.testing.assert_array_equal(u, [0.5, 0.1, -0.2, 0.3])
    assert g.diagnostics["bad_input"] == 1


@pytest.mark.parametrize("feedforward", [False, True])
def test_a_malformed_preview_holds_the_last_command(feedforward):
    g = GpcStrategy(MODEL, {"feedforward": feedforward})
    inp = _input([0, 0, 0], [0, 0, 0], [0.001, 0, 0])
    g.reset(inp, np.array([0.5, 0.1, -0.2, 0.3]))
    inp.preview = lambda n, h: (np.zeros((n - 1, 3)), np.zeros((n - 1, 3)), np.zeros((n - 1, 3)))
    np.testing.assert_array_equal(g.step(inp), [0.5, 0.1, -0.2, 0.3])
    inp.preview = lambda n, h: (np.full((n, 3), np.nan),) * 3
    np.testing.assert_array_equal(g.step(inp), [0.5, 0.1, -0.2, 0.3])
    assert g.diagnostics["bad_input"] + g.diagnostics["feedforward_invalid"] >= 2


def test_relative_and_paper_units_give_the_same_law():
    inp = _input([0.0, 0.01, 0.0], [0.05, 0.0, 0.1], [0.002, 0.012, 0.02], ramp=0.1)
    rel = GpcStrategy(MODEL, {"penalty": 1e-6})
    rel.reset(inp, np.zeros(4))
    u_rel = rel.step(inp)
    lam = rel.diagnostics["lambda"]
    abs_ = GpcStrategy(MODEL, {"penalty": lam, "paper_units": True})
    abs_.reset(inp, np.zeros(4))
    u_abs = abs_.step(inp)
    np.testing.assert_allclose(u_abs, u_rel, rtol=1e-6, atol=1e-9)
    # sigma_max from the warm-started power iteration is the 2-norm of W G
    assert rel.diagnostics["sigma_max"] == pytest.approx(np.linalg.norm(rel._ws.wg, 2), rel=1e-6)


def test_reset_is_bumpless_when_asked():
    inp = _input([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.003, 0.0, 0.0], ramp=0.1)
    last = np.array([2.0, -1.0, 0.5, 1.0])
    free = GpcStrategy(MODEL, {})
    free.reset(inp, last)
    u_free = free.step(inp)
    g = GpcStrategy(MODEL, {"bumpless_time": 0.01})
    g.reset(inp, last)
    np.testing.assert_allclose(g.step(inp), last, atol=1e-12)       # continues from the last command
    u2 = g.step(inp)
    # the offset decays by exp(-Ts / 10 ms) per step towards the optimum
    assert np.linalg.norm(u2 - g._plan[:4]) == pytest.approx(np.exp(-0.2) * np.linalg.norm(last - u_free), rel=0.05)
