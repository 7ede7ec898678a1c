"""Crosshead model library: geometry, kinematics, dynamics, redundancy and workspace analysis.

Plain Python (numpy, scipy, numba); no ROS imports, so every node and test can use it.
"""
from .dynamics import (
                       DynamicsTerms,
                       dynamics_terms,
                       forward_dynamics,
                       friction,
                       inverse_dynamics,
                       inverse_dynamics_batch,
                       kinetic_energy,
                       stable_substeps,
)
from .errors import CrossheadError, ForwardKinematicsError, GeometryError, UnreachablePoseError
from .geometry import (
                       DATUM,
                       DRIVE_NAMES,
                       GEOMETRY_FIELDS,
                       NUM_DRIVES,
                       Drives,
                       Geometry,
                       Inertia,
                       RobotModel,
                       datum_indices,
                       default_geometry,
                       load_robot,
                       save_robot,
)
from .kinematics import (
                       FKResult,
                       IKResult,
                       drive_angles,
                       drive_angles_batch,
                       forward_kinematics,
                       inverse_kinematics,
                       jacobian,
                       jacobian_dot,
                       velocity_from_drive_rates,
)
from .redundancy import internal_torque, min_norm_torques, null_space_direction, projector

__all__ = [name for name in dir() if not name.startswith("_")]
