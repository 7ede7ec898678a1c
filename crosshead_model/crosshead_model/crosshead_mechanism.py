"""The Crosshead as a :class:`~crosshead_model.mechanism.Mechanism`.

Four rotary drives move a planar platform (x, y, psi): one degree of redundancy. The
algorithms are those of ``geometry``, ``kinematics``, ``dynamics``, ``workspace``, ``plant``
and ``plant_simulator``; this module gives them the suite's common interface, with the
compiled kernels filling the data buffers in place.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from . import kernels as k
from .dynamics import friction, gravity_potential, inverse_dynamics_batch, kinetic_energy
from .geometry import DATUM, GEOMETRY_FIELDS, Geometry, RobotModel, load_robot
from .kinematics import (
    COLD_STARTS,
    SINGULAR_COS,
    drive_angles_batch,
    forward_kinematics,
    inverse_kinematics,
    packed_geometry,
)
from .mechanism import Coordinate, FKResult, MarginFigure, Mechanism, MechanismData
from .workspace import pose_conditioning

#: the forward kinematics solver's tolerance on the step [m, psi counted times 0.1 m] and
#: iteration cap (those of ``kinematics.forward_kinematics``)
_FK_TOLERANCE = 1e-12
_FK_ITERATIONS = 30


class CrossheadData(MechanismData):
    """Buffers of one Crosshead model: the leg table and the kernels' outputs."""

    def __init__(self, model: RobotModel):
        super().__init__(4, 3)
        self.packed = model.packed
        self.table = np.empty((4, k.L_SIZE))


class CrossheadMechanism(Mechanism):
    name = "crosshead"
    drives = tuple(Coordinate(f"drive_{i}", "rad") for i in range(1, 5))
    drive_kind = "rotary"
    task = (Coordinate("x", "m"), Coordinate("y", "m"), Coordinate("psi", "rad"))
    geometry_fields = GEOMETRY_FIELDS
    datum = DATUM
    geometry_docs = {
        "base_x": "drive pivots A_i, x [m]", "base_y": "drive pivots A_i, y [m]",
        "outer_length": "drive (outer) arm lengths [m]", "inner_length": "passive (inner) arm lengths [m]",
        "platform_x": "attachment points B_i in the platform frame, x [m]",
        "platform_y": "attachment points B_i in the platform frame, y [m]",
        "encoder_offset": "encoder reading minus true arm angle [rad]",
    }
    task_scale = (1.0, 1.0, 0.1)
    #: the well-conditioned workspace of DESIGN §4 plus a margin [m, m, rad]
    soft_limits = ((-0.12, -0.12, -0.6), (0.12, 0.12, 0.6))
    margin_thresholds = {"leg_margin": 0.2, "platform_margin": 0.15, "inverse_condition": 0.15}

    # -- files ------------------------------------------------------------------------------
    def robot_from_dict(self, data: Mapping[str, Any]) -> RobotModel:
        return RobotModel.from_dict(data)

    def default_robot(self) -> RobotModel:
        return load_robot()

    def load_plant(self, path: str | Path | None = None, **overrides: Any):
        from .plant import load_plant
        return load_plant(path, **overrides)

    def plant_from_dict(self, data: Mapping[str, Any], *, base_dir: Path | None = None):
        from .plant import plant_from_dict
        return plant_from_dict(data, base_dir=base_dir)

    def generate_plant(self, nominal: Any = None, *, seed: int = 0, **deviations: Any):
        from .plant import generate_plant
        return generate_plant(nominal, seed=seed, **deviations)

    def create_plant_simulator(self, plant: Any, *, period: float = 0.002, substeps: int | None = None,
                               initial_pose=None, initial_velocity=None):
        from .plant_simulator import PlantSimulator
        return PlantSimulator(plant, period=period, substeps=substeps,
                              initial_pose=self.home_pose(plant.model) if initial_pose is None else initial_pose,
                              initial_velocity=np.zeros(3) if initial_velocity is None else initial_velocity)

    def home_pose(self, model: RobotModel) -> np.ndarray:
        return np.zeros(3)

    # -- geometry vector -------------------------------------------------------------------
    def geometry_vector(self, model: RobotModel) -> np.ndarray:
        return model.geometry.to_vector()

    def with_geometry_vector(self, model: RobotModel, vector: np.ndarray) -> RobotModel:
        return model.with_geometry(Geometry.from_vector(vector, elbow=model.geometry.elbow))

    # -- kinematics and dynamics -------------------------------------------------------------
    def inverse_kinematics(self, model: RobotModel, pose) -> np.ndarray:
        return inverse_kinematics(model.geometry, pose).drive_angles

    def forward_kinematics(self, model: RobotModel, readings, guess=None) -> FKResult:
        return forward_kinematics(model.geometry, readings, guess)

    def create_data(self, model: RobotModel) -> CrossheadData:
        return CrossheadData(model)

    def kinematics_into(self, model: RobotModel, data: MechanismData, pose, velocity=None) -> bool:
        assert isinstance(data, CrossheadData)
        t = data.table
        if k.leg_table(data.packed, np.asarray(pose, dtype=float), t) or k.singular_or_drives(t, SINGULAR_COS,
                                                                                          data.drive_positions):
            return False
        k.jacobian_from_table(t, data.jacobian)
        if velocity is not None:
            k.jdot_qdot_from_table(data.packed, t, data.jacobian, np.asarray(velocity, dtype=float),
                                   data.drive_rates, data.jdot_qdot)
        return True

    def forward_kinematics_warm(self, model: RobotModel, readings, guess, pose_out: np.ndarray,
                                residual_out: np.ndarray) -> bool:
        it = k.forward_kinematics_lm(packed_geometry(model.geometry), readings, guess, _FK_ITERATIONS,
                                     _FK_TOLERANCE, pose_out, residual_out)
        return bool(it > 0)

    def leg_residuals(self, model: RobotModel, readings, pose) -> np.ndarray:
        """Inner-arm length error per leg: |B_i - C_i| - inner_length_i, C_i from the reading."""
        g = model.geometry
        phi = np.asarray(readings, dtype=float)
        present = np.isfinite(phi)
        b = inverse_kinematics(g, pose).platform_points
        arm = np.where(present, phi, 0.0) - g.encoder_offset
        elbow_x = g.base_x + g.outer_length * np.cos(arm)
        elbow_y = g.base_y + g.outer_length * np.sin(arm)
        length = np.hypot(b[:, 0] - elbow_x, b[:, 1] - elbow_y)
        return np.where(present, length - g.inner_length, 0.0)

    def cold_start_poses(self, model: RobotModel) -> list[np.ndarray]:
        return [q.copy() for q in COLD_STARTS]

    def dynamics_into(self, model: RobotModel, data: MechanismData, pose, velocity) -> bool:
        assert isinstance(data, CrossheadData)
        q = np.asarray(pose, dtype=float)
        qd = np.asarray(velocity, dtype=float)
        bad = k.dynamics_terms(data.packed, q, qd, data.table, data.jacobian, data.drive_rates, data.jdot_qdot,
                               data.mass, data.bias, data.gravity)
        return not (bad or k.singular_or_drives(data.table, SINGULAR_COS, data.drive_positions))

    def friction(self, model: RobotModel, drive_rates) -> np.ndarray:
        return friction(model, drive_rates)

    def effort_limit(self, model: RobotModel) -> np.ndarray:
        return model.drives.torque_limit.copy()

    def encoder_resolution(self, model: RobotModel) -> float:
        return float(model.encoder_resolution)

    def energy(self, model: RobotModel, pose, velocity) -> float:
        return kinetic_energy(model, pose, velocity) + gravity_potential(model, pose)

    def workspace_margin(self, model: RobotModel, pose) -> tuple[float, str]:
        c = pose_conditioning(model.geometry, pose)
        leg = int(np.argmin(c.leg_distance))
        return float(c.leg_distance[leg]), f"leg {leg + 1} stretched or folded"

    def frame_pose(self, pose) -> tuple[np.ndarray, float]:
        q = np.asarray(pose, dtype=float)
        return np.array([q[0], q[1], 0.0]), float(q[2])

    def task_from_frame(self, position: np.ndarray, yaw: float) -> np.ndarray:
        return np.array([float(position[0]), float(position[1]), float(yaw)])

    def inverse_kinematics_batch(self, model: RobotModel, poses) -> tuple[np.ndarray, np.ndarray]:
        return drive_angles_batch(model.geometry, poses)

    def inverse_dynamics_batch(self, model: RobotModel, poses, velocities, accelerations, in_use=None) -> np.ndarray:
        return inverse_dynamics_batch(model, poses, velocities, accelerations, in_use=in_use)

    def margin_figures(self, model: RobotModel, pose) -> dict[str, MarginFigure]:
        """Leg margin (|sin| between outer and inner arm, the worst leg), platform margin
        (inverse condition of the constraint matrix) and the inverse condition of
        J diag(1, 1, 1/r) (``workspace.pose_conditioning``)."""
        c = pose_conditioning(model.geometry, pose)
        leg = int(np.argmin(c.leg_margin))
        return {
            "leg_margin": MarginFigure(float(c.leg_margin[leg]), "margin",
                                       f"leg {leg + 1} is near stretched or folded"),
            "platform_margin": MarginFigure(c.platform_margin, "platform margin",
                                            "the platform is near a singularity"),
            "inverse_condition": MarginFigure(c.inverse_condition, "inverse condition",
                                              "the Jacobian is ill-conditioned"),
        }

    def markers(self, model: RobotModel, pose) -> list[np.ndarray]:
        """Each leg A-C-B, and the platform cross B1-B3, B2-B4."""
        ik = inverse_kinematics(model.geometry, pose)
        base = model.geometry.base
        lines = [np.column_stack([np.array([base[i], ik.elbows[i], ik.platform_points[i]]), np.zeros(3)])
                 for i in range(4)]
        b = np.column_stack([ik.platform_points, np.zeros(4)])
        return lines + [b[[0, 2]], b[[1, 3]]]


CROSSHEAD = CrossheadMechanism()
