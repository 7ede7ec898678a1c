"""The strategy protocol and the registry of control strategies by name.

A strategy turns one ``ControlInput`` (the state estimated from the encoders, the reference
and its preview, all at the stamp of the state being answered) into four drive torques. It
holds its own error states (integrators, previous command) and offers ``reset`` for bumpless
switching: after ``reset(inp, last_command)`` the next ``step`` continues from that command.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from crosshead_model.geometry import RobotModel


@dataclass
class ControlInput:
    """Everything a strategy may use at one control step.

    Attributes:
        time: stamp of the state being answered [s] (sim time; never the wall clock).
        period: control period Ts [s].
        pose, velocity: platform state estimated from the encoders (3,) each.
        drive_angles, drive_rates: the measured encoder readings and rates (4,) each.
        jacobian: J (4, 3) of the controller's model at ``pose``.
        ref_pose, ref_velocity, ref_acceleration: the reference at ``time`` (3,) each.
        preview: ``preview(steps, step_period) -> (poses, velocities, accelerations)``, each
            (steps, 3), the reference at time + k step_period for k = 1..steps.
        ref_drive_angles: IK of ``ref_pose`` with the controller's model (4,) (drive-space
            strategies use it as their set-point).
        ref_drive_rates: J(ref_pose) ref_velocity (4,).
        ref_drive_accelerations: J(ref_pose) ref_acceleration + J_dot ref_velocity (4,), or
            None when the caller does not provide it.
        torque_limit: the drive limit in force (4,) [N m], or None (the model's).

    ``drive_rates`` are the drives' reported rates, or J velocity when the drives report
    none (absent or NaN).
    """

    time: float
    period: float
    pose: np.ndarray
    velocity: np.ndarray
    drive_angles: np.ndarray
    drive_rates: np.ndarray
    jacobian: np.ndarray
    ref_pose: np.ndarray
    ref_velocity: np.ndarray
    ref_acceleration: np.ndarray
    preview: Callable[[int, float], tuple[np.ndarray, np.ndarray, np.ndarray]]
    ref_drive_angles: np.ndarray
    ref_drive_rates: np.ndarray
    ref_drive_accelerations: np.ndarray | None = None
    torque_limit: np.ndarray | None = None


@dataclass(frozen=True)
class GainSpec:
    """One tunable gain of a strategy, mirrored by the ROS parameter ``gains.<strategy>.<name>``.

    Attributes:
        default: the default value; a tuple for per-axis (3) or per-drive (4) gains.
        description: what it is, with its unit.
        low, high: the admissible range (inclusive) of every entry.
    """

    default: float | tuple[float, ...]
    description: str
    low: float = 0.0
    high: float = float("inf")

    @property
    def size(self) -> int:
        return len(self.default) if isinstance(self.default, tuple) else 1


#: Settings every strategy receives besides its gains (the controller fills them in):
#: period [s], torque_limit (4,) [N m], redundancy (a name of
#: crosshead_model.redundancy_resolution.RESOLUTION_METHODS), antibacklash_sign (4,) of +-1,
#: antibacklash_min [N m], preload [N m], bumpless_time [s].
COMMON_SETTINGS = ("period", "torque_limit", "redundancy", "antibacklash_sign", "antibacklash_min",
                   "preload", "bumpless_time")


class Strategy(Protocol):
    """A control law. Constructed as ``cls(model, settings)`` with a validated settings mapping.

    A strategy class may declare ``GAINS: dict[str, GainSpec]``; the controller node then
    declares ``gains.<name>.<gain>`` parameters for it. The settings mapping holds the
    strategy's gains (``ControllerSettings.gains[name]``) plus those of ``COMMON_SETTINGS``
    that the class lists in its own ``COMMON_SETTINGS`` attribute (none when absent).
    """

    name: str

    def reset(self, inp: ControlInput, last_command: np.ndarray) -> None:
        """Re-initialise error states so that the next command continues from last_command."""

    def step(self, inp: ControlInput) -> np.ndarray:
        """Torques (4,) [N m] for this step, already within the drive limits."""


#: name -> "module:Class"; modules are imported on first use so a broken optional strategy
#: cannot stop the others from loading.
STRATEGY_CLASSES: dict[str, str] = {}


def register(name: str, target: str) -> None:
    """Register a strategy class by "module:Class" path under ``name``."""
    STRATEGY_CLASSES[name] = target


def strategy_names() -> list[str]:
    """The registered strategy names, sorted."""
    return sorted(STRATEGY_CLASSES)


def strategy_class(name: str) -> type:
    """The class registered under ``name`` (imported on first use).

    Raises:
        ValueError: unknown name (the message lists the valid ones).
    """
    if name not in STRATEGY_CLASSES:
        raise ValueError(f"unknown strategy {name!r}; valid: {', '.join(strategy_names())}")
    module_name, cls_name = STRATEGY_CLASSES[name].split(":")
    return getattr(importlib.import_module(module_name), cls_name)


def strategy_gains(name: str) -> dict[str, GainSpec]:
    """The gains a strategy declares (empty when it declares none or fails to import)."""
    try:
        return dict(getattr(strategy_class(name), "GAINS", {}) or {})
    except (ImportError, AttributeError):
        return {}


def make_strategy(name: str, model: RobotModel, settings: Mapping[str, Any] | None = None) -> Strategy:
    """Instantiate a registered strategy.

    Raises:
        ValueError: unknown name (the message lists the valid ones).
    """
    return strategy_class(name)(model, dict(settings or {}))


# The built-in strategies (crosshead_controller.strategies) and the predictive one of issue 5.
register("pid_joint", "crosshead_controller.strategies:PidJointStrategy")
register("pid_joint_projected", "crosshead_controller.strategies:PidJointProjectedStrategy")
register("pid_cartesian", "crosshead_controller.strategies:PidCartesianStrategy")
register("pd_computed_torque", "crosshead_controller.strategies:PdComputedTorqueStrategy")
register("idc", "crosshead_controller.strategies:IdcStrategy")
register("smc", "crosshead_controller.strategies:SmcStrategy")
register("gpc", "crosshead_controller.gpc:GpcStrategy")
