"""Paper 002's claim with the suite's real pd_computed_torque on the Delta 3-PRS.

With the exact model, no friction and a perfect plant, the PD with model compensation
makes each drive error e = h - h_ref obey e'' + k_D e' + k_P e = 0. The law is run at every
RK stage (``DeltaPlantSimulator.step_law``), from a few mm off a moving reference, and each
drive's error is compared with the closed form for under-damped, critical and over-damped
gains. The closed form is checked on its own against the ODE; the paper's eq. 14
(frequency sqrt(k_P), a sine in every case) is shown not to be it. The torque held over
each 2 ms period and the nominal model on the default plant are held to bounds measured
with bench/bench_paper002.py, whose functions run here (its table does not).
"""
import math
import os
import sys

import numpy as np
import pytest

from crosshead_model.delta_3prs import solve_dae

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "bench"))
import bench_paper002 as p002  # noqa: E402

MECH = p002.MECH
CASES = {name: (kp, kd) for name, kp, kd in p002.GAIN_CASES}
DURATION = 0.6


@pytest.fixture(scope="module")
def stage_runs():
    return {name: p002.run(kp, kd, mode="stage", duration=DURATION) for name, (kp, kd) in CASES.items()}


@pytest.fixture(scope="module")
def held_runs():
    return {name: p002.run(kp, kd, mode="held", duration=DURATION) for name, (kp, kd) in CASES.items()}


# -- the closed form on its own -----------------------------------------------------------------
@pytest.mark.parametrize("kp, kd", [(3600.0, 30.0), (3600.0, 120.0), (3600.0, 200.0), (3600.0, 0.0),
                                    (900.0, 60.0 - 1e-4), (900.0, 60.0 + 1e-4), (2.5e4, 900.0)])
def test_closed_form_solves_the_error_ode(kp, kd):
    e0 = np.array([0.004, -0.002, 0.0])
    ed0 = np.array([-0.05, 0.3, 0.1])
    # a step 1e-3 of the fastest time constant: central differences leave ~1e-7 of e''
    dt = 1e-3 / (kd + math.sqrt(kp))
    t = np.arange(-1, int(0.3 / dt) + 1) * dt
    e = p002.closed_form(t, e0, ed0, kp, kd)
    d1 = (e[2:] - e[:-2]) / (2 * dt)
    d2 = (e[2:] - 2 * e[1:-1] + e[:-2]) / dt ** 2
    residual = d2 + kd * d1 + kp * e[1:-1]
    scale = max(np.abs(d2).max(), kd * np.abs(d1).max(), kp * np.abs(e).max())
    assert np.abs(residual).max() < 1e-6 * scale
    np.testing.assert_array_equal(e[1], e0)
    tiny = 1e-7
    slope = (p002.closed_form([tiny], e0, ed0, kp, kd) - p002.closed_form([-tiny], e0, ed0, kp, kd)) / (2 * tiny)
    np.testing.assert_allclose(slope[0], ed0, rtol=0, atol=1e-7 * np.abs(ed0).max())


def test_closed_form_is_continuous_across_critical_damping():
    e0, ed0 = np.array([0.003, -0.001]), np.array([0.02, 0.2])
    t = np.linspace(0.0, 0.3, 301)
    critical = p002.closed_form(t, e0, ed0, 3600.0, 120.0)
    for kd in (120.0 - 1e-5, 120.0 + 1e-5):
        np.testing.assert_allclose(p002.closed_form(t, e0, ed0, 3600.0, kd), critical, rtol=0, atol=1e-9)


def test_paper_eq14_is_the_closed_form_only_without_damping():
    e0, ed0 = np.array([0.004, -0.002]), np.array([0.01, 0.05])
    t = np.linspace(0.0, 0.5, 2001)
    np.testing.assert_allclose(p002.paper_eq14(t, e0, ed0, 3600.0, 0.0), p002.closed_form(t, e0, ed0, 3600.0, 0.0),
                               rtol=0, atol=1e-15)
    # with k_D > 0 its frequency sqrt(k_P) is not the damped one, and it oscillates where
    # the true solution does not
    for kd in (30.0, 120.0, 200.0):
        gap = np.abs(p002.paper_eq14(t, e0, ed0, 3600.0, kd) - p002.closed_form(t, e0, ed0, 3600.0, kd)).max()
        assert gap > 0.02 * np.abs(e0).max()


# -- the strategy as a law -------------------------------------------------------------------------
def _sample_input(model, strategy_reference=None):
    reference = strategy_reference or p002.SineReference()
    data = MECH.create_data(model)
    q_ref = reference(0.13)[0]
    return p002.control_input(model, data, reference, 0.13, q_ref + [0.002, -0.001, 0.003], [0.05, -0.02, 0.1])


def test_the_strategy_step_is_a_function_of_its_input_alone():
    model = p002.exact_model()
    strategy = p002.pd_strategy(model, 3600.0, 30.0)
    inp = _sample_input(model)
    first = strategy.step(inp).torques.copy()
    other = _sample_input(model)
    other.pose = other.pose + 0.001
    strategy.step(other)
    np.testing.assert_array_equal(strategy.step(inp).torques, first)
    np.testing.assert_array_equal(p002.pd_strategy(model, 3600.0, 30.0).step(inp).torques, first)


def test_the_strategy_commands_the_drive_space_law_through_the_dae():
    # the efforts it returns, put into the DAE with multipliers (none of the task-space
    # kernels), accelerate the sliders by v = h_ddot_ref - k_D e_dot - k_P e
    model = p002.exact_model()
    kp, kd = 3600.0, 120.0
    inp = _sample_input(model)
    result = p002.pd_strategy(model, kp, kd).step(inp)
    assert not result.saturated.any()
    _, _, s_ddot, _ = solve_dae(model, inp.pose, inp.velocity, result.torques)
    e = inp.drive_angles - inp.ref_drive_angles
    ed = inp.drive_rates - inp.ref_drive_rates
    np.testing.assert_allclose(s_ddot[:3], inp.ref_drive_accelerations - kd * ed - kp * e, rtol=0, atol=1e-9)


@pytest.mark.parametrize("which", ["sine", "helix"])
def test_drive_reference_is_ik_of_the_reference_and_its_time_derivatives(which):
    model = p002.exact_model()
    if which == "helix":
        reference, t = p002.helix_reference()
        t += 0.0013          # between knots
    else:
        reference, t = p002.SineReference(), 0.21
    data = MECH.create_data(model)
    h, hd, hdd, (q, _, _) = p002.drive_reference(model, data, reference, t)
    np.testing.assert_allclose(h, MECH.inverse_kinematics(model, q), rtol=0, atol=1e-15)
    step = 1e-5
    h_at = lambda s: p002.drive_reference(model, data, reference, s)[0]
    hd_at = lambda s: p002.drive_reference(model, data, reference, s)[1]
    np.testing.assert_allclose(hd, (h_at(t + step) - h_at(t - step)) / (2 * step), rtol=0, atol=1e-8)
    np.testing.assert_allclose(hdd, (hd_at(t + step) - hd_at(t - step)) / (2 * step), rtol=0, atol=1e-6)


# -- the claim: the law at every integrator stage ----------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
def test_each_drive_error_follows_the_closed_form(stage_runs, name):
    r = stage_runs[name]
    assert not r.saturated
    assert 2e-3 < r.scale() < 1e-2 and np.abs(r.ed0).max() > 0.01     # a few mm, and moving
    assert r.relative_departure() < 1e-6
    assert np.abs(r.errors[-1]).max() < 1e-3 * r.scale()


def test_the_remaining_departure_is_rk4_truncation():
    # halving the substep divides it by ~2^4: what is left is the integrator's, not the law's
    kp, kd = CASES["over-damped"]
    departures = [p002.run(kp, kd, mode="stage", duration=0.3, substeps=n).departure() for n in (1, 2, 4)]
    ratios = np.array(departures[:-1]) / np.array(departures[1:])
    assert np.all((ratios > 10.0) & (ratios < 25.0)), ratios


def test_a_planned_helix_reference_gives_the_same_closed_form():
    reference, start = p002.helix_reference()
    kp, kd = CASES["critical"]
    r = p002.run(kp, kd, mode="stage", reference=reference, start_time=start, duration=0.4)
    assert not r.saturated
    assert r.relative_departure() < 1e-6


def test_under_damped_error_rings_at_the_damped_frequency_not_sqrt_kp(stage_runs):
    kp, kd = CASES["under-damped"]
    r = stage_runs["under-damped"]
    damped = math.sqrt(kp - kd ** 2 / 4)
    for i in range(3):
        e = r.errors[:, i]
        live = np.abs(e) > 1e-4 * r.scale()
        cross = np.flatnonzero((np.sign(e[:-1]) != np.sign(e[1:])) & live[:-1] & live[1:])
        # zero crossings by linear interpolation within the period
        times = r.times[cross] - e[cross] * (r.times[cross + 1] - r.times[cross]) / (e[cross + 1] - e[cross])
        assert len(times) >= 5
        half_period = (times[-1] - times[0]) / (len(times) - 1)
        assert half_period == pytest.approx(math.pi / damped, rel=2e-3)
        assert abs(half_period / (math.pi / math.sqrt(kp)) - 1.0) > 0.02


@pytest.mark.parametrize("name", ["critical", "over-damped"])
def test_critical_and_over_damped_errors_do_not_oscillate(stage_runs, name):
    r = stage_runs[name]
    for i in range(3):
        e = r.errors[:, i]
        e = e[np.abs(e) > 1e-5 * r.scale()]
        assert np.count_nonzero(np.sign(e[:-1]) != np.sign(e[1:])) <= 1


# -- the torque held over each period ------------------------------------------------------------------
#: measured (bench_paper002, sine reference): under-damped 5.2e-2, critical 1.6e-2, over-damped 7.2e-3
HELD_BOUND = {"under-damped": 0.08, "critical": 0.03, "over-damped": 0.015}


@pytest.mark.parametrize("name", list(CASES))
def test_holding_the_torque_over_the_period_departs_by_per_cent(stage_runs, held_runs, name):
    held, stage = held_runs[name], stage_runs[name]
    assert not held.saturated
    np.testing.assert_array_equal(held.e0, stage.e0)
    assert 2e-3 < held.relative_departure() < HELD_BOUND[name]
    assert held.relative_departure() > 1e4 * stage.relative_departure()
    # it still converges, to the hold's lag on the moving reference (~1 um)
    assert held.final_error() < 5e-3 * held.scale()


# -- the nominal model on the default plant ---------------------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
def test_nominal_model_on_the_default_plant_still_decays(name):
    kp, kd = CASES[name]
    r = p002.run(kp, kd, mode="plant", duration=DURATION)
    assert not r.saturated
    # measured: departure 0.7-5 % of e(0), the error ends within 6-15 um (of ~4.7 mm)
    assert r.relative_departure() < 0.15
    assert r.final_error() < 1e-2 * r.scale()
