"""Dynamics checked against physics: an independent DAE formulation, energy balance,
symmetry of the solution, and integration error against a ten times finer step."""
import dataclasses

import numpy as np
import pytest

from crosshead_model import (
    dynamics_terms,
    forward_dynamics,
    friction,
    inverse_dynamics,
    jacobian,
    kinetic_energy,
    load_robot,
    null_space_direction,
)
from crosshead_model.dae import body_state, constraint_residual, forward_dynamics_dae, mass_diagonal
from crosshead_model.dynamics import gravity_potential
from crosshead_model.plant import PlantSpec, perfect_plant
from crosshead_model.plant_simulator import PlantSimulator

MODEL = load_robot()
GRAVITY_MODEL = dataclasses.replace(MODEL, gravity=np.array([1.5, -9.81]))
RNG = np.random.default_rng(7)


def _random_state(rng):
    q = rng.uniform([-0.1, -0.1, -0.5], [0.1, 0.1, 0.5])
    qd = rng.normal(size=3) * [0.5, 0.5, 4.0]
    u = rng.normal(size=4) * 5.0
    return q, qd, u


@pytest.mark.parametrize("seed", range(12))
def test_dae_and_independent_coordinates_agree(seed):
    rng = np.random.default_rng(seed)
    q, qd, u = _random_state(rng)
    model = GRAVITY_MODEL if seed % 2 else MODEL
    ode = forward_dynamics(model, q, qd, u)
    dae = forward_dynamics_dae(model, q, qd, u)
    err = np.linalg.norm(ode - dae) / max(np.linalg.norm(dae), 1e-6)
    assert err < 1e-9


def test_body_coordinates_are_assembled_and_carry_the_same_kinetic_energy():
    q, qd, _ = _random_state(RNG)
    s, sd = body_state(MODEL, q, qd)
    assert np.max(np.abs(constraint_residual(MODEL, s))) < 1e-14
    ke_bodies = 0.5 * np.sum(mass_diagonal(MODEL) * sd * sd)
    assert kinetic_energy(MODEL, q, qd) == pytest.approx(ke_bodies, rel=1e-12)


def test_mass_matrix_is_symmetric_positive_definite():
    for _ in range(10):
        q, qd, _ = _random_state(RNG)
        m = dynamics_terms(MODEL, q, qd).mass
        np.testing.assert_allclose(m, m.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(m) > 0)


def test_inverse_dynamics_is_the_minimum_norm_inverse_of_forward_dynamics():
    for _ in range(10):
        q, qd, _ = _random_state(RNG)
        qdd = RNG.normal(size=3) * [3, 3, 30]
        u = inverse_dynamics(GRAVITY_MODEL, q, qd, qdd)
        np.testing.assert_allclose(forward_dynamics(GRAVITY_MODEL, q, qd, u), qdd, rtol=1e-10, atol=1e-9)
        # the friction-free part has no component along the null space of J^T
        jac = jacobian(MODEL.geometry, q)
        u_eff = u - friction(MODEL, jac @ qd)
        assert abs(null_space_direction(jac) @ u_eff) < 1e-10 * max(1.0, np.linalg.norm(u_eff))


def _frictionless(model):
    return dataclasses.replace(model, drives=dataclasses.replace(model.drives, viscous=np.zeros(4),
                                                                 coulomb=np.zeros(4)))


def test_energy_is_conserved_without_friction():
    model = _frictionless(GRAVITY_MODEL)
    stiffness = np.array([400.0, 400.0, 4.0])   # a virtual spring keeps the free motion inside
    rest = np.array([0.0, 0.0, 0.0])
    plant = PlantSpec(model=model, nominal=model, quantize=False)
    sim = PlantSimulator(plant, period=0.002, initial_pose=[0.05, -0.03, 0.2],
                         initial_velocity=[0.2, 0.3, -1.0], spring_stiffness=stiffness, spring_rest=rest)

    def energy():
        q = sim.pose
        spring = 0.5 * np.sum(stiffness * (q - rest) ** 2)
        return sim.kinetic_energy() + spring + gravity_potential(model, q)

    e0 = energy()
    drift = 0.0
    for _ in range(1000):   # 2 s
        sim.step(np.zeros(4))
        drift = max(drift, abs(energy() - e0))
    travelled = np.abs(sim.pose - [0.05, -0.03, 0.2]).max()
    assert travelled > 0.01          # it really moved
    assert drift / e0 < 1e-6


def test_work_of_torques_equals_energy_change_plus_friction_loss():
    model = dataclasses.replace(GRAVITY_MODEL, drives=dataclasses.replace(
        MODEL.drives, viscous=np.full(4, 0.05), coulomb=np.full(4, 0.1)))
    plant = PlantSpec(model=model, nominal=model, quantize=False)
    stiffness = np.array([300.0, 300.0, 3.0])
    sim = PlantSimulator(plant, period=0.002, spring_stiffness=stiffness, spring_rest=np.zeros(3))

    def energy():
        q = sim.pose
        return sim.kinetic_energy() + 0.5 * np.sum(stiffness * q ** 2) + gravity_potential(model, q)

    e0 = energy()
    for k in range(1000):
        t = k * 0.002
        sim.step(1.5 * np.array([np.sin(3 * t), np.cos(2 * t), -np.sin(4 * t), 0.5]))
    balance = sim.torque_work - sim.friction_loss - (energy() - e0)
    assert sim.friction_loss > 0.01 and abs(sim.torque_work) > 0.01
    assert abs(balance) < 1e-6 * max(abs(sim.torque_work), sim.friction_loss)


def test_rotating_the_start_by_90_degrees_rotates_the_solution():
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    plant = perfect_plant(MODEL)
    q0, qd0 = np.array([0.04, -0.02, 0.1]), np.array([0.1, 0.05, 0.5])
    spring = dict(spring_stiffness=[200.0, 200.0, 2.0], spring_rest=[0.0, 0.0, 0.0])  # isotropic: symmetric too
    a = PlantSimulator(plant, initial_pose=q0, initial_velocity=qd0, **spring)
    b = PlantSimulator(plant, initial_pose=[*(rot @ q0[:2]), q0[2]], initial_velocity=[*(rot @ qd0[:2]), qd0[2]],
                       **spring)
    for k in range(500):
        t = k * 0.002
        u = 0.8 * np.array([np.sin(5 * t), np.cos(3 * t), 0.3, -np.sin(2 * t)])
        a.step(u)
        b.step(u[[3, 0, 1, 2]])   # leg i's torque moves to leg i+1
    np.testing.assert_allclose(b.pose[:2], rot @ a.pose[:2], atol=1e-12)
    assert b.pose[2] == pytest.approx(a.pose[2], abs=1e-12)
    assert np.abs(a.pose - q0).max() > 0.005


def _stadium_like_run(substeps):
    """2 s on a stadium-like path: feedforward inverse dynamics plus PD on the true state."""
    plant = perfect_plant(MODEL)
    sim = PlantSimulator(plant, period=0.002, substeps=substeps, initial_pose=[0.05, 0.0, 0.0])
    out = []
    for k in range(1000):
        t = k * 0.002
        w = 2 * np.pi / 1.0
        ref = np.array([0.05 * np.cos(w * t), 0.05 * np.sin(w * t), 0.3 * np.sin(w * t)])
        refd = np.array([-0.05 * w * np.sin(w * t), 0.05 * w * np.cos(w * t), 0.3 * w * np.cos(w * t)])
        refdd = np.array([-0.05 * w * w * np.cos(w * t), -0.05 * w * w * np.sin(w * t), -0.3 * w * w * np.sin(w * t)])
        qdd = refdd + 400 * (ref - sim.pose) + 40 * (refd - sim.velocity)
        sim.step(inverse_dynamics(MODEL, sim.pose, sim.velocity, qdd))
        out.append(sim.pose)
    return np.array(out)


def test_integration_error_against_ten_times_finer_step():
    from crosshead_model.dynamics import stable_substeps
    n = stable_substeps(MODEL, 0.002)
    coarse, fine = _stadium_like_run(n), _stadium_like_run(10 * n)
    assert np.ptp(coarse[:, 0]) > 0.09            # it went round
    assert np.max(np.linalg.norm(coarse[:, :2] - fine[:, :2], axis=1)) < 1e-6
    assert np.max(np.abs(coarse[:, 2] - fine[:, 2])) < 1e-5
