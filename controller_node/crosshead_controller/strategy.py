"""The strategy protocol, what a strategy is built with and what its step returns, and the
registry of control strategies by name.

A strategy turns one ``ControlInput`` (the state estimated from the encoders, the reference
and its preview, all at the stamp of the state being answered) into a ``StrategyResult``:
four drive torques, which drives saturated, the redundancy resolution that chose them and
the strategy's own diagnostics. It holds its own error states (integrators, previous
command) and offers ``reset`` for bumpless switching: after ``reset(inp, last_command)`` the
next ``step`` continues from that command.

A strategy is built as ``cls(model, settings)`` from ``StrategySettings`` that
``crosshead_controller.settings`` validated against the class's ``GAINS`` (its
``GainSpec`` table): the constructor trusts them and checks nothing again.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass
class ControlInput:
    """Everything a strategy may use at one control step.

    Sizes are the robot's: n drives, m task coordinates (the Crosshead 4 and 3, the Delta
    3-PRS 3 and 3); efforts in N m for rotary drives, N for prismatic ones.

    Attributes:
        time: stamp of the state being answered [s] (sim time; never the wall clock).
        period: control period Ts [s].
        pose, velocity: platform state estimated from the encoders (m,) each.
        drive_angles, drive_rates: the measured encoder readings and rates (n,) each.
        jacobian: J (n, m) of the controller's model at ``pose``.
        ref_pose, ref_velocity, ref_acceleration: the reference at ``time`` (m,) each.
        preview: ``preview(steps, step_period) -> (poses, velocities, accelerations)``, each
            (steps, m), the reference at time + k step_period for k = 1..steps.
        ref_drive_angles: IK of ``ref_pose`` with the controller's model (n,) (drive-space
            strategies use it as their set-point).
        ref_drive_rates: J(ref_pose) ref_velocity (n,).
        ref_drive_accelerations: J(ref_pose) ref_acceleration + J_dot ref_velocity (n,), or
            None when the caller does not provide it (the Controller always does; a law
            that needs it then approximates it at the measured pose).
        torque_limit: the drive limit in force (n,), or None (the model's).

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


#: Kinds of ``GainSpec``: a real number or vector, an integer (given as a number with an
#: integral value, as ROS doubles come), a flag (true/false or 0/1), one of named choices, a
#: sign pattern (entries of +1/-1).
SPEC_KINDS = ("real", "integer", "flag", "choice", "sign")


@dataclass(frozen=True)
class GainSpec:
    """The rule of one setting: a strategy's gain, or one of the controller's own fields.

    A strategy's gains are mirrored by the ROS parameters ``gains.<strategy>.<name>`` (those
    with ``parameter`` true). ``crosshead_controller.settings.check_value`` applies the rule.

    Attributes:
        default: the default value; a tuple for per-axis (3) or per-drive (4) gains, a
            string for a choice.
        description: what it is, with its unit.
        low, high: the admissible range (inclusive) of every entry ("real" and "integer").
            The default upper bound keeps everything computed from a gain finite.
        kind: one of ``SPEC_KINDS``.
        choices: the admissible names of a "choice".
        low_open: ``low`` itself is excluded.
        parameter: declared as a ROS parameter (flags and integers as doubles); False for
            settings reachable through a settings mapping only.
    """

    default: float | tuple[float, ...] | str | bool
    description: str
    low: float = 0.0
    high: float = 1e12
    kind: str = "real"
    choices: tuple[str, ...] = ()
    low_open: bool = False
    parameter: bool = True

    @property
    def size(self) -> int:
        return len(self.default) if isinstance(self.default, tuple) else 1


@dataclass(frozen=True, eq=False)
class StrategySettings:
    """Validated settings of one strategy; made by ``crosshead_controller.settings`` only.

    Attributes:
        name: the registered strategy name.
        period: control period Ts [s].
        torque_limit: drive limit (n,) (the settings' or the robot file's).
        redundancy: one of ``crosshead_model.redundancy_resolution.RESOLUTION_METHODS``
            (no effect without actuation redundancy).
        antibacklash_sign: (n,) of +1/-1 (antibacklash and the orientation of the preload).
        antibacklash_min: least torque magnitude under antibacklash [N m], below the limit.
        preload: null-space torque under ``preload`` [N m].
        bumpless_time: decay time of the bumpless-transfer offset [s].
        gains: every gain the strategy declares, in the type of its spec: float, int, bool,
            str, or an array (size,) for per-axis and per-drive gains.
    """

    name: str
    period: float
    torque_limit: np.ndarray
    redundancy: str
    antibacklash_sign: np.ndarray
    antibacklash_min: float
    preload: float
    bumpless_time: float
    gains: Mapping[str, Any]


#: Figure values a strategy may report (each becomes a /diagnostics string with str()).
Figure = int | float | str


@dataclass(frozen=True, eq=False)
class StrategyResult:
    """What one strategy step produced.

    Attributes:
        torques: (n,) efforts, within the drive limits.
        saturated: (n,) bool, drives whose wanted torque the limit cut back in this step.
        resolution: the redundancy resolution that chose the torques: a name of
            ``RESOLUTION_METHODS`` (the configured one, or ``min_peak`` when the saturation
            step moved the torques along the null space to bring every drive within the
            limit), ``none`` for laws that set each drive on its own (``pid_joint``),
            ``identity`` on a robot without redundancy (u = J^-T F, the one solution).
        fell_back: the configured resolution did not decide the torques as asked: its
            constraints cannot hold for this platform force (antibacklash signs, the drive
            limit: the best effort is applied) or the saturation step overrode it.
        message: why the configured resolution's constraints cannot hold ("" otherwise);
            the controller adds it to its step message and counts it.
        counts: events of this step by name (0 or more each; the controller sums them).
        figures: named figures of this step (the controller keeps the latest of each).
    """

    torques: np.ndarray
    saturated: np.ndarray
    resolution: str
    fell_back: bool = False
    message: str = ""
    counts: Mapping[str, int] = field(default_factory=dict)
    figures: Mapping[str, Figure] = field(default_factory=dict)


class StrategyTally:
    """A strategy's diagnostics over a run: its counts summed, its latest figures.

    ``add(result)`` takes each step's ``StrategyResult``; ``as_dict(prefix)`` gives them as one
    flat mapping ``{prefix + key: value}`` (values int, float or str).
    """

    def __init__(self) -> None:
        self.steps = 0
        self.resolution_fallbacks = 0
        self.resolution = ""
        self.counts: dict[str, int] = {}
        self.figures: dict[str, Figure] = {}

    def add(self, result: StrategyResult) -> None:
        self.steps += 1
        self.resolution = result.resolution
        self.resolution_fallbacks += int(result.fell_back)
        counts = self.counts
        for key, value in result.counts.items():
            counts[key] = counts.get(key, 0) + int(value)
        self.figures.update(result.figures)

    def as_dict(self, prefix: str = "") -> dict[str, Figure]:
        out: dict[str, Figure] = {f"{prefix}steps": self.steps, f"{prefix}resolution": self.resolution,
                                  f"{prefix}resolution_fallbacks": self.resolution_fallbacks}
        out.update({prefix + k: v for k, v in self.counts.items()})
        out.update({prefix + k: v for k, v in self.figures.items()})
        return out


class Strategy(Protocol):
    """A control law, built as ``cls(model, settings)`` from validated ``StrategySettings``.

    A strategy class declares ``GAINS: dict[str, GainSpec]`` (its tunable settings, checked by
    ``crosshead_controller.settings`` before the class sees them); the controller node
    declares a ``gains.<name>.<gain>`` parameter for each one marked ``parameter``.
    """

    name: str

    def reset(self, inp: ControlInput, last_command: np.ndarray) -> None:
        """Re-initialise error states so that the next command continues from last_command."""

    def step(self, inp: ControlInput) -> StrategyResult:
        """This step's torques (4,) [N m], already within the drive limits, and what came with them."""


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


# The built-in strategies (crosshead_controller.strategies) and the predictive one (gpc).
register("pid_joint", "crosshead_controller.strategies:PidJointStrategy")
register("pid_joint_projected", "crosshead_controller.strategies:PidJointProjectedStrategy")
register("pid_cartesian", "crosshead_controller.strategies:PidCartesianStrategy")
register("pd_computed_torque", "crosshead_controller.strategies:PdComputedTorqueStrategy")
register("idc", "crosshead_controller.strategies:IdcStrategy")
register("smc", "crosshead_controller.strategies:SmcStrategy")
register("gpc", "crosshead_controller.gpc:GpcStrategy")
