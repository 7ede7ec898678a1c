"""Workspace conditioning (the design's claim) and the redundancy helpers."""
import numpy as np
import pytest

from crosshead_model import internal_torque, jacobian, load_robot, min_norm_torques, null_space_direction, projector
from crosshead_model.workspace import pose_conditioning, workspace_map

GEOM = load_robot().geometry


def test_design_conditioning_claim_holds_over_the_box():
    worst = min(pose_conditioning(GEOM, (x, y, p)).inverse_condition
                for x in np.linspace(-0.1, 0.1, 7) for y in np.linspace(-0.1, 0.1, 7)
                for p in np.radians(np.linspace(-30, 30, 5)))
    assert worst > 0.45


def test_leg_margin_vanishes_toward_a_stretched_leg():
    # moving right, one leg ends up stretched: its margin falls toward 0, then unreachable
    xs = np.linspace(0.0, 0.35, 1401)
    margins = [pose_conditioning(GEOM, (x, 0.0, 0.0)) for x in xs]
    reach = np.array([m.reachable for m in margins])
    assert reach[0] and not reach[-1]
    last = np.flatnonzero(reach)[-1]
    leg = int(np.argmin(margins[last].leg_distance))
    assert margins[last].leg_distance[leg] < 1e-3
    path = np.array([m.leg_margin[leg] for m in margins[last - 100:last + 1]])
    assert np.all(np.diff(path) < 0) and path[-1] < 0.1 < margins[0].leg_margin[leg]


def test_every_three_leg_subset_is_equally_conditioned_at_home_by_symmetry():
    c = pose_conditioning(GEOM, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(c.subset_inverse_condition, c.subset_inverse_condition[0], rtol=1e-12)
    assert c.subset_inverse_condition[0] < c.inverse_condition   # the fourth leg helps


def test_workspace_map_is_four_fold_symmetric():
    grid = np.linspace(-0.12, 0.12, 9)
    m = workspace_map(GEOM, grid, grid, psi=0.2)
    # rotating (x, y) by 90 degrees relabels legs: the map rotates with it
    np.testing.assert_allclose(np.rot90(m.inverse_condition), m.inverse_condition, atol=1e-12)
    assert m.reachable.all()


def test_min_norm_torques_make_the_force_and_no_internal_torque():
    jac = jacobian(GEOM, (0.03, -0.05, 0.2))
    force = np.array([5.0, -2.0, 0.3])
    u = min_norm_torques(jac, force)
    np.testing.assert_allclose(jac.T @ u, force, atol=1e-12)
    n = null_space_direction(jac)
    assert np.linalg.norm(jac.T @ n) < 1e-12 and np.linalg.norm(n) == pytest.approx(1.0)
    assert abs(n @ u) < 1e-12
    assert internal_torque(jac, u) < 1e-12
    assert internal_torque(jac, u + 3.0 * n) == pytest.approx(3.0)
    np.testing.assert_allclose(projector(jac) @ (u + 3.0 * n), u, atol=1e-12)
