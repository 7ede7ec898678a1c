"""Drive backends: what the sim node drives (DESIGN §6).

The sim node is a drive node with a backend. The interface mirrors the ros2_control
``hardware_interface::SystemInterface`` life cycle and loop:

=====================  ======================================================================
ros2_control           here
=====================  ======================================================================
``on_init``/``on_configure``  ``configure(settings)``: read and check settings, open devices
``on_activate``        ``activate()``: start delivering torque (the drives are enabled)
``read(time, period)`` ``read(t, dt) -> (positions, velocities, efforts)``, one per drive
``write(time, period)`` ``write(t, dt, torques) -> saturated mask``: efforts act over
                       [t, t + dt)
``on_deactivate``      ``deactivate()``: stop delivering torque
=====================  ======================================================================

Per control period the node calls ``write(t_k, Ts, u_k)`` then ``read(t_k + Ts, Ts)`` and
publishes the reading stamped t_{k+1}. Times are sim times [s] chosen by the node (its own
step counter), never the wall clock.

The ``simulated`` backend (default) wraps the plant simulator of the plant's mechanism
(``Mechanism.create_plant_simulator``; the Crosshead's is
:class:`~crosshead_model.plant_simulator.PlantSimulator`): ``write`` integrates the plant
over one period with the torques held (zero-order hold), ``read`` returns the encoders,
rates and torques the drives report for the current state. The plant file's faults
(``crosshead_model.plant.DriveFault``) act in the plant: what the drives deliver, and what
they report (a failed drive's effort per the plant's ``failed_effort``, NaN readings during
an encoder dropout).

Plugging in a real drive bridge
-------------------------------
1. Subclass :class:`DriveBackend` in any importable module, e.g. ``my_drives/ethercat.py``::

       class EtherCatBackend(DriveBackend):
           OPTIONS = {"interface": ("eth0", "network interface of the EtherCAT master")}

           def configure(self, settings):
               self._master = open_master(settings.options["interface"])
           def activate(self):
               self._master.enable_drives()
           def read(self, t, dt):
               return self._master.encoders(), self._master.rates(), self._master.torques()
           def write(self, t, dt, torques):
               self._master.set_torques(torques)
               return np.abs(torques) > self.torque_limit
           def deactivate(self):
               self._master.disable_drives()

   ``read`` of a real backend blocks until the sample of time ``t`` is there (or returns
   the latest one); ``write`` returns after handing the torques over.
2. Register it: ``register_backend("ethercat", "my_drives.ethercat:EtherCatBackend")``
   (for example from a small wrapper of ``crosshead_sim.sim_node.main``), and start the node
   with ``-p backend:=ethercat``. Each entry of ``OPTIONS`` becomes a node parameter
   ``backend_options.<name>`` (string) whose value arrives in ``settings.options``.
3. Nothing else changes: topics, lockstep and free-run, watchdog and diagnostics are the
   node's. A robot already running ros2_control (joint_state_broadcaster plus an effort
   forward command controller) needs no backend at all: remap ``joint_states`` and
   ``effort_controller/commands`` to its topics.

Optional capabilities (a real backend may leave the defaults): ``ground_truth`` (the true
pose, only a simulation knows it; ``None`` otherwise), ``markers`` (polylines of the robot),
``reset`` (put the robot back at a pose), ``check_pose`` (is a pose admissible).
"""
from __future__ import annotations

import abc
import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crosshead_model.errors import CrossheadError, GeometryError, UnreachablePoseError
from crosshead_model.geometry import DRIVE_NAMES
from crosshead_model.mechanism import load_plant_file, mechanism_of
from crosshead_model.plant import VELOCITY_SOURCES
from crosshead_model.plant_simulator import PlantError


class BackendError(CrossheadError, RuntimeError):
    """A backend cannot be made, configured or driven; the message says which setting or why.

    Attributes:
        field: the setting (node parameter) at fault, or None.
    """

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class BackendSettings:
    """What the node hands a backend in ``configure``.

    Attributes:
        period: control period Ts [s].
        substeps: integrator substeps per period, None for automatic (simulation only).
        plant_file: plant YAML path, "" for the default plant (simulation only).
        seed: overrides the plant file's seed when >= 0 (simulation only).
        initial_pose: the task pose where the robot starts (simulation only); None: the
            mechanism's home pose.
        options: backend-specific settings by name (see ``DriveBackend.OPTIONS``).
        mechanism: the robot's mechanism; "" = the plant file's (or the Crosshead).
    """

    period: float = 0.002
    substeps: int | None = None
    plant_file: str = ""
    seed: int = -1
    initial_pose: tuple[float, ...] | None = None
    options: Mapping[str, str] = field(default_factory=dict)
    mechanism: str = ""


class DriveBackend(abc.ABC):
    """The drives as the node sees them (see the module docstring for the life cycle).

    Class attributes:
        OPTIONS: backend-specific settings, name -> (default string, description); the node
            declares each as the parameter ``backend_options.<name>``.
    """

    OPTIONS: Mapping[str, tuple[str, str]] = {}
    joint_names: tuple[str, ...] = DRIVE_NAMES

    @abc.abstractmethod
    def configure(self, settings: BackendSettings) -> None:
        """Read and check settings; raise BackendError naming the bad setting."""

    @abc.abstractmethod
    def activate(self) -> None:
        """Start delivering torque."""

    @abc.abstractmethod
    def read(self, t: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sample at time t [s]: encoder positions, velocities, efforts, one per drive (SI units)."""

    @abc.abstractmethod
    def write(self, t: float, dt: float, torques: np.ndarray) -> np.ndarray:
        """Apply efforts (one per drive) over [t, t + dt); return the bool mask of drives saturated.

        Raises:
            BackendError: the drives cannot follow (a simulated plant left its workspace, a
                real drive faulted); the node stops driving and reports it.
        """

    @abc.abstractmethod
    def deactivate(self) -> None:
        """Stop delivering torque."""

    @property
    @abc.abstractmethod
    def torque_limit(self) -> np.ndarray:
        """Per-drive effort limit [N m or N]."""

    # -- optional capabilities -------------------------------------------------------------
    def close(self) -> None:
        """Release the devices (after ``deactivate``); the backend is not used again."""
        return None

    def status(self) -> dict[str, str]:
        """What the backend knows of its drives, for /diagnostics (``backend.<key>``), e.g.
        each drive's state and last error code; empty by default."""
        return {}

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """True task pose and velocity, if the backend knows them (simulation)."""
        return None

    def markers(self) -> list[np.ndarray] | None:
        """Polylines that draw the robot as it is, each (k, 3) [m] (``Mechanism.markers``); None if unknown."""
        return None

    def check_pose(self, pose) -> str | None:
        """Why a pose cannot be an initial pose (None: it can)."""
        return None

    def reset(self, pose, t: float) -> None:
        """Put the robot at rest at a task pose with sim time t [s]."""
        raise BackendError(f"backend {type(self).__name__} cannot reset the robot")


class SimulatedBackend(DriveBackend):
    """The default backend: the simulated plant of a plant file, of its mechanism's simulator.

    A mechanism that falls under zero effort (``holds_with_brakes``: the Delta's vertical
    sliders) has its brakes engaged while the drives are disabled: the robot holds its pose.
    """

    OPTIONS = {"velocity_source": ("", "drive rates the drives report: 'true', or 'differenced' from "
                                       "successive encoder readings; '' = the plant file's")}

    def __init__(self) -> None:
        self.simulator: Any = None
        self.mechanism: Any = None
        self._active = False

    def configure(self, settings: BackendSettings) -> None:
        overrides = {"seed": int(settings.seed)} if settings.seed >= 0 else {}
        source = str(settings.options.get("velocity_source", "") or "")
        if source:
            if source not in VELOCITY_SOURCES:
                raise BackendError(f"backend_options.velocity_source must be one of "
                                   f"{', '.join(VELOCITY_SOURCES)} or empty, got {source!r}",
                                   "backend_options.velocity_source")
            overrides["velocity_source"] = source
        try:
            plant = load_plant_file(settings.plant_file or None, mechanism=settings.mechanism or None, **overrides)
        except GeometryError as exc:
            raise BackendError(f"plant_file {settings.plant_file or '(default plant)'}: {exc}",
                               "plant_file") from None
        self.mechanism = mech = mechanism_of(plant.model)
        self.joint_names = mech.drive_names
        n = mech.num_drives
        self._positions, self._velocities, self._efforts = np.zeros(n), np.zeros(n), np.zeros(n)
        pose = (mech.home_pose(plant.model) if settings.initial_pose is None
                else np.asarray(settings.initial_pose, dtype=float))
        reason = self._pose_problem(plant, pose)
        if reason:
            raise BackendError(f"initial_pose {pose.tolist()}: {reason}", "initial_pose")
        try:
            self.simulator = mech.create_plant_simulator(plant, period=settings.period, substeps=settings.substeps,
                                                         initial_pose=pose)
        except ValueError as exc:
            raise BackendError(str(exc), "substeps" if "substeps" in str(exc) else "period") from None
        self._set_brakes(True)
        self._refresh()

    def _pose_problem(self, plant, pose: np.ndarray) -> str | None:
        mech = self.mechanism
        if pose.shape != (mech.num_task,) or not np.all(np.isfinite(pose)):
            coords = ", ".join(f"{c.name} {c.unit}" for c in mech.task)
            return f"must be {mech.num_task} finite numbers [{coords}], got {pose.tolist()}"
        try:
            mech.inverse_kinematics(plant.model, pose)
        except UnreachablePoseError as exc:
            return f"unreachable: {exc.reason}"
        return None

    def _set_brakes(self, engaged: bool) -> None:
        if self.mechanism.holds_with_brakes:
            self.simulator.set_brakes(engaged)

    def _sim(self) -> Any:
        if self.simulator is None:
            raise BackendError("the simulated backend is not configured")
        return self.simulator

    def activate(self) -> None:
        self._sim()
        self._active = True
        self._set_brakes(False)

    def deactivate(self) -> None:
        self._active = False
        if self.simulator is not None:
            self._set_brakes(True)

    @property
    def torque_limit(self) -> np.ndarray:
        return self._sim().torque_limit

    @property
    def plant(self):
        """The simulated plant (its mechanism's plant spec)."""
        return self._sim().plant

    @property
    def faults(self) -> tuple:
        """The plant's faults (``crosshead_model.plant.DriveFault``, drives 0-based)."""
        return tuple(self._sim().plant.faults)

    def _refresh(self) -> None:
        # what the drives say they applied: a faulty drive may report its command
        self.simulator.read_into(self._positions, self._velocities, self._efforts, reported=True)

    def read(self, t: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The current state of the plant (t is the node's time of it; the plant keeps its own)."""
        return self._positions.copy(), self._velocities.copy(), self._efforts.copy()

    def write(self, t: float, dt: float, torques: np.ndarray) -> np.ndarray:
        sim = self._sim()
        if not self._active:
            torques = np.zeros(len(self._positions))     # a disabled drive delivers nothing
        if abs(dt - sim.period) > 1e-12:
            raise BackendError(f"the simulated plant steps by its period {sim.period} s, asked for {dt} s")
        step = sim.plant.torque_resolution
        if step > 0:
            torques = np.round(np.asarray(torques, dtype=float) / step) * step
        try:
            clipped = sim.step(torques)
        except PlantError as exc:
            raise BackendError(str(exc)) from None
        self._refresh()
        return clipped

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray]:
        sim = self._sim()
        return sim.pose, sim.velocity

    def markers(self) -> list[np.ndarray]:
        sim = self._sim()
        return self.mechanism.markers(sim.plant.model, sim.pose)

    def check_pose(self, pose) -> str | None:
        return self._pose_problem(self._sim().plant, np.asarray(pose, dtype=float))

    def reset(self, pose, t: float) -> None:
        reason = self.check_pose(pose)
        if reason:
            raise BackendError(f"reset pose {list(pose)}: {reason}", "initial_pose")
        self._sim().reset(pose, np.zeros(self.mechanism.num_task), time=t)
        self._refresh()


#: Backends by name: a class or "module:Class" (imported when chosen).
BACKENDS: dict[str, type[DriveBackend] | str] = {"simulated": SimulatedBackend,
                                                  "cia402": "crosshead_sim.cia402_backend:Cia402Backend"}


def register_backend(name: str, target: type[DriveBackend] | str) -> None:
    """Make a backend choosable by the node parameter ``backend``.

    Args:
        name: the parameter value that selects it.
        target: a DriveBackend subclass or "package.module:ClassName".
    """
    if not name or not isinstance(name, str):
        raise ValueError(f"backend name must be a non-empty string, got {name!r}")
    BACKENDS[name] = target


def backend_names() -> list[str]:
    """The registered backend names, sorted."""
    return sorted(BACKENDS)


def backend_class(name: str) -> type[DriveBackend]:
    """The backend class registered as ``name``.

    Raises:
        BackendError: unknown name (the message lists the valid ones) or the class cannot
            be imported.
    """
    try:
        target = BACKENDS[name]
    except KeyError:
        raise BackendError(f"unknown backend {name!r}; valid backends: {', '.join(backend_names())}",
                           "backend") from None
    if isinstance(target, str):
        module_name, _, attr = target.partition(":")
        try:
            target = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as exc:
            raise BackendError(f"backend {name!r} ({BACKENDS[name]}) cannot be loaded: {exc}", "backend") from None
    if not (isinstance(target, type) and issubclass(target, DriveBackend)):
        raise BackendError(f"backend {name!r} is not a DriveBackend subclass", "backend")
    return target


def make_backend(name: str) -> DriveBackend:
    """A new, unconfigured backend by registry name (see :func:`backend_class`)."""
    return backend_class(name)()
