"""The linear Delta 3-PRS as a :class:`~crosshead_model.mechanism.Mechanism`.

Three sliders run on vertical columns at angles alpha_i = 90, 210, 330 degrees about the
vertical axis. Each slider carries the upper end of a bar (a parallelogram in the real robot,
lumped here as one bar of length l_i per leg); the lower ends hold the moving platform, which
hangs below the sliders and only translates. Three drives, three task coordinates: no
redundancy.

Convention (also stated in ``config/delta_3prs_robot.yaml``):

- frame: z up, gravity along -z; the task pose is the platform origin q = (x, y, z) [m];
- drive position h_i [m]: the slider's height on its column, up, measured from the bottom of
  the stroke (what the linear encoder reads minus its offset);
- leg i: column axis (column_x_i, column_y_i), platform joint (platform_x_i, platform_y_i) in
  the platform frame (axes parallel to the fixed frame, since the platform only translates).
  With dx_i = column_x_i - platform_x_i - x, dy_i = column_y_i - platform_y_i - y and the bar's
  vertical extent w_i = h_i - z, the loop closure is

      dx_i^2 + dy_i^2 + w_i^2 = l_i^2,      w_i > 0 (the platform below the sliders),

  so IK is h_i = z + sqrt(l_i^2 - dx_i^2 - dy_i^2) and J has rows (dx_i / w_i, dy_i / w_i, 1).
  (Paper 002 writes the vertical term as (d_i + z_p), which puts the model upside down; the
  convention here keeps every quantity positive in the working posture.)

Dynamics (paper 002's lumped-mass model): each bar's mass is split half to its slider and
half to the platform, so in s = (h_1, h_2, h_3, x, y, z) the mass matrix is constant and
diagonal, M_s = diag(ms, ms, ms, mP, mP, mP) with ms = m1 + m2 / 2, mP = mp + 3 m2 / 2, and
C = 0. Projected on the task coordinates (s_dot = [J; I] q_dot):

    M = mP I + J^T Ms J,   c = J^T Ms (J_dot q_dot),   g = mP g_vec + g_z J^T ms,

and M q_ddot + c = g + J^T (u - f(h_dot)). :func:`forward_dynamics_dae` solves the same
model as a DAE with multipliers in s, the independent check of this form.

Calibration datum: the constraints see a column and its platform joint only through their
difference, so one of the two per leg and axis is unobservable; the column positions are the
datum. Because the robot has no redundant drive, FK fits the three readings of any posture
exactly whatever the geometry, so the readings alone carry no calibration information (no
self-calibration): identifying the other parameters needs an external measurement of the
platform pose.

Hot paths (simulator, controller steps) are compiled scalar loops (numba), as for the
Crosshead; model data travel as one flat array (``DeltaRobot.packed``, ``P_*`` offsets).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property, lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml
from numba import njit

from .errors import ForwardKinematicsError, GeometryError, UnreachablePoseError
from .geometry import _check_keys, read_yaml_mapping
from .kernels import solve3_spd
from .mechanism import Coordinate, FKResult, MarginFigure, Mechanism, MechanismData
from .plant import FAILED_EFFORTS, VELOCITY_SOURCES, DriveFault, faults_from_entries
from .plant_simulator import (
    F_SIZE,
    DriveReadings,
    PlantError,
    brake_at,
    brake_gains,
    brake_substeps,
    brake_torque,
    encoder_faults,
    fault_noise_seed,
    fault_table,
    torque_faults,
)

NUM_DRIVES = 3
#: the per-drive geometry fields in the order of the 18-entry calibration vector
GEOMETRY_FIELDS = ("column_x", "column_y", "platform_x", "platform_y", "bar_length", "encoder_offset")
#: the calibration datum: every column position (see the module docstring)
DATUM = tuple((f, i) for f in ("column_x", "column_y") for i in range(NUM_DRIVES))

ROBOT_FILE = "config/delta_3prs_robot.yaml"
PLANT_FILE = "config/delta_3prs_plant.yaml"
_TASK_NAMES = ("x", "y", "z")


# -- validation at the boundary -----------------------------------------------------------
def _per_drive(value: Any, name: str, *, positive: bool = False, non_negative: bool = False,
               allow_scalar: bool = False) -> np.ndarray:
    """Three finite numbers (a scalar if allowed), read-only; GeometryError naming ``name``."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise GeometryError(f"{name} must be numbers, got {value!r}") from None
    if arr.ndim == 0 and allow_scalar:
        arr = np.full(NUM_DRIVES, float(arr))
    if arr.shape != (NUM_DRIVES,):
        raise GeometryError(f"{name} must have {NUM_DRIVES} entries, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} must be finite, got {arr.tolist()}")
    if positive and np.any(arr <= 0.0):
        raise GeometryError(f"{name} must be positive, got {arr.tolist()}")
    if non_negative and np.any(arr < 0.0):
        raise GeometryError(f"{name} must be non-negative, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _vector(value: Any, size: int, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise GeometryError(f"{name} must be {size} numbers, got {value!r}") from None
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} must be {size} finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


def _scalar(value: Any, name: str, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise GeometryError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        raise GeometryError(f"{name} must be {'non-negative' if allow_zero else 'positive'}, got {value!r}")
    return v


def _interval(value: Any, name: str) -> np.ndarray:
    arr = _vector(value, 2, name)
    if not arr[0] < arr[1]:
        raise GeometryError(f"{name} must be [lower, upper] with lower < upper, got {arr.tolist()}")
    return arr


def _pose(pose: Any) -> np.ndarray:
    q = np.asarray(pose, dtype=float)
    if q.shape != (3,):
        raise ValueError(f"pose must have 3 entries (x, y, z), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"pose must be finite, got {q.tolist()}")
    return q


# -- the robot model -------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DeltaRobot:
    """One linear Delta 3-PRS: geometry, masses, drives, encoders, gravity and workspace.

    Arrays are in drive order 1..3, SI units. Attributes by section of the robot YAML:

    geometry:
        column_x, column_y: column axis of each slider, (3,) [m].
        platform_x, platform_y: platform joint of each bar in the platform frame, (3,) [m].
        bar_length: l_i, slider joint to platform joint, (3,) [m].
        encoder_offset: encoder reading minus the true slider height h_i, (3,) [m].
    inertia:
        slider_mass: m1 per slider, (3,) [kg]. bar_mass: m2 per bar, (3,) [kg].
        platform_mass: mp [kg].
    drives:
        force_limit: |u_i| <= force_limit_i, (3,) [N].
        viscous: (3,) [N s/m]. coulomb: (3,) [N]. coulomb_smoothing: w of c_C tanh(v / w) [m/s].
        stroke: slider travel [h_min, h_max], the same on every column, (2,) [m].
    encoders:
        resolution: one count of the linear encoders [m].
    gravity: acceleration of gravity in the frame, (3,) [m/s^2].
    home_pose: (3,) [m].
    workspace:
        lower, upper: the task box (3,) each [m] (YAML: x, y, z as [lower, upper]).
        min_bar_height: the smallest h_i - z counted as workspace [m]; below it a bar is
            near horizontal and its row of J (which grows as 1 / (h_i - z)) too large.

    The model is immutable (arrays are read-only); equality compares :meth:`to_dict`.
    """

    column_x: np.ndarray
    column_y: np.ndarray
    platform_x: np.ndarray
    platform_y: np.ndarray
    bar_length: np.ndarray
    encoder_offset: np.ndarray
    slider_mass: np.ndarray
    bar_mass: np.ndarray
    platform_mass: float
    force_limit: np.ndarray
    viscous: np.ndarray
    coulomb: np.ndarray
    coulomb_smoothing: float
    stroke: np.ndarray
    encoder_resolution: float
    gravity: np.ndarray
    home_pose: np.ndarray
    workspace_lower: np.ndarray
    workspace_upper: np.ndarray
    min_bar_height: float
    #: the registered mechanism this model belongs to (``crosshead_model.mechanism``)
    mechanism: ClassVar[str] = "delta_3prs"

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)
        for name in GEOMETRY_FIELDS:
            put(name, _per_drive(getattr(self, name), f"geometry.{name}", positive=name == "bar_length"))
        put("slider_mass", _per_drive(self.slider_mass, "inertia.slider_mass", positive=True, allow_scalar=True))
        put("bar_mass", _per_drive(self.bar_mass, "inertia.bar_mass", non_negative=True, allow_scalar=True))
        put("platform_mass", _scalar(self.platform_mass, "inertia.platform_mass"))
        put("force_limit", _per_drive(self.force_limit, "drives.force_limit", positive=True, allow_scalar=True))
        put("viscous", _per_drive(self.viscous, "drives.viscous", non_negative=True, allow_scalar=True))
        put("coulomb", _per_drive(self.coulomb, "drives.coulomb", non_negative=True, allow_scalar=True))
        put("coulomb_smoothing", _scalar(self.coulomb_smoothing, "drives.coulomb_smoothing"))
        put("stroke", _interval(self.stroke, "drives.stroke"))
        put("encoder_resolution", _scalar(self.encoder_resolution, "encoders.resolution"))
        put("gravity", _vector(self.gravity, 3, "gravity"))
        put("home_pose", _vector(self.home_pose, 3, "home_pose"))
        lower = _vector(self.workspace_lower, 3, "workspace.lower")
        upper = _vector(self.workspace_upper, 3, "workspace.upper")
        for k, axis in enumerate(_TASK_NAMES):
            if not lower[k] < upper[k]:
                raise GeometryError(f"workspace.{axis} must be [lower, upper] with lower < upper, "
                                    f"got {[float(lower[k]), float(upper[k])]}")
        put("workspace_lower", lower)
        put("workspace_upper", upper)
        put("min_bar_height", _scalar(self.min_bar_height, "workspace.min_bar_height", allow_zero=True))
        margin, why = workspace_margin(self, self.home_pose)
        if margin <= 0.0:
            raise GeometryError(f"home_pose {self.home_pose.tolist()} is outside the workspace: {why}")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, DeltaRobot) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    # -- derived ---------------------------------------------------------------------------
    @property
    def lumped_slider_mass(self) -> np.ndarray:
        """ms_i = m1_i + m2_i / 2: what moves with slider i, (3,) [kg]."""
        return self.slider_mass + 0.5 * self.bar_mass

    @property
    def lumped_platform_mass(self) -> float:
        """mP = mp + sum(m2_i) / 2: what moves with the platform [kg]."""
        return float(self.platform_mass + 0.5 * np.sum(self.bar_mass))

    @property
    def column_offset(self) -> np.ndarray:
        """(column - platform joint) per leg, (3, 2) [m]: the horizontal reach at x = y = 0."""
        return np.column_stack([self.column_x - self.platform_x, self.column_y - self.platform_y])

    @cached_property
    def packed(self) -> np.ndarray:
        """The flat parameter array the compiled kernels read (``P_*`` layout), read-only."""
        p = np.zeros(P_SIZE)
        p[0:18] = self.geometry_vector()
        p[P_MS:P_MS + 3] = self.lumped_slider_mass
        p[P_MP] = self.lumped_platform_mass
        p[P_G:P_G + 3] = self.gravity
        p[P_VISC:P_VISC + 3] = self.viscous
        p[P_COUL:P_COUL + 3] = self.coulomb
        p[P_WIDTH] = self.coulomb_smoothing
        p[P_HMIN], p[P_HMAX] = self.stroke
        p.setflags(write=False)
        return p

    def geometry_vector(self) -> np.ndarray:
        """The 18 calibration parameters, field-major in ``GEOMETRY_FIELDS`` order."""
        return np.concatenate([getattr(self, f) for f in GEOMETRY_FIELDS])

    def with_geometry_vector(self, vector: Any) -> DeltaRobot:
        v = np.asarray(vector, dtype=float)
        if v.shape != (len(GEOMETRY_FIELDS) * NUM_DRIVES,):
            raise GeometryError(f"geometry vector must have {len(GEOMETRY_FIELDS) * NUM_DRIVES} entries, "
                                f"got shape {v.shape}")
        fields: dict[str, Any] = {f: v[k * NUM_DRIVES:(k + 1) * NUM_DRIVES].copy()
                                  for k, f in enumerate(GEOMETRY_FIELDS)}
        return dataclasses.replace(self, **fields)

    # -- YAML -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The robot YAML mapping that :func:`robot_from_dict` reads back exactly."""
        lo, hi = self.workspace_lower, self.workspace_upper
        return {
            "mechanism": self.mechanism,
            "geometry": {f: getattr(self, f).tolist() for f in GEOMETRY_FIELDS},
            "inertia": {"slider_mass": self.slider_mass.tolist(), "bar_mass": self.bar_mass.tolist(),
                        "platform_mass": self.platform_mass},
            "drives": {"force_limit": self.force_limit.tolist(), "viscous": self.viscous.tolist(),
                       "coulomb": self.coulomb.tolist(), "coulomb_smoothing": self.coulomb_smoothing,
                       "stroke": self.stroke.tolist()},
            "encoders": {"resolution": self.encoder_resolution},
            "gravity": self.gravity.tolist(),
            "home_pose": self.home_pose.tolist(),
            "workspace": {**{axis: [float(lo[k]), float(hi[k])] for k, axis in enumerate(_TASK_NAMES)},
                          "min_bar_height": self.min_bar_height},
        }


_SECTIONS = ("mechanism", "geometry", "inertia", "drives", "encoders", "gravity", "home_pose", "workspace",
             "calibration")
_SECTION_KEYS = {
    "inertia": ("slider_mass", "bar_mass", "platform_mass"),
    "drives": ("force_limit", "viscous", "coulomb", "coulomb_smoothing", "stroke"),
    "encoders": ("resolution",),
    "workspace": ("x", "y", "z", "min_bar_height"),
}


@lru_cache(maxsize=1)
def _default_dict() -> dict[str, Any]:
    """The default robot file's mapping (parsed once; callers only read it)."""
    return yaml.safe_load(resources.files("crosshead_model").joinpath(ROBOT_FILE).read_text())


def robot_from_dict(data: Mapping[str, Any]) -> DeltaRobot:
    """The Delta robot of a robot YAML mapping (``config/delta_3prs_robot.yaml``).

    ``mechanism: delta_3prs`` and the ``geometry`` section are required; the other sections
    default, key by key, to the default robot's. ``calibration`` is accepted and ignored.

    Raises:
        GeometryError: a missing, unknown or malformed field (the message names it).
    """
    _check_keys(data, _SECTIONS, "robot")
    if data.get("mechanism") != DeltaRobot.mechanism:
        raise GeometryError(f"robot.mechanism must be {DeltaRobot.mechanism!r}, got {data.get('mechanism')!r}")
    if "geometry" not in data:
        raise GeometryError("missing section geometry")
    geometry = data["geometry"]
    _check_keys(geometry, GEOMETRY_FIELDS, "geometry")
    missing = [f for f in GEOMETRY_FIELDS if f not in geometry]
    if missing:
        raise GeometryError(f"missing key geometry.{missing[0]}")
    defaults = _default_dict()
    merged: dict[str, Any] = {}
    for section, keys in _SECTION_KEYS.items():
        given = data.get(section)
        given = {} if given is None else given
        _check_keys(given, keys, section)
        merged[section] = {**(defaults.get(section) or {}), **given}
    for key in ("gravity", "home_pose"):
        merged[key] = data[key] if key in data else defaults[key]
    ws = merged["workspace"]
    axes = [_interval(ws[axis], f"workspace.{axis}") for axis in _TASK_NAMES]
    inertia, drives = merged["inertia"], merged["drives"]
    return DeltaRobot(
        **{f: geometry[f] for f in GEOMETRY_FIELDS},
        slider_mass=inertia["slider_mass"], bar_mass=inertia["bar_mass"], platform_mass=inertia["platform_mass"],
        force_limit=drives["force_limit"], viscous=drives["viscous"], coulomb=drives["coulomb"],
        coulomb_smoothing=drives["coulomb_smoothing"], stroke=drives["stroke"],
        encoder_resolution=merged["encoders"]["resolution"],
        gravity=merged["gravity"], home_pose=merged["home_pose"],
        workspace_lower=np.array([a[0] for a in axes]), workspace_upper=np.array([a[1] for a in axes]),
        min_bar_height=ws["min_bar_height"])


def default_robot() -> DeltaRobot:
    """The default Delta 3-PRS (``config/delta_3prs_robot.yaml``)."""
    return robot_from_dict(_default_dict())


def load_robot(path: str | Path | None = None) -> DeltaRobot:
    """A Delta robot YAML file (``None``: the default robot); GeometryError names the file and field."""
    if path is None:
        return default_robot()
    data = read_yaml_mapping(Path(path), "robot file")
    try:
        return robot_from_dict(data)
    except GeometryError as exc:
        raise GeometryError(f"{path}: {exc}") from None


# -- compiled kernels ----------------------------------------------------------------------
# Layout of the packed model: the 18-vector, then lumped masses, gravity, friction, stroke.
P_CX, P_CY, P_PX, P_PY, P_L, P_OFF = 0, 3, 6, 9, 12, 15
P_MS, P_MP, P_G = 18, 21, 22
P_VISC, P_COUL, P_WIDTH = 25, 28, 31
P_HMIN, P_HMAX = 32, 33
P_SIZE = 34


@njit(cache=True, error_model="numpy")
def _legs_into(p, q, qd, h, jac, hd, jdqd):
    """Slider heights h (3,), J (3, 3), h_dot = J q_dot and J_dot q_dot (3,) at (q, q_dot).

    Returns the number of legs that cannot be assembled (horizontal reach >= l) or whose
    slider would be outside the stroke; their entries are then meaningless (NaN).
    """
    bad = 0
    for i in range(3):
        dx = p[P_CX + i] - p[P_PX + i] - q[0]
        dy = p[P_CY + i] - p[P_PY + i] - q[1]
        length = p[P_L + i]
        w2 = length * length - dx * dx - dy * dy
        if w2 > 0.0:
            w = math.sqrt(w2)
        else:
            w = math.nan
            bad += 1
        hi = q[2] + w
        h[i] = hi
        if not (p[P_HMIN] <= hi <= p[P_HMAX]):
            bad += 1
        jac[i, 0] = dx / w
        jac[i, 1] = dy / w
        jac[i, 2] = 1.0
        # w w_dot = dx vx + dy vy; differentiating dx^2 + dy^2 + w^2 = l^2 twice gives
        # h_ddot = J q_ddot - (vx^2 + vy^2 + w_dot^2) / w
        wd = (dx * qd[0] + dy * qd[1]) / w
        hd[i] = wd + qd[2]
        jdqd[i] = -(qd[0] * qd[0] + qd[1] * qd[1] + wd * wd) / w
    return bad


@njit(cache=True, error_model="numpy")
def _terms_into(p, q, qd, h, jac, hd, jdqd, mass, bias, grav):
    """The kinematics of ``_legs_into`` plus M (3, 3), c (3,) and g (3,); returns the bad count."""
    bad = _legs_into(p, q, qd, h, jac, hd, jdqd)
    mp = p[P_MP]
    gz = p[P_G + 2]
    for r in range(3):
        b = 0.0
        g = 0.0
        for i in range(3):
            b += p[P_MS + i] * jac[i, r] * jdqd[i]
            g += p[P_MS + i] * jac[i, r]
        bias[r] = b
        # sliders feel only the z component of gravity: they move along their columns
        grav[r] = mp * p[P_G + r] + gz * g
        for c in range(3):
            s = 0.0
            for i in range(3):
                s += p[P_MS + i] * jac[i, r] * jac[i, c]
            mass[r, c] = s + (mp if r == c else 0.0)
    return bad


@njit(cache=True, error_model="numpy")
def _friction_force(p, i, rate):
    """Viscous plus tanh-smoothed Coulomb friction of drive i at slider rate [N]."""
    return p[P_VISC + i] * rate + p[P_COUL + i] * math.tanh(rate / p[P_WIDTH])


# the integrated state: pose, rates, work of u, friction loss, brake anchors [m], brake work
Y_WORK, Y_FRICTION, Y_ANCHOR, Y_BRAKE = 6, 7, 8, 11
Y_SIZE = 12
# scratch layout of the simulator kernels
W_H, W_JAC, W_HD, W_JDQD, W_MASS, W_BIAS, W_GRAV, W_RHS, W_QDD = 0, 3, 12, 15, 18, 27, 30, 33, 36
W_K = 39                  # k1..k4 and tmp, Y_SIZE each
W_Y0 = W_K + 5 * Y_SIZE   # the state at the start of a step, restored if the step fails
# the brakes of locked drives during a step: engaged, capacity, stiffness, damping (3,) each, any
W_BRAKE_ON = W_Y0 + Y_SIZE
W_BRAKE_CAP, W_BRAKE_K, W_BRAKE_C, W_BRAKE_ANY = W_BRAKE_ON + 3, W_BRAKE_ON + 6, W_BRAKE_ON + 9, W_BRAKE_ON + 12
W_SIZE = W_BRAKE_ANY + 1


@njit(cache=True, error_model="numpy")
def _derivative(p, y, u, dy, w):
    """dy = f(y, u) for y = (q, q_dot, work of u, friction loss, brake anchors, brake work),
    (Y_SIZE,); returns the bad count."""
    h = w[W_H:W_JAC]
    jac = w[W_JAC:W_HD].reshape((3, 3))
    hd = w[W_HD:W_JDQD]
    jdqd = w[W_JDQD:W_MASS]
    mass = w[W_MASS:W_BIAS].reshape((3, 3))
    bias = w[W_BIAS:W_GRAV]
    grav = w[W_GRAV:W_RHS]
    rhs = w[W_RHS:W_QDD]
    qdd = w[W_QDD:W_K]
    bad = _terms_into(p, y[0:3], y[3:6], h, jac, hd, jdqd, mass, bias, grav)
    power_u = 0.0
    power_f = 0.0
    power_b = 0.0
    full = dy.shape[0] == Y_SIZE         # brake states integrated (only with a locked drive)
    braking = full and w[W_BRAKE_ANY] != 0.0
    for r in range(3):
        rhs[r] = grav[r] - bias[r]
    for i in range(3):
        f = _friction_force(p, i, hd[i])
        power_u += u[i] * hd[i]
        power_f += f * hd[i]
        net = u[i] - f
        if full:
            dy[Y_ANCHOR + i] = 0.0
        if braking and w[W_BRAKE_ON + i] != 0.0:
            fb, slip = brake_torque(w[W_BRAKE_K + i], w[W_BRAKE_C + i], w[W_BRAKE_CAP + i],
                                    h[i] - y[Y_ANCHOR + i], hd[i])
            dy[Y_ANCHOR + i] = slip
            power_b += fb * hd[i]
            net -= fb
        for r in range(3):
            rhs[r] += jac[i, r] * net
    solve3_spd(mass, rhs, qdd)
    for r in range(3):
        dy[r] = y[3 + r]
        dy[3 + r] = qdd[r]
    dy[Y_WORK] = power_u
    dy[Y_FRICTION] = power_f
    if full:
        dy[Y_BRAKE] = power_b
    return bad


@njit(cache=True, error_model="numpy")
def _rk4(p, y, u, dt, substeps, w):
    """Advance y by dt with fixed RK4 substeps, u held; returns the bad count met."""
    h = dt / substeps
    n = y.shape[0]
    k1 = w[W_K:W_K + n]
    k2 = w[W_K + n:W_K + 2 * n]
    k3 = w[W_K + 2 * n:W_K + 3 * n]
    k4 = w[W_K + 3 * n:W_K + 4 * n]
    tmp = w[W_K + 4 * n:W_K + 5 * n]
    bad = 0
    for _ in range(substeps):
        bad += _derivative(p, y, u, k1, w)
        for j in range(n):
            tmp[j] = y[j] + 0.5 * h * k1[j]
        bad += _derivative(p, tmp, u, k2, w)
        for j in range(n):
            tmp[j] = y[j] + 0.5 * h * k2[j]
        bad += _derivative(p, tmp, u, k3, w)
        for j in range(n):
            tmp[j] = y[j] + h * k3[j]
        bad += _derivative(p, tmp, u, k4, w)
        for j in range(n):
            y[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    return bad


# sensor/actuator array of the step kernel (the fault table of plant_simulator at its end),
# and its output array
S_OFF, S_LIMIT, S_BRAKE_K, S_BRAKE_C = 0, 3, 6, 9           # (3,) each
S_RES, S_QUANT, S_DIFF = 12, 13, 14                          # scalars (flags as 0.0 / 1.0)
S_ZERO_FAILED, S_HAS_LOCK, S_HAS_ENC, S_NFAULT = 15, 16, 17, 18
S_FAULTS = 19
S_SIZE = S_FAULTS
O_APPLIED, O_CLIPPED, O_READ, O_LAST, O_RATES, O_REPORTED = 0, 3, 6, 9, 12, 15
O_SIZE = 18
STEP_OK, STEP_LEFT_WORKSPACE, STEP_BAD_EFFORT = 0, 1, 2


@njit(cache=True, error_model="numpy")
def _faults(s):
    """The fault table inside the sensor/actuator array (a view)."""
    nf = int(s[S_NFAULT])
    return s[S_FAULTS:S_FAULTS + nf * F_SIZE].reshape((nf, F_SIZE))


@njit(cache=True, error_model="numpy")
def _sense(p, s, y, noise, fnoise, t, period, first, out, w):
    """Encoder readings and drive rates at state y (sampled at time t) into out (the previous
    readings kept), the encoder faults applied."""
    h = w[W_H:W_JAC]
    jac = w[W_JAC:W_HD].reshape((3, 3))
    hd = w[W_HD:W_JDQD]
    jdqd = w[W_JDQD:W_MASS]
    bad = _legs_into(p, y[0:3], y[3:6], h, jac, hd, jdqd)
    res = s[S_RES]
    for i in range(3):
        out[O_LAST + i] = out[O_READ + i]
        reading = h[i] + s[S_OFF + i] + noise[i]
        if s[S_QUANT] != 0.0:
            reading = np.rint(reading / res) * res
        out[O_READ + i] = reading
    for i in range(3):
        if s[S_DIFF] != 0.0:
            out[O_RATES + i] = 0.0 if first else (out[O_READ + i] - out[O_LAST + i]) / period
        else:
            out[O_RATES + i] = hd[i]
    if s[S_HAS_ENC] != 0.0:
        encoder_faults(_faults(s), fnoise, t, period, first, s[S_DIFF] != 0.0, 3, out, O_READ, O_LAST, O_RATES)
    return bad


@njit(cache=True, error_model="numpy")
def _apply(s, u_cmd, time, out):
    """Saturate the commanded efforts, apply the effort faults acting at ``time``; False if an
    effort is not finite."""
    for i in range(3):
        if not math.isfinite(u_cmd[i]):
            return False
    faults = _faults(s)
    zero_failed = s[S_ZERO_FAILED] != 0.0
    for i in range(3):
        lim = s[S_LIMIT + i]
        ui = u_cmd[i]
        out[O_CLIPPED + i] = 1.0 if abs(ui) > lim else 0.0
        ui = min(max(ui, -lim), lim)
        applied, reported = torque_faults(faults, i, time, ui, zero_failed)
        out[O_APPLIED + i] = applied
        out[O_REPORTED + i] = reported
    return True


@njit(cache=True, error_model="numpy")
def _engage_brakes(p, s, y, time, w):
    """Set the brakes of the locked drives for the step starting at ``time``: a brake that
    engages anchors where its slider is now."""
    faults = _faults(s)
    h = w[W_H:W_JAC]
    _legs_into(p, y[0:3], y[3:6], h, w[W_JAC:W_HD].reshape((3, 3)), w[W_HD:W_JDQD], w[W_JDQD:W_MASS])
    engaged = 0.0
    for i in range(3):
        on, cap = brake_at(faults, i, time)
        if on and w[W_BRAKE_ON + i] == 0.0:
            y[Y_ANCHOR + i] = h[i]
        w[W_BRAKE_ON + i] = 1.0 if on else 0.0
        w[W_BRAKE_CAP + i] = cap
        w[W_BRAKE_K + i] = s[S_BRAKE_K + i]
        w[W_BRAKE_C + i] = s[S_BRAKE_C + i]
        if on:
            engaged = 1.0
    w[W_BRAKE_ANY] = engaged


@njit(cache=True, error_model="numpy")
def _plant_step(p, s, y, u_cmd, time, t_next, period, substeps, braked, noise, fnoise, out, w):
    """One control period from ``time`` to ``t_next``: saturate, apply faults, integrate
    (unless braked), sense."""
    if not _apply(s, u_cmd, time, out):
        return STEP_BAD_EFFORT
    if s[S_HAS_LOCK] != 0.0:
        _engage_brakes(p, s, y, time, w)
    if not braked:
        for j in range(y.shape[0]):
            w[W_Y0 + j] = y[j]
        if _rk4(p, y, out[O_APPLIED:O_APPLIED + 3], period, substeps, w):
            for j in range(y.shape[0]):
                y[j] = w[W_Y0 + j]
            return STEP_LEFT_WORKSPACE
    _sense(p, s, y, noise, fnoise, t_next, period, False, out, w)
    return STEP_OK


@njit(cache=True, error_model="numpy")
def _fk_residual(p, q, hs, resid, jr):
    """Per-leg residual |S_i - P_i(q)| - l_i [m] for slider heights hs, and its Jacobian
    (3, 3); returns the cost."""
    cost = 0.0
    for i in range(3):
        dx = p[P_CX + i] - p[P_PX + i] - q[0]
        dy = p[P_CY + i] - p[P_PY + i] - q[1]
        dz = hs[i] - q[2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        resid[i] = dist - p[P_L + i]
        jr[i, 0] = -dx / dist
        jr[i, 1] = -dy / dist
        jr[i, 2] = -dz / dist
        cost += resid[i] * resid[i]
    return cost


@njit(cache=True, error_model="numpy")
def _fk_solve(p, readings, guess, max_iter, tol, pose, resid):
    """Pose from the encoder readings (3,) by Levenberg-Marquardt on the 3 leg residuals.

    Three equations in three unknowns: Newton's method near a solution (the damping falls
    to 1e-12), a least-squares fit when the readings admit none. Returns the iterations
    used, negative if the step did not fall below ``tol`` [m].
    """
    q = np.empty(3)
    hs = np.empty(3)
    for r in range(3):
        q[r] = guess[r]
        hs[r] = readings[r] - p[P_OFF + r]
    jr = np.empty((3, 3))
    jtmp = np.empty((3, 3))
    r_new = np.empty(3)
    a = np.empty((3, 3))
    am = np.empty((3, 3))
    g = np.empty(3)
    dq = np.empty(3)
    trial = np.empty(3)
    mu = 1e-6
    cost = _fk_residual(p, q, hs, resid, jr)
    for it in range(max_iter):
        for r in range(3):
            s = 0.0
            for i in range(3):
                s += jr[i, r] * resid[i]
            g[r] = -s
            for c in range(3):
                s = 0.0
                for i in range(3):
                    s += jr[i, r] * jr[i, c]
                a[r, c] = s
        for _ in range(40):
            for r in range(3):
                for c in range(3):
                    am[r, c] = a[r, c]
                am[r, r] += mu * (a[r, r] + 1e-12)
            solve3_spd(am, g, dq)
            for r in range(3):
                trial[r] = q[r] + dq[r]
            cost_new = _fk_residual(p, trial, hs, r_new, jtmp)
            if cost_new <= cost:
                for r in range(3):
                    q[r] = trial[r]
                    resid[r] = r_new[r]
                    for c in range(3):
                        jr[r, c] = jtmp[r, c]
                cost = cost_new
                mu = max(mu * 0.1, 1e-12)
                break
            mu *= 10.0
        if math.sqrt(dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2]) < tol:
            for r in range(3):
                pose[r] = q[r]
            return it + 1
    for r in range(3):
        pose[r] = q[r]
    return -max_iter


# -- kinematics ----------------------------------------------------------------------------------
def _reach(model: DeltaRobot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal reach |(dx_i, dy_i)| (3,) and w_i^2 = l_i^2 - reach^2 (3,) [m, m^2]."""
    dx = model.column_x - model.platform_x - q[0]
    dy = model.column_y - model.platform_y - q[1]
    reach2 = dx * dx + dy * dy
    return np.sqrt(reach2), model.bar_length ** 2 - reach2


def _unreachable(model: DeltaRobot, q: np.ndarray) -> tuple[str, int] | None:
    reach, w2 = _reach(model, q)
    where = f"pose ({q[0]:.4f}, {q[1]:.4f}, {q[2]:.4f}) m is unreachable"
    lo, hi = model.stroke
    for i in range(NUM_DRIVES):
        if not w2[i] > 0.0:
            return (f"{where}: bar {i + 1} would need a horizontal reach of {reach[i]:.4f} m "
                    f">= its length {model.bar_length[i]:.4f} m"), i
        h = q[2] + math.sqrt(w2[i])
        if not lo <= h <= hi:
            return (f"{where}: slider {i + 1} would be at h = {h:.4f} m, outside its stroke "
                    f"[{lo:.4f}, {hi:.4f}] m"), i
    return None


def slider_heights(model: DeltaRobot, pose) -> np.ndarray:
    """True slider heights h (3,) [m] at a pose (encoder readings minus their offsets).

    Raises:
        UnreachablePoseError: a bar cannot reach or a slider would leave its stroke.
    """
    q = _pose(pose)
    problem = _unreachable(model, q)
    if problem is not None:
        raise UnreachablePoseError(problem[0], leg=problem[1])
    return q[2] + np.sqrt(_reach(model, q)[1])


def inverse_kinematics(model: DeltaRobot, pose) -> np.ndarray:
    """Encoder readings (3,) [m] at a pose: h_i + encoder_offset_i (UnreachablePoseError naming the leg)."""
    return slider_heights(model, pose) + model.encoder_offset


def cold_start_poses(model: DeltaRobot) -> list[np.ndarray]:
    """Starting poses of a search without readings: home, then the workspace box's corners
    at home height and its centre at the bottom and top."""
    home = np.array(model.home_pose, dtype=float)
    lo, hi = model.workspace_lower, model.workspace_upper
    mid = 0.5 * (lo + hi)
    starts = [home] + [np.array([x, y, home[2]]) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]
    return starts + [np.array([mid[0], mid[1], z]) for z in (lo[2], hi[2])]


def _cold_starts(model: DeltaRobot, hs: np.ndarray) -> list[np.ndarray]:
    """Starting poses below the sliders for heights hs: the centred estimate (each bar as
    at x = y = 0), then :func:`cold_start_poses`."""
    reach2 = np.sum(model.column_offset ** 2, axis=1)
    w0 = np.sqrt(np.maximum(model.bar_length ** 2 - reach2, 0.25 * model.bar_length ** 2))
    return [np.array([0.0, 0.0, float(np.mean(hs - w0))])] + cold_start_poses(model)


def leg_residuals(model: DeltaRobot, readings, pose) -> np.ndarray:
    """|S_i - P_i| - l_i per leg (3,) [m], the slider joint S_i from reading i; 0 for a NaN reading."""
    q = _pose(pose)
    phi = np.asarray(readings, dtype=float).reshape(NUM_DRIVES)
    present = np.isfinite(phi)
    dx = model.column_x - model.platform_x - q[0]
    dy = model.column_y - model.platform_y - q[1]
    dz = np.where(present, phi, 0.0) - model.encoder_offset - q[2]
    return np.where(present, np.sqrt(dx * dx + dy * dy + dz * dz) - model.bar_length, 0.0)


#: the forward kinematics solver's tolerance on the step [m] and iteration cap
_FK_TOLERANCE = 1e-12
_FK_ITERATIONS = 60


#: readings whose best fit misses a bar length by more than this [m] admit no pose
CONSISTENT_RESIDUAL = 1e-9


class InconsistentReadingsError(ForwardKinematicsError):
    """The three spheres have no common point: no pose at all closes the loops.

    Attributes:
        fit: the least-squares fit (``converged`` False); its residual per leg measures the
            inconsistency (the fit is not a posture of the robot: with no redundant drive,
            a misfit means a bar would have to point up or lie horizontal).
    """

    def __init__(self, message: str, fit: FKResult):
        super().__init__(message)
        self.fit = fit


def forward_kinematics(model: DeltaRobot, readings, guess=None, *, max_iterations: int = _FK_ITERATIONS,
                       tolerance: float = _FK_TOLERANCE) -> FKResult:
    """Platform pose from the three encoder readings (the three-sphere intersection below
    the sliders).

    Args:
        readings: (3,) [m], as the encoders report them (offsets included).
        guess: warm start (3,), typically the previous pose; ``None`` (or a guess that does
            not converge into the assembly mode) starts from the centred estimate, home and
            :func:`cold_start_poses`.
        tolerance: stop when the Newton step is below this [m].

    Returns:
        FKResult with the residual per leg |S_i - P_i| - l_i [m] (~0: three equations, three
        unknowns).

    Raises:
        InconsistentReadingsError: no pose closes the loops (a ForwardKinematicsError whose
            ``fit`` holds the least-squares misfit).
        ForwardKinematicsError: the only poses that close the loops have a bar pointing up.
    """
    phi = np.asarray(readings, dtype=float)
    if phi.shape != (NUM_DRIVES,) or not np.all(np.isfinite(phi)):
        raise ValueError(f"readings must be {NUM_DRIVES} finite numbers [m], got {readings!r}")
    hs = phi - model.encoder_offset
    p = model.packed
    pose = np.empty(3)
    resid = np.empty(3)

    def starts():
        if guess is not None:
            yield np.array(guess, dtype=float).reshape(3)
        yield from _cold_starts(model, hs)     # only when the guess does not do

    fit: FKResult | None = None
    for start in starts():
        it = _fk_solve(p, phi, start, max_iterations, tolerance, pose, resid)
        if not np.all(np.isfinite(pose)):
            continue
        cand = FKResult(pose.copy(), resid.copy(), abs(it), False)
        # the assembly mode: every bar runs down from its slider (the mirror solution above
        # the sliders' plane also closes the loops)
        if it > 0 and cand.residual_norm < CONSISTENT_RESIDUAL and np.all(hs - pose[2] > 0.0):
            return FKResult(cand.pose, cand.residual, cand.iterations, True)
        if fit is None or cand.residual_norm < fit.residual_norm:
            fit = cand
    where = f"encoder readings {np.round(phi, 7).tolist()} m"
    if fit is not None and fit.residual_norm >= CONSISTENT_RESIDUAL:
        raise InconsistentReadingsError(
            f"no pose matches {where}: the best fit misses the bar lengths by "
            f"{np.round(fit.residual * 1e3, 4).tolist()} mm", fit)
    raise ForwardKinematicsError(f"no pose below the sliders matches {where}")


def workspace_margin(model: DeltaRobot, pose) -> tuple[float, str]:
    """(margin [m], what limits it) at a pose: the smallest distance to a box face, a stroke
    end, or the bar limit h_i - z = min_bar_height; <= 0 outside. Never raises for a pose
    that cannot be assembled (its bar margin is then minus the excess reach)."""
    q = _pose(pose)
    lo, hi = model.workspace_lower, model.workspace_upper
    limits: list[tuple[float, str]] = []
    for k, axis in enumerate(_TASK_NAMES):
        limits.append((float(q[k] - lo[k]), f"{axis} at the workspace face {axis} = {lo[k]:.4f} m"))
        limits.append((float(hi[k] - q[k]), f"{axis} at the workspace face {axis} = {hi[k]:.4f} m"))
    reach, w2 = _reach(model, q)
    h_lo, h_hi = model.stroke
    for i in range(NUM_DRIVES):
        if w2[i] > 0.0:
            w = math.sqrt(w2[i])
            limits.append((w - model.min_bar_height, f"bar {i + 1} near horizontal (h - z = {w:.4f} m)"))
            limits.append((q[2] + w - h_lo, f"slider {i + 1} at the bottom of its stroke"))
            limits.append((h_hi - q[2] - w, f"slider {i + 1} at the top of its stroke"))
        else:
            limits.append((float(model.bar_length[i] - reach[i]) - model.min_bar_height,
                           f"bar {i + 1} cannot reach (horizontal distance {reach[i]:.4f} m >= its length)"))
    return min(limits, key=lambda m: m[0])


def margin_figures(model: DeltaRobot, pose) -> dict[str, MarginFigure]:
    """Bar margin (the smallest (h_i - z) / l_i: 1 with a vertical bar, 0 with a horizontal
    one) and the inverse condition of J (all task coordinates are lengths, so J is not scaled)."""
    q = _pose(pose)
    _, w2 = _reach(model, q)
    w = np.sqrt(np.maximum(w2, 0.0))
    ratio = w / model.bar_length
    leg = int(np.argmin(ratio))
    dx = model.column_x - model.platform_x - q[0]
    dy = model.column_y - model.platform_y - q[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        jac = np.column_stack([dx / w, dy / w, np.ones(NUM_DRIVES)])
    if np.all(np.isfinite(jac)):
        sv = np.linalg.svd(jac, compute_uv=False)
        inverse_condition = float(sv[-1] / sv[0])
    else:
        inverse_condition = 0.0
    return {
        "bar_margin": MarginFigure(float(ratio[leg]), "bar margin", f"bar {leg + 1} is near horizontal"),
        "inverse_condition": MarginFigure(inverse_condition, "inverse condition", "the Jacobian is ill-conditioned"),
    }


# -- dynamics ----------------------------------------------------------------------------
def friction(model: DeltaRobot, drive_rates) -> np.ndarray:
    """Drive friction forces (3,) [N] at slider rates (3,) [m/s]: c_v v + c_C tanh(v / w)."""
    v = np.asarray(drive_rates, dtype=float)
    return model.viscous * v + model.coulomb * np.tanh(v / model.coulomb_smoothing)


def gravity_potential(model: DeltaRobot, pose) -> float:
    """Gravitational potential energy of sliders and platform [J] (zero at h = 0, z = 0)."""
    q = _pose(pose)
    h = slider_heights(model, q)
    g = model.gravity
    # the sliders' horizontal position is fixed, so only their height enters
    return float(-(model.lumped_platform_mass * g @ q + g[2] * model.lumped_slider_mass @ h))


def stable_substeps(model: DeltaRobot, period: float, *, safety: float = 0.5) -> int:
    """Smallest RK4 substep count that resolves the stiffest friction mode at this period.

    The smoothed Coulomb term has slope c_C / w at rest; a drive sees at least its slider's
    lumped mass ms_i along its axis (the drive-space mass is Ms + J^-T mP J^-1), so the mode
    rate is at most (c_v + c_C / w) / ms_i. ``safety`` is the h * rate aimed at (RK4 is
    stable below 2.78).
    """
    rate = np.max((model.viscous + model.coulomb / model.coulomb_smoothing) / model.lumped_slider_mass)
    return max(1, int(np.ceil(period * rate / safety)))


# -- the DAE with multipliers: the independent check ---------------------------------------------
def _constraint_pieces(model: DeltaRobot) -> tuple[np.ndarray, np.ndarray]:
    """d_i(s) = a_i + D_i s, the vector from platform joint to slider joint of leg i.

    Returns a (3, 3) and D (3, 3, 6); the constraints are Phi_i = |d_i|^2 - l_i^2.
    """
    a = np.zeros((NUM_DRIVES, 3))
    a[:, 0] = model.column_x - model.platform_x
    a[:, 1] = model.column_y - model.platform_y
    d = np.zeros((NUM_DRIVES, 3, 6))
    for i in range(NUM_DRIVES):
        d[i, :, 3:6] = -np.eye(3)
        d[i, 2, i] = 1.0
    return a, d


def constraint_residual(model: DeltaRobot, s) -> np.ndarray:
    """Phi(s) (3,) [m^2] for s = (h_1, h_2, h_3, x, y, z): zero when the legs are assembled."""
    a, d = _constraint_pieces(model)
    vec = a + d @ np.asarray(s, dtype=float)
    return np.sum(vec * vec, axis=1) - model.bar_length ** 2


def constraint_jacobian(model: DeltaRobot, s) -> np.ndarray:
    """Phi_s (3, 6)."""
    a, d = _constraint_pieces(model)
    vec = a + d @ np.asarray(s, dtype=float)
    return 2.0 * np.einsum("ik,ikj->ij", vec, d)


def dae_state(model: DeltaRobot, pose, velocity) -> tuple[np.ndarray, np.ndarray]:
    """s (6,) with the sliders solved from Phi(s) = 0 below them, and s_dot from Phi_s s_dot = 0."""
    q = _pose(pose)
    a, _ = _constraint_pieces(model)
    horizontal = a[:, :2] - q[:2]
    vertical2 = model.bar_length ** 2 - np.sum(horizontal ** 2, axis=1)
    if np.any(vertical2 <= 0.0):
        slider_heights(model, q)     # raises naming the leg
    s = np.concatenate([q[2] + np.sqrt(vertical2), q])
    phi_s = constraint_jacobian(model, s)
    sd = np.concatenate([np.zeros(3), np.asarray(velocity, dtype=float).reshape(3)])
    sd[:3] = np.linalg.solve(phi_s[:, :3], -phi_s[:, 3:] @ sd[3:])
    return s, sd


def solve_dae(model: DeltaRobot, pose, velocity, efforts) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The KKT system [Ms Phi_s^T; Phi_s 0] [s_ddot; lambda] = [Q; -Phi_s_dot s_dot].

    Ms = diag(ms, ms, ms, mP, mP, mP) (paper 002's lumped masses), Q the drive efforts minus
    friction on the sliders plus gravity on every mass. Nothing of the task-space kernels is
    used. Returns (s, s_dot, s_ddot, lambda); lambda [N/m] are the multipliers of Phi = |d|^2 - l^2.
    """
    s, sd = dae_state(model, pose, velocity)
    _, d = _constraint_pieces(model)
    phi_s = constraint_jacobian(model, s)
    ms = np.concatenate([model.lumped_slider_mass, np.full(3, model.lumped_platform_mass)])
    g = model.gravity
    u = np.asarray(efforts, dtype=float).reshape(3)
    force = np.concatenate([u - friction(model, sd[:3]) + model.lumped_slider_mass * g[2],
                            model.lumped_platform_mass * g])
    # Phi_i = |a_i + D_i s|^2 - l_i^2 is quadratic: d/dt (Phi_s) s_dot = 2 |D_i s_dot|^2
    rate = d @ sd
    gamma = -2.0 * np.sum(rate * rate, axis=1)
    kkt = np.block([[np.diag(ms), phi_s.T], [phi_s, np.zeros((3, 3))]])
    sol = np.linalg.solve(kkt, np.concatenate([force, gamma]))
    return s, sd, sol[:6], sol[6:]


def forward_dynamics_dae(model: DeltaRobot, pose, velocity, efforts) -> np.ndarray:
    """Platform acceleration q_ddot (3,) [m/s^2] from the DAE of :func:`solve_dae`."""
    return solve_dae(model, pose, velocity, efforts)[2][3:]


# -- the plant ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DeltaPlant:
    """The true Delta robot and its sensors.

    Attributes:
        model: the true robot (geometry with deviations, true encoder offsets, friction).
        nominal: the robot the plant was drawn from (what a controller would be given).
        noise_sigma: encoder noise standard deviation [m] (0: none).
        quantize: round readings to whole encoder counts.
        velocity_source: "true" (the drive reports its true rate) or "differenced" (rate from
            successive readings, as a drive without a velocity sensor).
        faults: what fails during the run (``plant.DriveFault``, drives 0-based; encoder
            values in m, effort values in N).
        seed: the seed of the deviations and of the noise streams.
        torque_resolution: the drives deliver their command rounded to this step [N] (0:
            exactly); the drive backend applies it, as for the Crosshead.
        failed_effort: what a drive whose motor delivers nothing (torque_loss, locked)
            reports: "command" or "zero" (as for the Crosshead).
    """

    model: DeltaRobot
    nominal: DeltaRobot
    noise_sigma: float = 0.0
    quantize: bool = True
    velocity_source: str = "true"
    faults: tuple[DriveFault, ...] = ()
    seed: int = 0
    torque_resolution: float = 0.0
    failed_effort: str = "command"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise GeometryError(f"encoders.noise_sigma must be >= 0 [m], got {self.noise_sigma}")
        if not (np.isfinite(self.torque_resolution) and self.torque_resolution >= 0):
            raise GeometryError(f"torque_resolution must be >= 0 [N], got {self.torque_resolution}")
        if self.velocity_source not in VELOCITY_SOURCES:
            raise GeometryError(f"velocity_source must be one of {', '.join(VELOCITY_SOURCES)}, "
                                f"got {self.velocity_source!r}")
        if self.failed_effort not in FAILED_EFFORTS:
            raise GeometryError(f"failed_effort must be one of {', '.join(FAILED_EFFORTS)}, "
                                f"got {self.failed_effort!r}")
        for f in self.faults:
            if not isinstance(f, DriveFault) or not 0 <= f.drive < NUM_DRIVES:
                raise GeometryError(f"fault must be a DriveFault of drive 1..{NUM_DRIVES} (0-based below "
                                    f"{NUM_DRIVES}), got {f}")

    @property
    def has_unmodelled_error(self) -> bool:
        """Always False: the Delta plant has no error outside its model."""
        return False

    def encoder_readings(self, heights, rng: np.random.Generator | None = None) -> np.ndarray:
        """What the encoders report for true slider heights (3,) [m]: h + offset + noise,
        rounded to whole counts when ``quantize``."""
        reading = np.asarray(heights, dtype=float) + self.model.encoder_offset
        if self.noise_sigma > 0.0 and rng is not None:
            reading = reading + rng.normal(0.0, self.noise_sigma, NUM_DRIVES)
        if self.quantize:
            res = self.model.encoder_resolution
            reading = np.rint(reading / res) * res
        return reading


def datum_indices() -> np.ndarray:
    """Indices of the datum quantities in the 18-vector, (6,)."""
    return np.array([GEOMETRY_FIELDS.index(f) * NUM_DRIVES + i for f, i in DATUM], dtype=int)


def generate_plant(nominal: DeltaRobot | None = None, *, seed: int = 0, geometry_sigma: float = 3e-4,
                   offset_sigma: float = 1e-4, friction_sigma: float = 0.0, noise_sigma: float = 0.0,
                   quantize: bool = True, velocity_source: str = "true", faults: tuple[DriveFault, ...] = (),
                   torque_resolution: float = 0.0, failed_effort: str = "command") -> DeltaPlant:
    """Draw a plant from the nominal robot (the default robot if None), reproducibly by ``seed``.

    Args:
        geometry_sigma: std of every column, platform-joint and bar-length deviation [m].
        offset_sigma: std of the encoder offsets [m].
        friction_sigma: relative std of the true friction coefficients (0: as nominal).
    The datum quantities (the column positions) are kept exact.
    """
    nominal = default_robot() if nominal is None else nominal
    for name, value in (("geometry_sigma", geometry_sigma), ("offset_sigma", offset_sigma),
                        ("friction_sigma", friction_sigma)):
        if not np.isfinite(value) or value < 0:
            raise GeometryError(f"{name} must be >= 0, got {value}")
    rng = np.random.default_rng(seed)
    n_geo = (len(GEOMETRY_FIELDS) - 1) * NUM_DRIVES
    dev = np.concatenate([rng.normal(0.0, geometry_sigma, n_geo), rng.normal(0.0, offset_sigma, NUM_DRIVES)])
    dev[datum_indices()] = 0.0
    model = nominal.with_geometry_vector(nominal.geometry_vector() + dev)
    scale = np.clip(1.0 + friction_sigma * rng.normal(size=(2, NUM_DRIVES)), 0.0, None)
    if friction_sigma > 0:
        model = dataclasses.replace(model, viscous=model.viscous * scale[0], coulomb=model.coulomb * scale[1])
    return DeltaPlant(model=model, nominal=nominal, noise_sigma=float(noise_sigma), quantize=bool(quantize),
                      velocity_source=velocity_source, faults=tuple(faults), seed=int(seed),
                      torque_resolution=float(torque_resolution), failed_effort=failed_effort)


def perfect_plant(nominal: DeltaRobot | None = None) -> DeltaPlant:
    """A plant exactly equal to the nominal robot, with unquantized, noise-free encoders."""
    nominal = default_robot() if nominal is None else nominal
    return DeltaPlant(model=nominal, nominal=nominal, quantize=False)


_PLANT_KEYS = ("mechanism", "nominal", "seed", "deviations", "encoders", "velocity_source", "faults",
               "torque_resolution", "failed_effort")


def plant_from_dict(data: Mapping[str, Any], *, base_dir: Path | None = None) -> DeltaPlant:
    """A plant from its YAML mapping (see ``config/delta_3prs_plant.yaml``)."""
    _check_keys(data, _PLANT_KEYS, "plant")
    if data.get("mechanism", "delta_3prs") != "delta_3prs":
        raise GeometryError(f"plant.mechanism must be 'delta_3prs' here, got {data['mechanism']!r}")
    nominal_ref = data.get("nominal", "default")
    if nominal_ref in (None, "default"):
        nominal = default_robot()
    else:
        path = Path(nominal_ref)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        nominal = load_robot(path)
    dev = dict(data.get("deviations") or {})
    _check_keys(dev, ("geometry_sigma", "encoder_offset_sigma", "friction_sigma"), "plant.deviations")
    enc = dict(data.get("encoders") or {})
    _check_keys(enc, ("noise_sigma", "quantize"), "plant.encoders")
    faults = faults_from_entries(data.get("faults"), NUM_DRIVES)
    try:
        return generate_plant(
            nominal, seed=int(data.get("seed", 0)),
            geometry_sigma=float(dev.get("geometry_sigma", 3e-4)),
            offset_sigma=float(dev.get("encoder_offset_sigma", 1e-4)),
            friction_sigma=float(dev.get("friction_sigma", 0.0)),
            noise_sigma=float(enc.get("noise_sigma", 0.0)), quantize=bool(enc.get("quantize", True)),
            velocity_source=str(data.get("velocity_source", "true")), faults=faults,
            torque_resolution=float(data.get("torque_resolution", 0.0)),
            failed_effort=str(data.get("failed_effort", "command")))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, GeometryError):
            raise
        raise GeometryError(f"plant: {exc}") from None


def load_plant(path: str | Path | None = None, **overrides: Any) -> DeltaPlant:
    """Load a Delta plant YAML file (``None``: the default plant); ``overrides`` replace its keys."""
    if path is None:
        data, base = yaml.safe_load(resources.files("crosshead_model").joinpath(PLANT_FILE).read_text()), None
    else:
        path = Path(path)
        data, base = read_yaml_mapping(path, "plant file"), path.parent
    return plant_from_dict({**data, **overrides}, base_dir=base)


# -- the plant simulator -------------------------------------------------------------------------
#: a control law for :meth:`DeltaPlantSimulator.step_law`: (time [s], h (3,) [m], h_dot (3,)
#: [m/s], pose (3,) [m], velocity (3,) [m/s]) -> drive efforts (3,) [N]
ControlLaw = Callable[[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray], Any]


class DeltaPlantSimulator:
    """Fixed-step simulator of a :class:`DeltaPlant` (the interface of ``plant_simulator.PlantSimulator``).

    The state is (q, q_dot) = (x, y, z and rates) plus two integrated energies (the work of the
    drive forces and the friction loss); slider heights always come from closed-form IK of the
    true geometry, so the loops never drift. ``step`` holds the efforts for one period (zero-
    order hold), saturates them at the force limit, applies the drive faults and integrates
    with fixed RK4 substeps (``stable_substeps``; with a locked slider also its brake's,
    ``plant_simulator.brake_substeps``). The workspace the simulator enforces is the physical
    one: every bar assembled and every slider within its stroke.

    Faults (``plant.DriveFault``) work as in the Crosshead's simulator (see
    ``plant_simulator``): the brake of a locked slider is a stiff spring-damper about where the
    slider was when it engaged, clipped at its capacity (default: the force limit), slipping
    beyond; its work is kept apart from friction (``brake_work``, ``brake_loss``).

    Beyond the Crosshead's simulator: brakes (:meth:`set_brakes`), which hold the sliders as a
    vertical axis does with its drives disabled, and :meth:`step_law`, which evaluates a
    control law at every RK stage (no zero-order hold), a test mode for closed-form error
    dynamics.

    Time is ``start time + step_index * period`` (not a running sum), so stamps do not drift.
    """

    def __init__(self, plant: DeltaPlant, *, period: float = 0.002, substeps: int | None = None,
                 initial_pose=None, initial_velocity=None):
        if not np.isfinite(period) or period <= 0:
            raise ValueError(f"period must be positive [s], got {period}")
        self.plant = plant
        self.period = float(period)
        model = plant.model
        locked = any(f.kind == "locked" for f in plant.faults)
        if substeps is None:
            self.substeps = stable_substeps(model, period)
            if locked:
                slope = model.viscous + model.coulomb / model.coulomb_smoothing
                self.substeps = max(self.substeps, brake_substeps(model.lumped_slider_mass, slope, period))
        else:
            self.substeps = int(substeps)
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self._packed = model.packed
        self._limit = model.force_limit.copy()
        table = fault_table(plant.faults, self._limit)
        s = np.zeros(S_SIZE + table.size)
        s[S_OFF:S_OFF + 3] = model.encoder_offset
        s[S_LIMIT:S_LIMIT + 3] = self._limit
        s[S_BRAKE_K:S_BRAKE_K + 3], s[S_BRAKE_C:S_BRAKE_C + 3] = brake_gains(model.lumped_slider_mass)
        s[S_RES] = model.encoder_resolution
        s[S_QUANT] = float(plant.quantize)
        s[S_DIFF] = float(plant.velocity_source == "differenced")
        s[S_ZERO_FAILED] = float(plant.failed_effort == "zero")
        s[S_HAS_LOCK] = float(locked)
        s[S_HAS_ENC] = float(any(f.kind.startswith("encoder_") for f in plant.faults))
        s[S_NFAULT] = len(plant.faults)
        s[S_FAULTS:] = table.ravel()
        self._sensor = s
        self._noise_sigma = float(plant.noise_sigma)
        self._no_noise = np.zeros(3)
        self._fault_noise = any(f.kind == "encoder_noise" for f in plant.faults)
        self._no_fault_noise = np.zeros(max(1, len(plant.faults)))
        self._y = np.zeros(Y_SIZE)
        # what a step integrates: the brake states only with a locked drive
        self._y_step = self._y if locked else self._y[:Y_ANCHOR]
        self._out = np.zeros(O_SIZE)
        self._work = np.zeros(W_SIZE)
        self._braked = False
        self._rng = np.random.default_rng(plant.seed + 7919)
        self._fault_rng = np.random.default_rng(fault_noise_seed(plant.seed))
        self.reset(model.home_pose if initial_pose is None else initial_pose,
                   np.zeros(3) if initial_velocity is None else initial_velocity)

    # -- state -----------------------------------------------------------------------------
    def reset(self, pose=None, velocity=(0.0, 0.0, 0.0), time: float = 0.0) -> None:
        """Put the platform at a pose (None: home) and velocity at sim time ``time``; work
        counters zeroed.

        Raises:
            UnreachablePoseError: a bar cannot reach or a slider would be outside its stroke.
            ValueError: pose or velocity is not 3 finite numbers, or a velocity with the
                brakes engaged.
        """
        pose = _pose(np.asarray(self.plant.model.home_pose if pose is None else pose, dtype=float).reshape(3))
        velocity = np.asarray(velocity, dtype=float).reshape(3)
        if not np.all(np.isfinite(velocity)):
            raise ValueError(f"velocity must be finite, got {velocity.tolist()}")
        if self._braked and np.any(velocity != 0.0):
            raise ValueError("the brakes are engaged: the platform can only be reset at rest")
        slider_heights(self.plant.model, pose)     # raises if unreachable
        self._y[:] = 0.0
        self._y[0:3] = pose
        self._y[3:6] = velocity
        self._out[:] = 0.0
        self._work[:] = 0.0          # every fault brake released
        self.step_index = 0
        self._start_time = float(time)
        self._rng = np.random.default_rng(self.plant.seed + 7919)
        self._fault_rng = np.random.default_rng(fault_noise_seed(self.plant.seed))
        _sense(self._packed, self._sensor, self._y, self._draw_noise(), self._draw_fault_noise(), self._start_time,
               self.period, True, self._out, self._work)
        self._out[O_LAST:O_LAST + 3] = self._out[O_READ:O_READ + 3]

    def _draw_noise(self) -> np.ndarray:
        if self._noise_sigma > 0.0:
            return self._rng.normal(0.0, self._noise_sigma, 3)
        return self._no_noise

    def _draw_fault_noise(self) -> np.ndarray:
        # one draw per fault row every sample, used or not: the stream does not depend on timing
        if self._fault_noise:
            return self._fault_rng.standard_normal(len(self.plant.faults))
        return self._no_fault_noise

    @property
    def time(self) -> float:
        """Sim time of the current state [s]."""
        return self._start_time + self.step_index * self.period

    @property
    def pose(self) -> np.ndarray:
        """True platform pose (3,) [m]."""
        return self._y[0:3].copy()

    @property
    def velocity(self) -> np.ndarray:
        """True platform velocity (3,) [m/s]."""
        return self._y[3:6].copy()

    @property
    def torque_work(self) -> float:
        """Work done by the applied drive forces since reset [J]."""
        return float(self._y[Y_WORK])

    @property
    def friction_loss(self) -> float:
        """Energy dissipated by drive friction (and by brakes engaged while moving) since reset [J]."""
        return float(self._y[Y_FRICTION])

    @property
    def brake_work(self) -> float:
        """Work taken by the brakes of locked sliders since reset [J] (``brake_loss +
        brake_energy``; the brakes of :meth:`set_brakes` count in ``friction_loss``)."""
        return float(self._y[Y_BRAKE])

    @property
    def brake_energy(self) -> float:
        """Energy held in the springs of the engaged brakes of locked sliders now [J]."""
        on = self._work[W_BRAKE_ON:W_BRAKE_ON + 3] != 0.0
        if not on.any():
            return 0.0
        deflection = slider_heights(self.plant.model, self._y[0:3]) - self._y[Y_ANCHOR:Y_ANCHOR + 3]
        stiffness = self._sensor[S_BRAKE_K:S_BRAKE_K + 3]
        return float(np.sum(np.where(on, 0.5 * stiffness * deflection ** 2, 0.0)))

    @property
    def brake_loss(self) -> float:
        """Energy the brakes of locked sliders dissipated since reset [J]."""
        return self.brake_work - self.brake_energy

    @property
    def torque_limit(self) -> np.ndarray:
        """Drive force limits (3,) [N]."""
        return self._limit.copy()

    @property
    def brakes_engaged(self) -> bool:
        return self._braked

    def kinetic_energy(self) -> float:
        """Kinetic energy of sliders and platform [J]."""
        return kinetic_energy(self.plant.model, self._y[0:3], self._y[3:6])

    def slider_heights(self) -> np.ndarray:
        """True slider heights h (3,) [m]."""
        return slider_heights(self.plant.model, self._y[0:3])

    def leg_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Column feet, slider joints and platform joints, each (3, 3) [m] (for markers)."""
        m = self.plant.model
        h = self.slider_heights()
        q = self._y[0:3]
        feet = np.column_stack([m.column_x, m.column_y, np.full(3, m.stroke[0])])
        sliders = np.column_stack([m.column_x, m.column_y, h])
        joints = np.column_stack([q[0] + m.platform_x, q[1] + m.platform_y, np.full(3, q[2])])
        return feet, sliders, joints

    # -- stepping ----------------------------------------------------------------------------
    def set_brakes(self, engaged: bool) -> None:
        """Engage or release the slider brakes. While engaged the state does not move (a
        vertical axis with its drives disabled); engaging while moving stops the platform at
        once, and the kinetic energy the brakes absorb is counted in ``friction_loss``."""
        engaged = bool(engaged)
        if engaged and not self._braked:
            self._y[Y_FRICTION] += self.kinetic_energy()
            self._y[3:6] = 0.0
        self._braked = engaged

    def saturate(self, torques) -> tuple[np.ndarray, np.ndarray]:
        """Efforts clipped at the drive limit, and the mask of drives that were clipped."""
        u = np.asarray(torques, dtype=float).reshape(3)
        clipped = np.abs(u) > self._limit
        return np.clip(u, -self._limit, self._limit), clipped

    def _left(self) -> PlantError:
        return PlantError(f"the platform left the workspace at t = {self.time + self.period:.4f} s "
                          f"(pose {np.round(self._y[0:3], 5).tolist()} m, a bar at its reach or a slider "
                          f"at a stroke end)")

    def step(self, torques) -> np.ndarray:
        """Apply drive forces (3,) [N] for one period and advance time; returns the saturation mask.

        With the brakes engaged the forces are reported as applied but the sliders do not move
        (the brakes take them up).

        Raises:
            ValueError: a force is NaN or infinite (the state is left unchanged).
            PlantError: the platform left the workspace during the step (the state is left at
                the start of the step).
        """
        u = np.asarray(torques, dtype=float).reshape(3)
        t_next = self._start_time + (self.step_index + 1) * self.period
        code = _plant_step(self._packed, self._sensor, self._y_step, u, self.time, t_next, self.period, self.substeps,
                           self._braked, self._draw_noise(), self._draw_fault_noise(), self._out, self._work)
        if code == STEP_BAD_EFFORT:
            raise ValueError(f"drive forces must be finite [N], got {u.tolist()}")
        if code == STEP_LEFT_WORKSPACE:
            raise self._left()
        self.step_index += 1
        return self._out[O_CLIPPED:O_CLIPPED + 3] != 0.0

    def step_law(self, law: ControlLaw) -> np.ndarray:
        """Integrate one period with the efforts ``law(time, h, h_dot, pose, velocity)`` [N]
        evaluated at every RK stage (saturated, failed drives zeroed) instead of held.

        ``h`` and ``h_dot`` are the true slider heights and rates (no encoder offset, noise or
        quantization). The efforts reported by :meth:`read` are the RK-weighted mean over the
        period (the effort whose hold would do the same impulse). Faults act as in
        :meth:`step` (effort faults at each stage's time, brakes engaged at the period's
        start). Returns the mask of drives clipped at any stage.

        Raises:
            ValueError: the law returned a non-finite effort (the state is left unchanged).
            PlantError: the platform left the workspace (the state is left unchanged).
        """
        out, w, p = self._out, self._work, self._packed
        if self._sensor[S_HAS_LOCK] != 0.0:
            _engage_brakes(p, self._sensor, self._y, self.time, w)
        y0 = self._y.copy()
        clipped = np.zeros(3, dtype=bool)
        mean_u = np.zeros(3)
        mean_reported = np.zeros(3)
        h_buf, jac, hd, jdqd = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty(3)

        def rate(t: float, y: np.ndarray, dy: np.ndarray) -> np.ndarray:
            bad = _legs_into(p, y[0:3], y[3:6], h_buf, jac, hd, jdqd)
            u_cmd = np.asarray(law(t, h_buf.copy(), hd.copy(), y[0:3].copy(), y[3:6].copy()),
                               dtype=float).reshape(3)
            if not _apply(self._sensor, u_cmd, t, out):
                self._y[:] = y0
                raise ValueError(f"the law returned non-finite drive forces [N]: {u_cmd.tolist()}")
            clipped[:] |= out[O_CLIPPED:O_CLIPPED + 3] != 0.0
            if self._braked:
                dy[:] = 0.0
            else:
                bad += _derivative(p, y, out[O_APPLIED:O_APPLIED + 3], dy, w)
            if bad and not self._braked:
                self._y[:] = y0
                raise self._left()
            return np.concatenate([out[O_APPLIED:O_APPLIED + 3], out[O_REPORTED:O_REPORTED + 3]])

        dt = self.period / self.substeps
        y = self._y
        ks = [np.zeros(Y_SIZE) for _ in range(4)]
        for sub in range(self.substeps):
            t0 = self.time + sub * dt
            u1 = rate(t0, y, ks[0])
            u2 = rate(t0 + 0.5 * dt, y + 0.5 * dt * ks[0], ks[1])
            u3 = rate(t0 + 0.5 * dt, y + 0.5 * dt * ks[1], ks[2])
            u4 = rate(t0 + dt, y + dt * ks[2], ks[3])
            y += dt / 6.0 * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])
            both = (u1 + 2.0 * u2 + 2.0 * u3 + u4) / (6.0 * self.substeps)
            mean_u += both[:3]
            mean_reported += both[3:]
        t_next = self._start_time + (self.step_index + 1) * self.period
        if _sense(p, self._sensor, y, self._draw_noise(), self._draw_fault_noise(), t_next, self.period, False,
                  out, w):
            self._y[:] = y0
            raise self._left()
        out[O_APPLIED:O_APPLIED + 3] = mean_u
        out[O_REPORTED:O_REPORTED + 3] = mean_reported
        out[O_CLIPPED:O_CLIPPED + 3] = clipped
        self.step_index += 1
        return clipped

    def read(self) -> DriveReadings:
        """The drives' report of the current state: readings [m], rates [m/s], applied and
        reported forces [N]."""
        out = self._out
        return DriveReadings(out[O_READ:O_READ + 3].copy(), out[O_RATES:O_RATES + 3].copy(),
                             out[O_APPLIED:O_APPLIED + 3].copy(), out[O_REPORTED:O_REPORTED + 3].copy())

    def read_into(self, positions: np.ndarray, velocities: np.ndarray, efforts: np.ndarray, *,
                  reported: bool = False) -> None:
        """Like :meth:`read`, into caller-owned (3,) arrays (no allocation; for hot loops);
        ``efforts`` the applied forces, or with ``reported`` those the drives report."""
        out = self._out
        positions[:] = out[O_READ:O_READ + 3]
        velocities[:] = out[O_RATES:O_RATES + 3]
        at = O_REPORTED if reported else O_APPLIED
        efforts[:] = out[at:at + 3]


def create_plant_simulator(plant: DeltaPlant, period: float = 0.002, substeps: int | None = None,
                           initial_pose=None, initial_velocity=None) -> DeltaPlantSimulator:
    """A simulator of ``plant`` starting at ``initial_pose`` (home if None) and ``initial_velocity`` (rest)."""
    return DeltaPlantSimulator(plant, period=period, substeps=substeps, initial_pose=initial_pose,
                               initial_velocity=initial_velocity)


# -- energy and markers -------------------------------------------------------------------
def kinetic_energy(model: DeltaRobot, pose, velocity) -> float:
    """0.5 q_dot^T M q_dot = 0.5 (sum ms_i h_dot_i^2 + mP |q_dot|^2) [J]."""
    qd = np.asarray(velocity, dtype=float).reshape(3)
    mass = DELTA_3PRS.dynamics_terms(model, pose, qd).mass
    return float(0.5 * qd @ mass @ qd)


def energy(model: DeltaRobot, pose, velocity) -> float:
    """Kinetic energy plus :func:`gravity_potential` [J]."""
    return kinetic_energy(model, pose, velocity) + gravity_potential(model, pose)


def markers(model: DeltaRobot, pose) -> list[np.ndarray]:
    """Each column (bottom to top of the stroke), each bar (slider joint to platform joint),
    and the closed platform triangle; polylines (k, 3) [m]."""
    q = _pose(pose)
    h = slider_heights(model, q)
    lo, hi = model.stroke
    columns = [np.array([[model.column_x[i], model.column_y[i], lo], [model.column_x[i], model.column_y[i], hi]])
               for i in range(NUM_DRIVES)]
    joints = np.column_stack([q[0] + model.platform_x, q[1] + model.platform_y, np.full(3, q[2])])
    bars = [np.array([[model.column_x[i], model.column_y[i], h[i]], joints[i]]) for i in range(NUM_DRIVES)]
    return columns + bars + [joints[[0, 1, 2, 0]]]


# -- the mechanism -----------------------------------------------------------------------------
class DeltaData(MechanismData):
    """Buffers of one Delta model (the packed model the kernels read)."""

    def __init__(self, model: DeltaRobot):
        super().__init__(NUM_DRIVES, 3)
        self.packed = model.packed
        self.heights = np.zeros(NUM_DRIVES)
        self.offset = model.encoder_offset
        # kinematics without a velocity writes its rates here, not into drive_rates
        self.no_velocity = np.zeros(3)
        self.spare_rates = np.zeros(NUM_DRIVES)
        self.spare_jdot_qdot = np.zeros(NUM_DRIVES)


class Delta3PrsMechanism(Mechanism):
    name = "delta_3prs"
    drives = tuple(Coordinate(f"slider_{i}", "m") for i in range(1, NUM_DRIVES + 1))
    drive_kind = "prismatic"
    task = tuple(Coordinate(n, "m") for n in _TASK_NAMES)
    geometry_fields = GEOMETRY_FIELDS
    datum = DATUM
    geometry_docs = {
        "column_x": "column axis of each slider, x [m]", "column_y": "column axis of each slider, y [m]",
        "platform_x": "bar joints in the platform frame, x [m]",
        "platform_y": "bar joints in the platform frame, y [m]",
        "bar_length": "bar lengths, slider joint to platform joint [m]",
        "encoder_offset": "encoder reading minus true slider height [m]",
    }
    holds_with_brakes = True
    task_scale = (1.0, 1.0, 1.0)
    #: the default robot's workspace box plus 5 mm [m]
    soft_limits = ((-0.065, -0.065, -0.005), (0.065, 0.065, 0.155))
    margin_thresholds = {"bar_margin": 0.2, "inverse_condition": 0.15}
    #: gains in the Delta's units where the strategies' own (tuned for the Crosshead's rotary
    #: drives and its psi) do not fit: about 60 rad/s per slider (effective mass ~0.85 kg) and
    #: 100 rad/s on the platform (effective mass ~1 kg in x, y, ~2.5 kg in z)
    gain_defaults = {
        "pid_joint": {"kp": 3000.0, "ki": 3.0e4, "kd": 100.0},
        "pid_joint_projected": {"kp": 3000.0, "ki": 3.0e4, "kd": 100.0},
        "pid_cartesian": {"kp": (1.2e4, 1.2e4, 2.5e4), "ki": (1.0e5, 1.0e5, 2.5e5), "kd": (300.0, 300.0, 600.0)},
        "smc": {"eta": (2.0, 2.0, 2.0), "boundary": (0.022, 0.022, 0.022)},
    }

    # -- files ------------------------------------------------------------------------------
    def robot_from_dict(self, data: Mapping[str, Any]) -> DeltaRobot:
        return robot_from_dict(data)

    def default_robot(self) -> DeltaRobot:
        return default_robot()

    def load_plant(self, path: str | Path | None = None, **overrides: Any) -> DeltaPlant:
        return load_plant(path, **overrides)

    def plant_from_dict(self, data: Mapping[str, Any], *, base_dir: Path | None = None) -> DeltaPlant:
        return plant_from_dict(data, base_dir=base_dir)

    def generate_plant(self, nominal: Any = None, *, seed: int = 0, **deviations: Any) -> DeltaPlant:
        return generate_plant(nominal, seed=seed, **deviations)

    def create_plant_simulator(self, plant: Any, *, period: float = 0.002, substeps: int | None = None,
                               initial_pose=None, initial_velocity=None) -> DeltaPlantSimulator:
        return create_plant_simulator(plant, period, substeps, initial_pose, initial_velocity)

    def home_pose(self, model: DeltaRobot) -> np.ndarray:
        return model.home_pose.copy()

    # -- geometry vector -------------------------------------------------------------------
    def geometry_vector(self, model: DeltaRobot) -> np.ndarray:
        return model.geometry_vector()

    def with_geometry_vector(self, model: DeltaRobot, vector: np.ndarray) -> DeltaRobot:
        return model.with_geometry_vector(vector)

    # -- kinematics and dynamics -------------------------------------------------------------
    def inverse_kinematics(self, model: DeltaRobot, pose) -> np.ndarray:
        return inverse_kinematics(model, pose)

    def forward_kinematics(self, model: DeltaRobot, readings, guess=None) -> FKResult:
        return forward_kinematics(model, readings, guess)

    def create_data(self, model: DeltaRobot) -> DeltaData:
        return DeltaData(model)

    def kinematics_into(self, model: DeltaRobot, data: MechanismData, pose, velocity=None) -> bool:
        assert isinstance(data, DeltaData)
        q = np.asarray(pose, dtype=float)
        if velocity is None:
            bad = _legs_into(data.packed, q, data.no_velocity, data.heights, data.jacobian,
                             data.spare_rates, data.spare_jdot_qdot)
        else:
            bad = _legs_into(data.packed, q, np.asarray(velocity, dtype=float), data.heights, data.jacobian,
                             data.drive_rates, data.jdot_qdot)
        np.add(data.heights, data.offset, out=data.drive_positions)
        return bad == 0

    def forward_kinematics_warm(self, model: DeltaRobot, readings, guess, pose_out: np.ndarray,
                                residual_out: np.ndarray) -> bool:
        it = _fk_solve(model.packed, np.asarray(readings, dtype=float), np.asarray(guess, dtype=float),
                       _FK_ITERATIONS, _FK_TOLERANCE, pose_out, residual_out)
        return bool(it > 0)

    def leg_residuals(self, model: DeltaRobot, readings, pose) -> np.ndarray:
        return leg_residuals(model, readings, pose)

    def cold_start_poses(self, model: DeltaRobot) -> list[np.ndarray]:
        return cold_start_poses(model)

    def margin_figures(self, model: DeltaRobot, pose) -> dict[str, MarginFigure]:
        return margin_figures(model, pose)

    def task_from_frame(self, position: np.ndarray, yaw: float) -> np.ndarray:
        return np.array([float(position[0]), float(position[1]), float(position[2])])

    def dynamics_into(self, model: DeltaRobot, data: MechanismData, pose, velocity) -> bool:
        assert isinstance(data, DeltaData)
        bad = _terms_into(data.packed, np.asarray(pose, dtype=float), np.asarray(velocity, dtype=float),
                          data.heights, data.jacobian, data.drive_rates, data.jdot_qdot,
                          data.mass, data.bias, data.gravity)
        np.add(data.heights, data.offset, out=data.drive_positions)
        return bad == 0

    def friction(self, model: DeltaRobot, drive_rates) -> np.ndarray:
        return friction(model, drive_rates)

    def effort_limit(self, model: DeltaRobot) -> np.ndarray:
        return model.force_limit.copy()

    def encoder_resolution(self, model: DeltaRobot) -> float:
        return float(model.encoder_resolution)

    def energy(self, model: DeltaRobot, pose, velocity) -> float:
        return energy(model, pose, velocity)

    def workspace_margin(self, model: DeltaRobot, pose) -> tuple[float, str]:
        return workspace_margin(model, pose)

    def markers(self, model: DeltaRobot, pose) -> list[np.ndarray]:
        return markers(model, pose)

    def frame_pose(self, pose) -> tuple[np.ndarray, float]:
        return np.asarray(pose, dtype=float).reshape(3).copy(), 0.0

    def inverse_kinematics_batch(self, model: DeltaRobot, poses) -> tuple[np.ndarray, np.ndarray]:
        qs = np.asarray(poses, dtype=float).reshape(-1, 3)
        dx = model.column_x - model.platform_x - qs[:, :1]
        dy = model.column_y - model.platform_y - qs[:, 1:2]
        w2 = model.bar_length ** 2 - dx * dx - dy * dy
        h = qs[:, 2:3] + np.sqrt(np.where(w2 > 0.0, w2, np.nan))
        ok = np.all((w2 > 0.0) & (h >= model.stroke[0]) & (h <= model.stroke[1]), axis=1)
        out = np.where(ok[:, None], h + model.encoder_offset, np.nan)
        return out, ok


DELTA_3PRS = Delta3PrsMechanism()
