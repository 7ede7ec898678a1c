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


class Strategy(Protocol):
    """A control law. Constructed as ``cls(model, settings)`` with a validated settings mapping."""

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
    return sorted(STRATEGY_CLASSES)


def make_strategy(name: str, model: RobotModel, settings: Mapping[str, Any] | None = None) -> Strategy:
    """Instantiate a registered strategy.

    Raises:
        ValueError: unknown name (the message lists the valid ones).
    """
    if name not in STRATEGY_CLASSES:
        raise ValueError(f"unknown strategy {name!r}; valid: {', '.join(strategy_names())}")
    module_name, cls_name = STRATEGY_CLASSES[name].split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    return cls(model, dict(settings or {}))
