"""The mechanism interface: what the suite needs to know about a parallel robot.

A mechanism is described once, in its own module: its drives (names, kind, units, limits),
its task coordinates (names, units), its geometry parameters (names, the layout of the
calibration vector, the datum) and the algorithms every node needs: inverse kinematics per
leg, forward kinematics from all drive readings, J and J_dot, the dynamics in task
coordinates, the workspace margins, the plant generator and simulator, and the markers.

Nodes and tools never ask how many drives there are; they ask the mechanism. The robot
YAML names its mechanism (``mechanism: crosshead``; a file without the key is a Crosshead),
and :func:`load_robot_file` returns the mechanism with the model.

Model/data split (as in Pinocchio and MuJoCo): a *model* is the immutable description of
one robot (a frozen dataclass of the mechanism's own kind); :meth:`Mechanism.create_data`
allocates the work buffers for it once, and the in-place methods (``kinematics_into``,
``dynamics_into``) fill them without allocating.

Conventions for every mechanism:

- drive positions phi (n,) as the encoders report them (offsets included), rates phi_dot;
  task pose q (m,) and its rates q_dot; ``phi_dot = J(q) q_dot``, J is (n, m);
- dynamics in task coordinates: ``M(q) q_ddot + c(q, q_dot) = g(q) + J^T (u - f(phi_dot))``
  with u the drive efforts (n,) and f the drive friction;
- the degree of redundancy is n - m (the Crosshead 1, the Delta 3-PRS 0).

To add a mechanism: write one module with a :class:`Mechanism` subclass and add one line to
``_REGISTRY`` below.
"""
from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import GeometryError

#: name -> "module:attribute" of the mechanism instance (imported on first use).
_REGISTRY: dict[str, str] = {
    "crosshead": "crosshead_model.crosshead_mechanism:CROSSHEAD",
    "delta_3prs": "crosshead_model.delta_3prs:DELTA_3PRS",
}
DEFAULT_MECHANISM = "crosshead"

DRIVE_KINDS = ("rotary", "prismatic")
#: units of a drive's position, velocity and effort by its kind (sensor_msgs/JointState).
DRIVE_UNITS = {"rotary": ("rad", "rad/s", "N m"), "prismatic": ("m", "m/s", "N")}


@dataclass(frozen=True)
class Coordinate:
    """One named coordinate and its unit (a task coordinate or a drive)."""

    name: str
    unit: str


@dataclass(frozen=True)
class FKResult:
    """Forward kinematics from all drive readings.

    Attributes:
        pose: (m,) task coordinates.
        residual: per-leg residual of the loop-closure equations at the pose, (n,) [m];
            ~0 for consistent readings, its norm measures their inconsistency.
        iterations: solver iterations used.
        converged: the solution is the robot's assembly mode and the solver converged.
    """

    pose: np.ndarray
    residual: np.ndarray
    iterations: int
    converged: bool

    @property
    def residual_norm(self) -> float:
        return float(np.linalg.norm(self.residual))


@dataclass(frozen=True)
class MarginFigure:
    """One workspace figure at a pose, 0..1 with 1 far from trouble (see
    :meth:`Mechanism.margin_figures`).

    Attributes:
        value: the figure. label: what it is, in words ("leg margin").
        problem: what a too-small value means at this pose ("leg 2 is near stretched or folded").
    """

    value: float
    label: str
    problem: str


@dataclass(frozen=True)
class DynamicsTerms:
    """The terms of the equations of motion at one state (see the module docstring).

    Attributes:
        mass: M (m, m). bias: c (m,). gravity: g (m,).
        jacobian: J (n, m). drive_rates: phi_dot = J q_dot (n,).
        jdot_qdot: J_dot q_dot (n,), so phi_ddot = J q_ddot + jdot_qdot.
    """

    mass: np.ndarray
    bias: np.ndarray
    gravity: np.ndarray
    jacobian: np.ndarray
    drive_rates: np.ndarray
    jdot_qdot: np.ndarray


class MechanismData:
    """Work buffers of one model, allocated once by :meth:`Mechanism.create_data`.

    The in-place methods write: ``drive_positions`` (n,) (encoder readings of the pose),
    ``jacobian`` (n, m), ``drive_rates`` (n,), ``jdot_qdot`` (n,), ``mass`` (m, m),
    ``bias`` (m,), ``gravity`` (m,). A mechanism may add buffers of its own.
    """

    def __init__(self, num_drives: int, num_task: int):
        self.drive_positions = np.zeros(num_drives)
        self.jacobian = np.zeros((num_drives, num_task))
        self.drive_rates = np.zeros(num_drives)
        self.jdot_qdot = np.zeros(num_drives)
        self.mass = np.zeros((num_task, num_task))
        self.bias = np.zeros(num_task)
        self.gravity = np.zeros(num_task)


class Mechanism(ABC):
    """One kind of parallel robot. Instances are stateless and shared (one per mechanism).

    Class attributes a subclass sets:
        name: the registry name (``mechanism:`` in the robot YAML).
        drives: the drive coordinates (names and position units).
        drive_kind: one of ``DRIVE_KINDS``.
        task: the task coordinates (names and units).
        geometry_fields: the per-drive geometry fields in the order of the calibration
            vector (field-major: all drives of the first field, then the next field).
        datum: the (field, drive index) pairs taken as measured by calibration.
        task_scale: see above; the estimator's step tolerances use it.
        gain_defaults: see above.
        margin_thresholds: the figures of :meth:`margin_figures` with their default
            planner thresholds (planner parameters of the same names, e.g. ``leg_margin``).
        holds_with_brakes: True when zero drive effort lets the robot move (a vertical axis
            under gravity): its drives hold the pose with brakes when disabled.
    """

    name: str = ""
    drives: tuple[Coordinate, ...] = ()
    drive_kind: str = "rotary"
    task: tuple[Coordinate, ...] = ()
    geometry_fields: tuple[str, ...] = ()
    datum: tuple[tuple[str, int], ...] = ()
    #: one line per geometry field: what it is, with its unit (parameter descriptions)
    geometry_docs: Mapping[str, str] = {}
    holds_with_brakes: bool = False
    #: per task coordinate, the length [m] one unit stands for: (1, 1, 0.1) makes the
    #: Crosshead's psi comparable to a length at the platform radius
    task_scale: tuple[float, ...] = ()
    #: strategy name -> gain name -> default value for this mechanism (where the strategy's
    #: own default, tuned for another robot, does not fit)
    gain_defaults: Mapping[str, Mapping[str, Any]] = {}
    #: the controller's default soft workspace box (lower, upper), each (m,): references
    #: beyond it are clamped
    soft_limits: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
    #: the names of ``margin_figures`` and the planner's default threshold of each
    margin_thresholds: Mapping[str, float] = {}

    # -- sizes and names -----------------------------------------------------------------
    @property
    def num_drives(self) -> int:
        return len(self.drives)

    @property
    def num_task(self) -> int:
        return len(self.task)

    @property
    def redundancy(self) -> int:
        """Degree of actuation redundancy n - m."""
        return self.num_drives - self.num_task

    @property
    def drive_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.drives)

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.task)

    @property
    def drive_units(self) -> tuple[str, str, str]:
        """(position, velocity, effort) units of every drive."""
        return DRIVE_UNITS[self.drive_kind]

    @property
    def num_parameters(self) -> int:
        """Length of the geometry (calibration) vector."""
        return len(self.geometry_fields) * self.num_drives

    def datum_indices(self) -> np.ndarray:
        """Indices of the datum quantities in the geometry vector."""
        return np.array([self.geometry_fields.index(f) * self.num_drives + i for f, i in self.datum], dtype=int)

    # -- robot and plant files -------------------------------------------------------------
    @abstractmethod
    def robot_from_dict(self, data: Mapping[str, Any]) -> Any:
        """The model described by a robot YAML mapping (GeometryError names a bad field)."""

    @abstractmethod
    def default_robot(self) -> Any:
        """The mechanism's default robot model."""

    @abstractmethod
    def load_plant(self, path: str | Path | None = None, **overrides: Any) -> Any:
        """A plant file of this mechanism (``None``: its default plant)."""

    @abstractmethod
    def plant_from_dict(self, data: Mapping[str, Any], *, base_dir: Path | None = None) -> Any:
        """The plant of a plant YAML mapping (``nominal`` relative to ``base_dir``)."""

    @abstractmethod
    def generate_plant(self, nominal: Any = None, *, seed: int = 0, **deviations: Any) -> Any:
        """A plant drawn from ``nominal`` with seeded deviations that respect the datum."""

    @abstractmethod
    def create_plant_simulator(self, plant: Any, *, period: float = 0.002, substeps: int | None = None,
                               initial_pose=None, initial_velocity=None) -> Any:
        """A fixed-step simulator of ``plant`` (the interface of ``crosshead_sim``'s PlantSimulator)."""

    @abstractmethod
    def home_pose(self, model: Any) -> np.ndarray:
        """The home pose (m,)."""

    # -- geometry vector --------------------------------------------------------------------
    @abstractmethod
    def geometry_vector(self, model: Any) -> np.ndarray:
        """The geometry (calibration) vector of a model, (num_parameters,)."""

    @abstractmethod
    def with_geometry_vector(self, model: Any, vector: np.ndarray) -> Any:
        """A copy of the model with its geometry replaced by ``vector``."""

    def geometry_parameters(self, model: Any) -> dict[str, list[float]]:
        """The ``geometry.<field>`` ROS parameters of a model, each a list of num_drives doubles."""
        v = self.geometry_vector(model)
        n = self.num_drives
        return {f"geometry.{f}": [float(x) for x in v[k * n:(k + 1) * n]] for k, f in enumerate(self.geometry_fields)}

    def with_geometry_parameters(self, model: Any, params: Mapping[str, Any]) -> Any:
        """A copy with some ``geometry.*`` parameters replaced (GeometryError on a bad one)."""
        v = self.geometry_vector(model).copy()
        n = self.num_drives
        for key, value in params.items():
            name = key.removeprefix("geometry.")
            if name not in self.geometry_fields:
                raise GeometryError(f"unknown geometry parameter {key} "
                                    f"(expected geometry.{{{', '.join(self.geometry_fields)}}})")
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise GeometryError(f"{key} must be numbers, got {value!r}") from None
            if arr.shape != (n,):
                raise GeometryError(f"{key} must have {n} entries, got {arr.size if arr.ndim == 1 else arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise GeometryError(f"{key} must be finite, got {arr.tolist()}")
            k = self.geometry_fields.index(name)
            v[k * n:(k + 1) * n] = arr
        return self.with_geometry_vector(model, v)

    # -- kinematics -------------------------------------------------------------------------
    @abstractmethod
    def inverse_kinematics(self, model: Any, pose) -> np.ndarray:
        """Drive readings (n,) at a pose, as the encoders report them (offsets included).

        Raises:
            UnreachablePoseError: a leg cannot be assembled (the message names the leg).
        """

    @abstractmethod
    def forward_kinematics(self, model: Any, readings, guess=None) -> FKResult:
        """The pose from all n drive readings (least squares when n > m); ``guess=None`` is
        a cold start. Raises ForwardKinematicsError when no pose in the assembly mode fits."""

    @abstractmethod
    def kinematics_into(self, model: Any, data: MechanismData, pose, velocity=None) -> bool:
        """Fill data.drive_positions and jacobian, and with a velocity also drive_rates and
        jdot_qdot; False if the pose is unreachable."""

    def forward_kinematics_warm(self, model: Any, readings, guess, pose_out: np.ndarray,
                                residual_out: np.ndarray) -> bool:
        """A warm-started solve near ``guess`` into the out arrays, without the cold-start
        search or assembly-mode check (the caller accepts it only for a small step);
        False if it did not converge."""
        from .errors import ForwardKinematicsError
        try:
            fk = self.forward_kinematics(model, readings, guess)
        except ForwardKinematicsError:
            return False
        pose_out[:] = fk.pose
        residual_out[:] = fk.residual
        return fk.converged

    @abstractmethod
    def leg_residuals(self, model: Any, readings, pose) -> np.ndarray:
        """The loop-closure residual of each leg (n,) [m] for drive readings at a pose, the
        quantity FK minimises; NaN readings give 0 for their leg."""

    @abstractmethod
    def cold_start_poses(self, model: Any) -> list[np.ndarray]:
        """Starting poses of a search without a previous pose, home first."""

    @abstractmethod
    def dynamics_into(self, model: Any, data: MechanismData, pose, velocity) -> bool:
        """Fill the kinematics buffers and data.mass, bias, gravity; False if unreachable."""

    @abstractmethod
    def friction(self, model: Any, drive_rates) -> np.ndarray:
        """Drive friction efforts (n,) at the drive rates."""

    @abstractmethod
    def effort_limit(self, model: Any) -> np.ndarray:
        """Drive effort limits (n,) [N m or N]."""

    @abstractmethod
    def encoder_resolution(self, model: Any) -> float:
        """One encoder count [rad or m]."""

    @abstractmethod
    def workspace_margin(self, model: Any, pose) -> tuple[float, str]:
        """(margin, what limits it) at a pose: > 0 inside the workspace, <= 0 outside;
        the margin is a distance [m] to the nearest limit (stroke, singularity, box)."""

    @abstractmethod
    def margin_figures(self, model: Any, pose) -> dict[str, MarginFigure]:
        """The figures named in ``margin_thresholds`` at a reachable pose (the planner refuses
        a path where one falls below its threshold; the controller may report them)."""

    @abstractmethod
    def energy(self, model: Any, pose, velocity) -> float:
        """Kinetic plus gravitational potential energy [J]."""

    @abstractmethod
    def task_from_frame(self, position: np.ndarray, yaw: float) -> np.ndarray:
        """The task pose (m,) of a platform frame (position (3,) [m], yaw [rad]); the inverse
        of :meth:`frame_pose` (reads ``ground_truth/pose`` and pose requests)."""

    @abstractmethod
    def markers(self, model: Any, pose) -> list[np.ndarray]:
        """Polylines that draw the robot at a pose, each (k, 3) [m] (z = 0 for a planar robot)."""

    @abstractmethod
    def frame_pose(self, pose) -> tuple[np.ndarray, float]:
        """The platform frame of a task pose: position (3,) [m] and yaw about z [rad]
        (what ``ground_truth/pose`` and the markers show)."""

    # -- allocating conveniences built on the in-place methods ------------------------------------
    def create_data(self, model: Any) -> MechanismData:
        return MechanismData(self.num_drives, self.num_task)

    def jacobian(self, model: Any, pose) -> np.ndarray:
        data = self.create_data(model)
        if not self.kinematics_into(model, data, pose):
            self.raise_unreachable(model, pose)
        return data.jacobian.copy()

    def jacobian_dot(self, model: Any, pose, velocity, *, step: float = 1e-7) -> np.ndarray:
        """J_dot (n, m) at (pose, velocity) by central differences of J along the velocity."""
        q = np.asarray(pose, dtype=float)
        v = np.asarray(velocity, dtype=float)
        return (self.jacobian(model, q + step * v) - self.jacobian(model, q - step * v)) / (2.0 * step)

    def dynamics_terms(self, model: Any, pose, velocity) -> DynamicsTerms:
        data = self.create_data(model)
        if not self.dynamics_into(model, data, pose, velocity):
            self.raise_unreachable(model, pose)
        return DynamicsTerms(data.mass.copy(), data.bias.copy(), data.gravity.copy(), data.jacobian.copy(),
                             data.drive_rates.copy(), data.jdot_qdot.copy())

    def forward_dynamics(self, model: Any, pose, velocity, efforts) -> np.ndarray:
        """q_ddot (m,) under drive efforts (n,)."""
        t = self.dynamics_terms(model, pose, velocity)
        u = np.asarray(efforts, dtype=float) - self.friction(model, t.drive_rates)
        return np.linalg.solve(t.mass, t.gravity - t.bias + t.jacobian.T @ u)

    def inverse_dynamics(self, model: Any, pose, velocity, acceleration, in_use=None) -> np.ndarray:
        """Minimum-norm drive efforts (n,) (friction included) for q_ddot (the unique ones when n = m).

        ``in_use`` (n,) bool: the drives that carry the load (default all); the others are
        commanded zero, and the rest carry the force and those drives' friction.
        """
        t = self.dynamics_terms(model, pose, velocity)
        force = t.mass @ np.asarray(acceleration, dtype=float) + t.bias - t.gravity
        fric = self.friction(model, t.drive_rates)
        if in_use is None:
            u, *_ = np.linalg.lstsq(t.jacobian.T, force, rcond=None)
            return u + fric
        use = self._drive_mask(in_use)
        force = force + t.jacobian[~use].T @ fric[~use]
        out = np.zeros(self.num_drives)
        u, *_ = np.linalg.lstsq(t.jacobian[use].T, force, rcond=None)
        out[use] = u + fric[use]
        return out

    def _drive_mask(self, in_use) -> np.ndarray:
        use = np.asarray(in_use, dtype=bool).reshape(-1)
        if use.shape != (self.num_drives,):
            raise ValueError(f"in_use must name the {self.num_drives} drives, got shape {use.shape}")
        if use.sum() < self.num_task:
            raise ValueError(f"at least {self.num_task} drives must carry the {self.num_task} task coordinates, "
                             f"got {int(use.sum())}")
        return use

    def inverse_kinematics_batch(self, model: Any, poses) -> tuple[np.ndarray, np.ndarray]:
        """Drive readings (N, n) for poses (N, m) and a reachable mask (N,); unreachable rows NaN."""
        from .errors import UnreachablePoseError
        qs = np.asarray(poses, dtype=float)
        out = np.full((qs.shape[0], self.num_drives), np.nan)
        ok = np.zeros(qs.shape[0], dtype=bool)
        for row, q in enumerate(qs):
            try:
                out[row] = self.inverse_kinematics(model, q)
                ok[row] = True
            except UnreachablePoseError:
                pass
        return out, ok

    def inverse_dynamics_batch(self, model: Any, poses, velocities, accelerations, in_use=None) -> np.ndarray:
        """:meth:`inverse_dynamics` for N samples (N, m) each -> (N, n); unreachable rows NaN."""
        from .errors import UnreachablePoseError
        qs = np.asarray(poses, dtype=float)
        out = np.full((qs.shape[0], self.num_drives), np.nan)
        for row in range(qs.shape[0]):
            try:
                out[row] = self.inverse_dynamics(model, qs[row], velocities[row], accelerations[row], in_use)
            except UnreachablePoseError:
                pass
        return out

    def raise_unreachable(self, model: Any, pose) -> None:
        """Raise UnreachablePoseError for a pose an in-place method found unreachable, with
        inverse kinematics' reason (the leg and why) when it has one."""
        self.inverse_kinematics(model, pose)
        from .errors import UnreachablePoseError
        raise UnreachablePoseError(f"pose {np.asarray(pose).tolist()} is unreachable")


#: Gauss-Newton of the FK of a subset of the drives: iterations, and the step [m, or rad
#: times the mechanism's task scale] below which it has converged.
SUBSET_FK_ITERATIONS = 30
SUBSET_FK_TOLERANCE = 1e-12


def subset_pose(mech: Mechanism, model: Any, data: MechanismData, readings: np.ndarray, use: np.ndarray,
                start: np.ndarray) -> np.ndarray | None:
    """The pose whose drive positions match the readings of the drives ``use`` (least squares
    when more than the task's degrees of freedom), by Gauss-Newton from ``start``; None if it
    does not converge (or leaves the workspace)."""
    scale = np.asarray(mech.task_scale, dtype=float) if mech.task_scale else np.ones(mech.num_task)
    rotary = mech.drive_kind == "rotary"
    q = np.array(start, dtype=float)
    for _ in range(SUBSET_FK_ITERATIONS):
        if not mech.kinematics_into(model, data, q):
            return None
        diff = readings[use] - data.drive_positions[use]
        if rotary:
            diff = (diff + np.pi) % (2.0 * np.pi) - np.pi       # readings are continuous, IK may wrap
        rows = data.jacobian[use]
        try:
            dq = (np.linalg.solve(rows, diff) if rows.shape[0] == rows.shape[1]
                  else np.linalg.lstsq(rows, diff, rcond=None)[0])
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(dq)):
            return None
        q += dq
        if np.linalg.norm(dq * scale) < SUBSET_FK_TOLERANCE:
            return q
    return None


# -- registry -----------------------------------------------------------------------------------
def mechanism_names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def get_mechanism(name: str) -> Mechanism:
    """The registered mechanism ``name`` (GeometryError listing the known ones otherwise)."""
    if name not in _REGISTRY:
        raise GeometryError(f"unknown mechanism {name!r} (known: {', '.join(mechanism_names())})")
    module_name, attr = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(module_name), attr)


def mechanism_of(model: Any) -> Mechanism:
    """The mechanism a model belongs to (every model has a ``mechanism`` name)."""
    return get_mechanism(getattr(model, "mechanism", DEFAULT_MECHANISM))


def robot_from_dict(data: Mapping[str, Any]) -> Any:
    """The model of a robot YAML mapping, of the mechanism its ``mechanism:`` key names."""
    if not isinstance(data, Mapping):
        raise GeometryError(f"robot must be a mapping, got {type(data).__name__}")
    name = data.get("mechanism", DEFAULT_MECHANISM)
    return get_mechanism(str(name)).robot_from_dict(data)


def load_robot_file(path: str | Path | None = None, *, mechanism: str | None = None) -> Any:
    """Load a robot YAML of any mechanism; ``None`` loads the default robot of ``mechanism``
    (the Crosshead when that is None too). A file whose mechanism differs from a given
    ``mechanism`` is refused."""
    from .geometry import read_yaml_mapping
    if path is None:
        return get_mechanism(mechanism or DEFAULT_MECHANISM).default_robot()
    data = read_yaml_mapping(Path(path), "robot file")
    named = str(data.get("mechanism", DEFAULT_MECHANISM))
    if mechanism is not None and named != mechanism:
        raise GeometryError(f"{path}: the robot file describes mechanism {named!r}, not {mechanism!r}")
    try:
        return robot_from_dict(data)
    except GeometryError as exc:
        raise GeometryError(f"{path}: {exc}") from None


def _file_mechanism(data: Mapping[str, Any], base_dir: Path | None) -> str | None:
    """The mechanism a plant mapping names: its ``mechanism`` key, or its nominal robot file's."""
    from .geometry import read_yaml_mapping
    if "mechanism" in data:
        return str(data["mechanism"])
    nominal = data.get("nominal", "default")
    if nominal in (None, "default"):
        return None
    path = Path(nominal)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    return str(read_yaml_mapping(path, "robot file").get("mechanism", DEFAULT_MECHANISM))


def plant_mechanism(path: str | Path | None = None, mechanism: str | None = None) -> Mechanism:
    """The mechanism of a plant file (its ``mechanism`` key, or its nominal robot file's; a
    file with neither is a Crosshead's), or of ``mechanism`` for the default plant; a file of
    another mechanism than a given one is refused (GeometryError)."""
    from .geometry import read_yaml_mapping
    if path is None:
        return get_mechanism(mechanism or DEFAULT_MECHANISM)
    path = Path(path)
    named = _file_mechanism(read_yaml_mapping(path, "plant file"), path.parent) or DEFAULT_MECHANISM
    if mechanism is not None and named != mechanism:
        raise GeometryError(f"{path}: the plant file describes mechanism {named!r}, not {mechanism!r}")
    return get_mechanism(named)


def load_plant_file(path: str | Path | None = None, *, mechanism: str | None = None, **overrides: Any) -> Any:
    """Load a plant YAML of any mechanism (see :func:`plant_mechanism`); ``None`` loads the
    default plant of ``mechanism``; ``overrides`` replace keys of the file."""
    from .geometry import read_yaml_mapping
    mech = plant_mechanism(path, mechanism)
    if path is None:
        return mech.load_plant(None, **overrides)
    path = Path(path)
    data = {k: v for k, v in read_yaml_mapping(path, "plant file").items() if k != "mechanism"}
    return mech.plant_from_dict({**data, **overrides}, base_dir=path.parent)
