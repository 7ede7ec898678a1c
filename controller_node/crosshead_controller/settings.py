"""The controller's settings and the one place that checks them.

Every rule lives here: the fields of ``ControllerSettings`` (``FIELD_SPECS``, the strategy
names of the registry), the gains each strategy declares (its ``GAINS`` table of
``GainSpec``), and the rules across fields. ``validate_settings`` applies them all and
returns the ``StrategySettings`` a strategy is built with; strategies trust those and check
nothing again. ``check_value`` applies the rule of one field by its parameter name; the node's
parameter checks (``parameters.py``) call it for every single value, so that a parameter is
refused with the same message as the same value given through this API.

Messages name the field (as its parameter name: ``'period'``, ``'gains.idc.kp'``), what
was expected and what came; a rule across fields names every field that takes part.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crosshead_model.mechanism import Mechanism, mechanism_of
from crosshead_model.redundancy_resolution import RESOLUTION_METHODS

from .errors import SettingsError
from .estimator import VELOCITY_SOURCES
from .reference import DEFAULT_LOWER, DEFAULT_UPPER
from .strategy import GainSpec, Strategy, StrategySettings, strategy_class, strategy_gains, strategy_names

DEFAULT_SIGN = (1.0, -1.0, 1.0, -1.0)

#: The rules of the controller's own fields (the strategy name is checked against the
#: registry). The node's parameters of the same names take their defaults, descriptions and
#: ranges from here.
FIELD_SPECS: dict[str, GainSpec] = {
    "redundancy": GainSpec("min_norm", "redundancy resolution of centralized strategies: "
                           + ", ".join(RESOLUTION_METHODS), kind="choice", choices=RESOLUTION_METHODS),
    "period": GainSpec(0.002, "control period Ts [s] (the sim's period)", 1e-4, 1.0),
    "torque_limit": GainSpec(0.0, "drive torque limit [N m]; 0 = the robot file's", 0.0, 1e4, low_open=True),
    "antibacklash_sign": GainSpec(DEFAULT_SIGN, "antibacklash sign pattern, one +1/-1 per drive "
                                  "(also orients the preload)", kind="sign"),
    "antibacklash_min": GainSpec(0.5, "antibacklash minimum |u_i| [N m]", 0.0, 1e4),
    "preload": GainSpec(0.0, "torque along the null space under redundancy=preload [N m]", -1e4, 1e4),
    "bumpless_time": GainSpec(0.05, "decay time of the bumpless-transfer offset after a switch or "
                              "geometry swap [s]", 0.0, 10.0),
    "velocity_source": GainSpec("rates", "rates (least squares on the drive rates) or differenced "
                                "(filtered FK differences)", kind="choice", choices=VELOCITY_SOURCES),
    "velocity_filter_time": GainSpec(0.004, "low-pass time constant of differenced velocity [s]", 0.0, 1.0),
    "workspace_lower": GainSpec(tuple(float(v) for v in DEFAULT_LOWER), "soft workspace limits, lower "
                                "[x m, y m, psi rad]: references beyond are clamped", -10.0, 10.0),
    "workspace_upper": GainSpec(tuple(float(v) for v in DEFAULT_UPPER),
                                "soft workspace limits, upper [x m, y m, psi rad]", -10.0, 10.0),
    "fault_detection": GainSpec(True, "1: detect, isolate and accommodate one drive or encoder fault from what "
                                "the drives report (crosshead_controller.fault_monitor); 0: off; 0 or 1", 0.0, 1.0,
                                kind="flag"),
}

#: The settings every strategy receives besides its gains (``StrategySettings``); a flat
#: settings mapping for ``make_strategy`` may give them next to the gains.
COMMON_FIELDS = ("period", "torque_limit", "redundancy", "antibacklash_sign", "antibacklash_min", "preload",
                 "bumpless_time")


def _default(name: str) -> Any:
    return FIELD_SPECS[name].default


@dataclass(frozen=True)
class ControllerSettings:
    """Everything the controller can be told (mirrored by the node's parameters).

    Attributes:
        strategy: a registered strategy name.
        redundancy: resolution for centralized strategies (min_norm, antibacklash, min_peak,
            preload).
        period: control period Ts [s].
        torque_limit: drive limit [N m]; None uses the robot file's.
        antibacklash_sign: sign pattern (4,) of +1/-1 for antibacklash (and the orientation of
            the preload).
        antibacklash_min: minimum torque magnitude under antibacklash [N m].
        preload: torque along the null space under ``preload`` [N m].
        bumpless_time: decay time of the bumpless-transfer offset [s].
        velocity_source: "rates" (least squares on the drive rates) or "differenced".
        velocity_filter_time: low-pass time constant for differenced velocity [s].
        workspace_lower, workspace_upper: soft limits (3,) [m, m, rad].
        fault_detection: run the fault monitor (``crosshead_controller.fault_monitor``):
            a faulty encoder is left out of the estimate, a failed drive is commanded zero,
            a fault beyond the redundancy stops the controller.
        gains: per strategy, gain name -> value (missing ones take the strategy's defaults).

    Nothing is checked on construction; ``validate`` (``validate_settings``) checks it all.
    """

    strategy: str = "idc"
    redundancy: str = _default("redundancy")
    period: float = _default("period")
    torque_limit: float | None = None
    antibacklash_sign: tuple[float, ...] = _default("antibacklash_sign")
    antibacklash_min: float = _default("antibacklash_min")
    preload: float = _default("preload")
    bumpless_time: float = _default("bumpless_time")
    velocity_source: str = _default("velocity_source")
    velocity_filter_time: float = _default("velocity_filter_time")
    workspace_lower: tuple[float, ...] = _default("workspace_lower")
    workspace_upper: tuple[float, ...] = _default("workspace_upper")
    fault_detection: bool = _default("fault_detection")
    gains: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    @classmethod
    def for_mechanism(cls, mechanism: Mechanism, **fields) -> ControllerSettings:
        """The defaults for a robot of ``mechanism``: its soft workspace box and an
        alternating sign pattern of its drive count (the Crosshead's are the class defaults)."""
        lower, upper = mechanism.soft_limits
        defaults: dict[str, Any] = dict(
            antibacklash_sign=tuple(float((-1) ** i) for i in range(mechanism.num_drives)),
            workspace_lower=tuple(float(v) for v in lower), workspace_upper=tuple(float(v) for v in upper))
        return cls(**{**defaults, **fields})

    def replace(self, **changes) -> ControllerSettings:
        return dataclasses.replace(self, **changes)

    def with_gains(self, strategy: str, **gains) -> ControllerSettings:
        """A copy with some gains of one strategy changed."""
        merged = {k: dict(v) for k, v in self.gains.items()}
        merged.setdefault(strategy, {}).update(gains)
        return dataclasses.replace(self, gains=merged)

    def strategy_settings(self, model, name: str | None = None) -> StrategySettings:
        """The validated settings of strategy ``name`` (default: the selected one).

        Raises:
            SettingsError: as ``validate_settings``.
        """
        return validate_settings(self if name is None else self.replace(strategy=name), model)

    def validate(self, model) -> Strategy:
        """Check every field (cross-field rules included); returns the strategy they make.

        Raises:
            SettingsError: the message names the field, what was expected and what came.
        """
        return make_strategy(self.strategy, model, validate_settings(self, model))


# -- the rules -------------------------------------------------------------------------------
def _show(value: Any) -> str:
    text = repr(list(value) if isinstance(value, (list, tuple, np.ndarray)) else value)
    return text[:120] + ("..." if len(text) > 120 else "")


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _numbers(value: Any) -> np.ndarray | None:
    """The numbers of a scalar or flat sequence as a float array, None if it holds anything else."""
    if _is_real(value):
        return np.array([float(value)])
    if isinstance(value, np.ndarray):
        return value.astype(float).reshape(-1) if value.ndim <= 1 and value.dtype.kind in "iuf" else None
    if isinstance(value, (list, tuple)) and all(_is_real(v) for v in value):
        return np.array([float(v) for v in value])
    return None


def _range(spec: GainSpec) -> str:
    return f"{'(' if spec.low_open else '['}{spec.low:g}, {spec.high:g}]"


def check_spec(name: str, spec: GainSpec, value: Any) -> Any:
    """``value`` checked against ``spec``, in the type a strategy uses.

    Returns:
        a float, or an array (size,) for a vector (a single number is broadcast); an int for
        "integer"; a bool for "flag"; the name for "choice"; an array (one entry per drive)
        for "sign".

    Raises:
        SettingsError: the message names ``name``, what was expected and what came.
    """
    kind = spec.kind
    if kind == "choice":
        if not isinstance(value, str) or value not in spec.choices:
            raise SettingsError(f"unknown {name} {_show(value)}: {name} must be one of {', '.join(spec.choices)}")
        return value
    if kind == "flag":
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if _is_real(value) and value in (0, 1):
            return bool(value)
        raise SettingsError(f"'{name}' must be 0 or 1 (false or true), got {_show(value)}")
    arr = _numbers(value)
    if arr is None:
        what = "a number" if spec.size == 1 else f"{spec.size} numbers"
        raise SettingsError(f"'{name}' must be {what}, got {_show(value)}")
    if spec.size == 1 and arr.size != 1:
        raise SettingsError(f"'{name}' must be one number, got {arr.size}")
    if spec.size > 1 and arr.size == 1 and kind == "real":
        arr = np.full(spec.size, arr[0])
    if arr.size != spec.size:
        raise SettingsError(f"'{name}' must have {spec.size} entries, got {arr.size}")
    if kind == "sign":
        if not np.all(np.abs(arr) == 1.0):
            raise SettingsError(f"'{name}' entries must be +1 or -1, got {arr.tolist()}")
        return arr
    inside = np.isfinite(arr) & (arr >= spec.low) & (arr <= spec.high)
    if spec.low_open:
        inside &= arr > spec.low
    if kind == "integer":
        if not (inside.all() and float(arr[0]).is_integer()):
            raise SettingsError(f"'{name}' must be an integer in {_range(spec)}, got {arr[0]:g}")
        return int(arr[0])
    if not inside.all():
        if spec.size == 1:
            raise SettingsError(f"'{name}' must be in {_range(spec)}, got {arr[0]:g}")
        raise SettingsError(f"'{name}' entries must be in {_range(spec)}, got {arr.tolist()}")
    return float(arr[0]) if spec.size == 1 else arr


def check_gains(strategy: str, values: Mapping[str, Any], mechanism: Mechanism | None = None) -> dict[str, Any]:
    """Every gain of ``strategy`` checked (``values`` first, then the mechanism's defaults
    for this strategy, the strategy's own for the rest).

    Raises:
        SettingsError: an unknown gain (the message lists the valid ones) or a bad value.
    """
    specs = strategy_gains(strategy)
    unknown = sorted(set(values) - set(specs))
    if unknown:
        raise SettingsError(f"unknown gain gains.{strategy}.{unknown[0]}; valid: {', '.join(specs) or 'none'}")
    defaults = gain_defaults(strategy, mechanism)
    return {gain: check_spec(f"gains.{strategy}.{gain}", spec, values.get(gain, defaults[gain]))
            for gain, spec in specs.items()}


def gain_defaults(strategy: str, mechanism: Mechanism | None = None) -> dict[str, Any]:
    """The default gains of ``strategy`` on a robot of ``mechanism`` (None: the strategy's own)."""
    specs = strategy_gains(strategy)
    own = {} if mechanism is None else dict(mechanism.gain_defaults.get(strategy, {}))
    return {gain: own.get(gain, spec.default) for gain, spec in specs.items()}


def field_spec(name: str, mechanism: Mechanism | None = None) -> GainSpec:
    """The rule of one controller field on a robot of ``mechanism`` (None: the Crosshead's
    table ``FIELD_SPECS``): the sign pattern has one entry per drive, the soft workspace
    limits are the mechanism's."""
    spec = FIELD_SPECS[name]
    if mechanism is None:
        return spec
    defaults = ControllerSettings.for_mechanism(mechanism)
    if name in ("antibacklash_sign", "workspace_lower", "workspace_upper"):
        return dataclasses.replace(spec, default=getattr(defaults, name))
    return spec


def check_value(name: str, value: Any, mechanism: Mechanism | None = None) -> Any:
    """One field by its parameter name (``strategy``, a key of ``FIELD_SPECS``,
    ``gains.<strategy>.<gain>``), checked on its own; returns it as ``check_spec`` does.
    ``torque_limit`` None means the robot file's limit.

    Raises:
        SettingsError: the message names the field, what was expected and what came.
    """
    if name == "strategy":
        names = strategy_names()
        if not isinstance(value, str) or value not in names:
            raise SettingsError(f"unknown strategy {_show(value)}: strategy must be one of {', '.join(names)}")
        return value
    if name == "torque_limit" and value is None:
        return None
    if name in FIELD_SPECS:
        return check_spec(name, field_spec(name, mechanism), value)
    parts = name.split(".")
    if len(parts) == 3 and parts[0] == "gains":
        _, strategy, gain = parts
        if strategy not in strategy_names():
            raise SettingsError(f"'{name}': no strategy {strategy!r}; valid: {', '.join(strategy_names())}")
        return check_gains(strategy, {gain: value})[gain]
    raise SettingsError(f"no controller setting {name!r}")


def validate_settings(settings: ControllerSettings, model) -> StrategySettings:
    """Check every field of ``settings`` (the gains of every strategy they name and the rules
    across fields) and return the settings of the selected strategy.

    Cross-field rules: ``workspace_lower`` < ``workspace_upper`` on every axis; under
    ``redundancy`` antibacklash, ``antibacklash_min`` below the torque limit (``torque_limit``
    or the robot file's, the smallest drive's).

    Raises:
        SettingsError: the first rule broken, with the fields it names.
    """
    s = settings
    mech = mechanism_of(model)
    name = check_value("strategy", s.strategy)
    try:
        strategy_class(name)
    except ImportError as exc:
        raise SettingsError(f"strategy {name!r} cannot be loaded: {exc}") from None
    redundancy = check_value("redundancy", s.redundancy)
    period = check_value("period", s.period)
    limit = check_value("torque_limit", s.torque_limit)
    sign = check_value("antibacklash_sign", s.antibacklash_sign, mech)
    minimum = check_value("antibacklash_min", s.antibacklash_min)
    preload = check_value("preload", s.preload)
    bumpless = check_value("bumpless_time", s.bumpless_time)
    check_value("velocity_source", s.velocity_source)
    check_value("velocity_filter_time", s.velocity_filter_time)
    lower = check_value("workspace_lower", s.workspace_lower, mech)
    upper = check_value("workspace_upper", s.workspace_upper, mech)
    check_value("fault_detection", s.fault_detection)
    if not np.all(lower < upper):
        raise SettingsError(f"workspace_lower must be below workspace_upper on every axis, "
                            f"got {lower.tolist()} and {upper.tolist()}")
    limits = mech.effort_limit(model).astype(float) if limit is None else np.full(mech.num_drives, limit)
    smallest = float(np.min(limits))
    if redundancy == "antibacklash" and minimum >= smallest:
        source = "the robot file's" if limit is None else "torque_limit"
        raise SettingsError(f"antibacklash_min ({minimum:g} N m) {'exceeds' if minimum > smallest else 'equals'} "
                            f"the torque limit ({smallest:g} N m, {source}): under redundancy antibacklash it must "
                            f"be below it")
    gains: dict[str, Any] = {}
    for strategy, values in s.gains.items():
        if strategy not in strategy_names():
            raise SettingsError(f"gains for an unknown strategy {strategy!r}; valid: {', '.join(strategy_names())}")
        checked = check_gains(strategy, values, mech)
        if strategy == name:
            gains = checked
    if name not in s.gains:
        gains = check_gains(name, {}, mech)
    return StrategySettings(name=name, period=period, torque_limit=limits, redundancy=redundancy,
                            antibacklash_sign=sign, antibacklash_min=minimum, preload=preload,
                            bumpless_time=bumpless, gains=gains)


def strategy_settings(name: str, model, settings: Mapping[str, Any] | None = None) -> StrategySettings:
    """Validated settings of strategy ``name`` from one flat mapping: ``COMMON_FIELDS`` and
    the strategy's gains side by side (the controller's defaults for what is missing).

    Raises:
        SettingsError: as ``validate_settings``; a key that is neither is an unknown gain.
    """
    data = dict(settings or {})
    common = {k: data.pop(k) for k in COMMON_FIELDS if k in data}
    return validate_settings(ControllerSettings.for_mechanism(mechanism_of(model), strategy=name,
                                                              gains={name: data}, **common), model)


def make_strategy(name: str, model,
                  settings: StrategySettings | Mapping[str, Any] | None = None) -> Strategy:
    """Build a registered strategy from validated settings, or from a flat mapping that is
    validated first (``strategy_settings``).

    Raises:
        ValueError: unknown name (the message lists the valid ones).
        SettingsError: invalid settings, or settings validated for another strategy.
    """
    cls = strategy_class(name)
    if not isinstance(settings, StrategySettings):
        settings = strategy_settings(name, model, settings)
    elif settings.name != name:
        raise SettingsError(f"settings validated for strategy {settings.name!r} cannot build {name!r}")
    return cls(model, settings)
