"""Shared pieces of the controller tests: smooth references and the planner's scenarios.

``circle_trajectory`` samples a C2 closed curve through home (a circle of radius r whose
angular rate ramps up and down with a quintic smoothstep, psi = amplitude sin(theta)). It
stands in for the planner's stadium when crosshead_planner has no scenarios yet;
``scenario_trajectory`` uses the planner's when it has.
"""
from __future__ import annotations

import numpy as np

from crosshead_model.trajectory import Trajectory


def _smoothstep(s):
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def circle_trajectory(*, radius=0.05, rate=6.0, psi_amplitude=0.3, ramp=0.3, cruise=1.5, hold=0.3,
                      start_time=0.0, knot_period=0.01, centre=(-0.05, 0.0)):
    """Circle through home: pose = centre + r (cos theta, sin theta) shifted so theta = 0 is home.

    theta_dot ramps 0 -> rate over ``ramp`` s, cruises, ramps down, then the end is held for
    ``hold`` s. Positions, velocities and accelerations come from theta, theta_dot, theta_ddot
    exactly (theta by fine numerical integration).
    """
    total = 2 * ramp + cruise + hold
    fine = np.arange(0.0, total + knot_period, 1e-4)

    def rate_of(t):
        up = _smoothstep(t / ramp)
        down = _smoothstep((2 * ramp + cruise - t) / ramp)
        return rate * np.minimum(up, down)

    w_fine = rate_of(fine)
    theta_fine = np.concatenate([[0.0], np.cumsum(0.5 * (w_fine[1:] + w_fine[:-1]) * 1e-4)])
    times = np.arange(0.0, total + 1e-9, knot_period)
    theta = np.interp(times, fine, theta_fine)
    w = rate_of(times)
    dt = 1e-6
    wd = (rate_of(times + dt) - rate_of(times - dt)) / (2 * dt)
    c, s = np.cos(theta), np.sin(theta)
    r = radius
    cx, cy = centre
    # start at home: the circle's angle 0 point is home, centre = (-r, 0) by default
    pos = np.column_stack([cx + r * c + (-cx - r), cy + r * s, psi_amplitude * s])
    vel = np.column_stack([-r * s * w, r * c * w, psi_amplitude * c * w])
    acc = np.column_stack([-r * c * w * w - r * s * wd, -r * s * w * w + r * c * wd,
                           -psi_amplitude * s * w * w + psi_amplitude * c * wd])
    return Trajectory(start_time, knot_period, pos, vel, acc)


def planned_scenario(name, *, period=0.002, model=None):
    """The planner's trajectory for a DESIGN §9 scenario (crosshead_planner), or None when the
    planner package does not provide scenarios."""
    try:
        from crosshead_planner.planner import PlannerSettings, plan_path
        from crosshead_planner.scenarios import get_scenario
    except ImportError:
        return None
    from crosshead_model.geometry import load_robot
    model = load_robot() if model is None else model
    sc = get_scenario(name)
    settings = PlannerSettings(period=period, knot_period=period, torque_fraction=sc.torque_fraction)
    return plan_path(sc.path(), sc.limits, model, settings=settings, hold=sc.hold).trajectory
