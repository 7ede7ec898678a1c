"""Robot description: geometry, mass properties, drives and encoders, with YAML I/O.

The description is frozen (like Pinocchio's ``Model``); algorithms are free functions that
take it. Arrays are in drive order 1..4, SI units and radians.

Geometry travels between nodes as the ROS parameters ``geometry.<field>`` (DESIGN §3) and,
for calibration, as the 28-vector of those fields in ``GEOMETRY_FIELDS`` order.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml

from .errors import GeometryError

NUM_DRIVES = 4
DRIVE_NAMES = ("drive_1", "drive_2", "drive_3", "drive_4")

#: The calibrated geometry fields, in the order of the 28-vector (DESIGN §3).
GEOMETRY_FIELDS = (
    "base_x", "base_y", "outer_length", "inner_length",
    "platform_x", "platform_y", "encoder_offset",
)
_LENGTH_FIELDS = ("outer_length", "inner_length")

#: The calibration datum (DESIGN §4): quantities taken as measured, so they fix the 7 gauge
#: freedoms that drive angles cannot see. (field, drive index):
#: pivot A1 (frame translation), A2 (frame rotation and the reference length |A1 A2|, i.e.
#: scale), attachment B1 (platform-frame origin) and the y of B3 (platform-frame direction).
DATUM = (
    ("base_x", 0), ("base_y", 0), ("base_x", 1), ("base_y", 1),
    ("platform_x", 0), ("platform_y", 0), ("platform_y", 2),
)


def datum_indices() -> np.ndarray:
    """Indices of the datum quantities in the 28-vector, shape (7,)."""
    return np.array([GEOMETRY_FIELDS.index(f) * NUM_DRIVES + i for f, i in DATUM])


def _drive_array(value: Any, name: str, *, positive: bool = False,
                 allow_scalar: bool = False) -> np.ndarray:
    """Check one per-drive array at the boundary: 4 finite numbers (or a scalar if allowed)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise GeometryError(f"{name} must be numbers, got {value!r}") from None
    if arr.ndim == 0 and allow_scalar:
        arr = np.full(NUM_DRIVES, float(arr))
    if arr.shape != (NUM_DRIVES,):
        got = arr.size if arr.ndim == 1 else f"shape {arr.shape}"
        raise GeometryError(f"{name} must have {NUM_DRIVES} entries, got {got}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} must be finite, got {arr.tolist()}")
    if positive and np.any(arr <= 0.0):
        raise GeometryError(f"{name} must be positive, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _positive_scalar(value: Any, name: str, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise GeometryError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        raise GeometryError(f"{name} must be {'non-negative' if allow_zero else 'positive'}, got {v}")
    return v


def _check_keys(data: Mapping, allowed: tuple[str, ...], where: str) -> None:
    if not isinstance(data, Mapping):
        raise GeometryError(f"{where} must be a mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise GeometryError(f"unknown key {where}.{unknown[0]} (expected one of {', '.join(allowed)})")


@dataclass(frozen=True)
class Geometry:
    """Kinematic geometry of the Crosshead.

    Attributes:
        base_x, base_y: drive pivots A_i in the frame, (4,) [m].
        outer_length: drive arm lengths |A_i C_i|, (4,) [m].
        inner_length: passive arm lengths |C_i B_i|, (4,) [m].
        platform_x, platform_y: attachment points B_i in the platform frame, (4,) [m].
        encoder_offset: encoder reading minus the arm's true angle, (4,) [rad].
        elbow: assembly mode per leg, +1 or -1: the drive angle is the direction of A_i B_i
            plus ``elbow`` times the angle between A_i B_i and the drive arm. Never changes.
    """

    base_x: np.ndarray
    base_y: np.ndarray
    outer_length: np.ndarray
    inner_length: np.ndarray
    platform_x: np.ndarray
    platform_y: np.ndarray
    encoder_offset: np.ndarray
    elbow: np.ndarray = field(default_factory=lambda: np.full(NUM_DRIVES, -1.0))

    def __post_init__(self) -> None:
        for name in GEOMETRY_FIELDS:
            arr = _drive_array(getattr(self, name), f"geometry.{name}",
                               positive=name in _LENGTH_FIELDS)
            object.__setattr__(self, name, arr)
        elbow = _drive_array(self.elbow, "geometry.elbow")
        if not np.all(np.abs(elbow) == 1.0):
            raise GeometryError(f"geometry.elbow must be +1 or -1 per leg, got {elbow.tolist()}")
        object.__setattr__(self, "elbow", elbow)

    # -- conversions -------------------------------------------------------------------
    def to_vector(self) -> np.ndarray:
        """The 28 calibration parameters in ``GEOMETRY_FIELDS`` order, (28,)."""
        return np.concatenate([getattr(self, f) for f in GEOMETRY_FIELDS])

    @classmethod
    def from_vector(cls, vector: Any, *, elbow: Any = None) -> Geometry:
        """Build from the 28-vector (inverse of :meth:`to_vector`)."""
        v = np.asarray(vector, dtype=float)
        if v.shape != (len(GEOMETRY_FIELDS) * NUM_DRIVES,):
            raise GeometryError(f"geometry vector must have 28 entries, got shape {v.shape}")
        kwargs = {f: v[k * NUM_DRIVES:(k + 1) * NUM_DRIVES] for k, f in enumerate(GEOMETRY_FIELDS)}
        if elbow is not None:
            kwargs["elbow"] = elbow
        return cls(**kwargs)

    def to_parameters(self) -> dict[str, list[float]]:
        """The ``geometry.*`` ROS parameters (DESIGN §3), each a list of 4 doubles."""
        return {f"geometry.{f}": [float(x) for x in getattr(self, f)] for f in GEOMETRY_FIELDS}

    def with_parameters(self, params: Mapping[str, Any]) -> Geometry:
        """A copy with some ``geometry.*`` parameters replaced (validated)."""
        changes = {}
        for key, value in params.items():
            name = key.removeprefix("geometry.")
            if name not in GEOMETRY_FIELDS:
                raise GeometryError(
                    f"unknown geometry parameter {key} (expected geometry.{{{', '.join(GEOMETRY_FIELDS)}}})")
            changes[name] = value
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_parameters(cls, params: Mapping[str, Any], *, elbow: Any = None) -> Geometry:
        """Build from a complete set of ``geometry.*`` parameters."""
        missing = [f for f in GEOMETRY_FIELDS if f"geometry.{f}" not in params]
        if missing:
            raise GeometryError(f"missing parameter geometry.{missing[0]}")
        kwargs = {f: params[f"geometry.{f}"] for f in GEOMETRY_FIELDS}
        if elbow is not None:
            kwargs["elbow"] = elbow
        return cls(**kwargs)

    def to_dict(self) -> dict[str, list[float]]:
        d = {f: [float(x) for x in getattr(self, f)] for f in GEOMETRY_FIELDS}
        d["elbow"] = [int(e) for e in self.elbow]
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Geometry:
        _check_keys(data, GEOMETRY_FIELDS + ("elbow",), "geometry")
        missing = [f for f in GEOMETRY_FIELDS if f not in data]
        if missing:
            raise GeometryError(f"missing key geometry.{missing[0]}")
        return cls(**dict(data))

    # -- derived -------------------------------------------------------------------------
    @property
    def base(self) -> np.ndarray:
        """Drive pivots A_i, (4, 2) [m]."""
        return np.column_stack([self.base_x, self.base_y])

    @property
    def platform_points(self) -> np.ndarray:
        """Attachment points B_i in the platform frame, (4, 2) [m]."""
        return np.column_stack([self.platform_x, self.platform_y])

    @property
    def platform_radius(self) -> float:
        """Mean distance of the attachment points from the platform origin [m]."""
        return float(np.mean(np.hypot(self.platform_x, self.platform_y)))


@dataclass(frozen=True)
class Inertia:
    """Mass properties (uniform rods; platform centre of mass at the platform origin)."""

    outer_arm_mass: np.ndarray
    inner_arm_mass: np.ndarray
    platform_mass: float
    platform_inertia: float
    rotor_inertia: np.ndarray

    def __post_init__(self) -> None:
        for name in ("outer_arm_mass", "inner_arm_mass"):
            object.__setattr__(self, name, _drive_array(getattr(self, name), f"inertia.{name}",
                                                        positive=True, allow_scalar=True))
        object.__setattr__(self, "rotor_inertia",
                           _drive_array(self.rotor_inertia, "inertia.rotor_inertia", allow_scalar=True))
        if np.any(self.rotor_inertia < 0):
            raise GeometryError(f"inertia.rotor_inertia must be non-negative, got {self.rotor_inertia.tolist()}")
        object.__setattr__(self, "platform_mass", _positive_scalar(self.platform_mass, "inertia.platform_mass"))
        object.__setattr__(self, "platform_inertia",
                           _positive_scalar(self.platform_inertia, "inertia.platform_inertia"))


@dataclass(frozen=True)
class Drives:
    """Drive limits and friction (per drive)."""

    torque_limit: np.ndarray
    viscous: np.ndarray
    coulomb: np.ndarray
    coulomb_smoothing: float = 0.01

    def __post_init__(self) -> None:
        object.__setattr__(self, "torque_limit", _drive_array(self.torque_limit, "drives.torque_limit",
                                                              positive=True, allow_scalar=True))
        for name in ("viscous", "coulomb"):
            arr = _drive_array(getattr(self, name), f"drives.{name}", allow_scalar=True)
            if np.any(arr < 0):
                raise GeometryError(f"drives.{name} must be non-negative, got {arr.tolist()}")
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "coulomb_smoothing",
                           _positive_scalar(self.coulomb_smoothing, "drives.coulomb_smoothing"))


_SECTIONS = ("geometry", "inertia", "drives", "encoders", "gravity")


@dataclass(frozen=True)
class RobotModel:
    """Everything the dynamics needs: geometry, masses, drives, encoders and gravity."""

    geometry: Geometry
    inertia: Inertia
    drives: Drives
    counts_per_rev: int = 2 ** 18
    gravity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    #: the registered mechanism this model belongs to (``crosshead_model.mechanism``)
    mechanism: ClassVar[str] = "crosshead"

    def __post_init__(self) -> None:
        g = np.asarray(self.gravity, dtype=float)
        if g.shape != (2,) or not np.all(np.isfinite(g)):
            raise GeometryError(f"gravity must be 2 finite numbers [m/s^2], got {self.gravity!r}")
        g.setflags(write=False)
        object.__setattr__(self, "gravity", g)
        if int(self.counts_per_rev) != self.counts_per_rev or self.counts_per_rev <= 0:
            raise GeometryError(f"encoders.counts_per_rev must be a positive integer, got {self.counts_per_rev}")

    def with_geometry(self, geometry: Geometry) -> RobotModel:
        return dataclasses.replace(self, geometry=geometry)

    @property
    def encoder_resolution(self) -> float:
        """One encoder count [rad]."""
        return 2.0 * np.pi / self.counts_per_rev

    @cached_property
    def packed(self) -> np.ndarray:
        """The flat parameter array the compiled kernels read (see ``kernels.pack_model``)."""
        from .kernels import pack_model
        return pack_model(self)

    # -- YAML -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        i, d = self.inertia, self.drives
        return {
            "mechanism": self.mechanism,
            "geometry": self.geometry.to_dict(),
            "inertia": {
                "outer_arm_mass": i.outer_arm_mass.tolist(), "inner_arm_mass": i.inner_arm_mass.tolist(),
                "platform_mass": i.platform_mass, "platform_inertia": i.platform_inertia,
                "rotor_inertia": i.rotor_inertia.tolist(),
            },
            "drives": {"torque_limit": d.torque_limit.tolist(), "viscous": d.viscous.tolist(),
                       "coulomb": d.coulomb.tolist(), "coulomb_smoothing": d.coulomb_smoothing},
            "encoders": {"counts_per_rev": int(self.counts_per_rev)},
            "gravity": self.gravity.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RobotModel:
        _check_keys(data, _SECTIONS + ("calibration", "mechanism"), "robot")
        if data.get("mechanism", cls.mechanism) != cls.mechanism:
            raise GeometryError(f"robot.mechanism must be {cls.mechanism!r} here, got {data['mechanism']!r}")
        if "geometry" not in data:
            raise GeometryError("missing section geometry")
        inertia = dict(data.get("inertia", {}))
        _check_keys(inertia, ("outer_arm_mass", "inner_arm_mass", "platform_mass",
                              "platform_inertia", "rotor_inertia"), "inertia")
        drives = dict(data.get("drives", {}))
        _check_keys(drives, ("torque_limit", "viscous", "coulomb", "coulomb_smoothing"), "drives")
        encoders = dict(data.get("encoders", {}))
        _check_keys(encoders, ("counts_per_rev",), "encoders")
        defaults = _default_dict()
        try:
            return cls(
                geometry=Geometry.from_dict(data["geometry"]),
                inertia=Inertia(**{**defaults["inertia"], **inertia}),
                drives=Drives(**{**defaults["drives"], **drives}),
                counts_per_rev=encoders.get("counts_per_rev", defaults["encoders"]["counts_per_rev"]),
                gravity=data.get("gravity", defaults["gravity"]),
            )
        except TypeError as exc:  # a value of the wrong kind deep inside
            raise GeometryError(str(exc)) from None


def _default_dict() -> dict[str, Any]:
    text = resources.files("crosshead_model").joinpath("config/default_robot.yaml").read_text()
    return yaml.safe_load(text)


def read_yaml_mapping(path: Path, what: str) -> Mapping[str, Any]:
    """The mapping a YAML file holds, or a GeometryError saying what is wrong with the file."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise GeometryError(f"cannot read {what} {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise GeometryError(f"{what} {path} is not valid YAML: {exc}") from None
    if not isinstance(data, Mapping):
        raise GeometryError(f"{what} {path} must hold a mapping, got {type(data).__name__}")
    return data


def load_robot(path: str | Path | None = None) -> RobotModel:
    """Load a robot YAML file; ``None`` loads the default robot of DESIGN §4.

    Raises:
        GeometryError: the file is unreadable or a field is malformed (the message names it).
    """
    if path is None:
        return RobotModel.from_dict(_default_dict())
    path = Path(path)
    data = read_yaml_mapping(path, "robot file")
    try:
        return RobotModel.from_dict(data)
    except GeometryError as exc:
        raise GeometryError(f"{path}: {exc}") from None


def save_robot(model: RobotModel, path: str | Path, *, extra: Mapping[str, Any] | None = None) -> None:
    """Write a robot YAML file that :func:`load_robot` reads back exactly.

    Args:
        extra: optional additional top-level sections (only ``calibration`` is accepted on
            load, for the datum and covariance of a calibrated geometry).
    """
    data = model.to_dict()
    if extra:
        data.update(extra)
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False))


def default_geometry() -> Geometry:
    return load_robot().geometry
