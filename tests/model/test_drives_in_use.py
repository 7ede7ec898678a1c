"""Inverse dynamics with a drive out of use: three drives carry the platform, the fourth is commanded zero.

Checked against forward dynamics (the plant's equations: the free drive still has its friction),
against the generic per-sample solution of the mechanism interface, and the default path against
the minimum-norm torques it always gave.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from crosshead_model import load_robot
from crosshead_model.dynamics import forward_dynamics, inverse_dynamics_batch
from crosshead_model.mechanism import Mechanism, get_mechanism

# gravity in the table's plane, so that its term is exercised too
MODEL = dataclasses.replace(load_robot(), gravity=np.array([1.5, -9.81]))
MECH = get_mechanism("crosshead")


def _samples(n=25, seed=3):
    rng = np.random.default_rng(seed)
    q = np.column_stack([rng.uniform(-0.06, 0.06, n), rng.uniform(-0.06, 0.06, n), rng.uniform(-0.2, 0.2, n)])
    qd = rng.normal(0.0, [0.4, 0.4, 1.0], (n, 3))
    qdd = rng.normal(0.0, [5.0, 5.0, 10.0], (n, 3))
    return q, qd, qdd


@pytest.mark.parametrize("failed", range(4))
def test_three_drives_reproduce_the_acceleration(failed):
    q, qd, qdd = _samples()
    use = np.ones(4, dtype=bool)
    use[failed] = False
    u = inverse_dynamics_batch(MODEL, q, qd, qdd, in_use=use)
    assert np.all(u[:, failed] == 0.0)
    for k in range(q.shape[0]):
        np.testing.assert_allclose(forward_dynamics(MODEL, q[k], qd[k], u[k]), qdd[k], rtol=1e-9, atol=1e-9)
    # the generic interface solves the same per sample (numpy least squares on the drives in use)
    generic = Mechanism.inverse_dynamics_batch(MECH, MODEL, q, qd, qdd, use)
    np.testing.assert_allclose(u, generic, rtol=1e-9, atol=1e-12)


def test_all_drives_in_use_is_the_minimum_norm_solution():
    q, qd, qdd = _samples(seed=5)
    np.testing.assert_array_equal(inverse_dynamics_batch(MODEL, q, qd, qdd, in_use=np.ones(4, dtype=bool)),
                                  inverse_dynamics_batch(MODEL, q, qd, qdd))
    u = inverse_dynamics_batch(MODEL, q, qd, qdd, with_friction=False)
    jac = np.array([MECH.jacobian(MODEL, pose) for pose in q])
    # minimum norm: no component along the null vector of J^T
    for k in range(q.shape[0]):
        null = np.linalg.svd(jac[k].T)[2][-1]
        assert abs(null @ u[k]) < 1e-9 * np.linalg.norm(u[k])


def test_two_drives_out_are_refused():
    q, qd, qdd = _samples(n=2)
    with pytest.raises(ValueError, match="at least three"):
        inverse_dynamics_batch(MODEL, q, qd, qdd, in_use=[True, False, False, True])
    with pytest.raises(ValueError, match="at least 3"):
        MECH.inverse_dynamics(MODEL, q[0], qd[0], qdd[0], in_use=[True, False, False, True])
