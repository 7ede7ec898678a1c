"""The plant: the true robot the simulator integrates, with its imperfections.

A plant is the nominal robot plus seeded deviations (DESIGN §4): geometric errors on every
length and position, encoder offsets, optionally different friction, encoder quantization and
noise, and optionally an error the robot model does not contain (encoder eccentricity: a
reading error that varies once per revolution of the arm; the calibration estimates it only
with its optional eccentricity terms). The deviations respect the calibration
datum (``geometry.DATUM``): those quantities are exact, as if measured.

A plant may also have faults (DESIGN §10), :class:`DriveFault`: a drive that loses its torque,
delivers a wrong gain or is held by a brake, an encoder that freezes, jumps, gets noisy or drops
out, each from a time on for a duration. Every mechanism's plant reads them with
:func:`faults_from_entries`; the simulators apply them.

The controller never sees a plant; it only knows the nominal or a calibrated robot file.
"""
from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import GeometryError
from .geometry import (
    GEOMETRY_FIELDS,
    NUM_DRIVES,
    Geometry,
    RobotModel,
    _check_keys,
    datum_indices,
    load_robot,
    read_yaml_mapping,
)

VELOCITY_SOURCES = ("true", "differenced")


#: What a plant file's ``faults:`` entries may be (DESIGN §10).
FAULT_KINDS = ("torque_loss", "torque_gain", "locked", "encoder_freeze", "encoder_jump", "encoder_noise",
               "encoder_dropout")
FAULT_KEYS = ("kind", "drive", "time", "duration", "value")
#: What a drive whose motor delivers nothing (torque_loss, locked) reports as its effort.
FAILED_EFFORTS = ("command", "zero")
#: The plant file of the default Crosshead plant (a resource of this package).
PLANT_FILE = "config/default_plant.yaml"
#: Sample and step times within this of a fault's start or end count as equal to it [s]
#: (sim times are multiples of the period, which decimal fault times do not always hit).
FAULT_TIME_TOLERANCE = 1e-9
#: ``--fault`` on the command line: a plant-file entry in one word.
FAULT_SPEC_SYNTAX = "KIND:DRIVE@TIME[+DURATION][=VALUE]"
_FAULT_SPEC = re.compile(r"^(?P<kind>[a-z_]+):(?P<drive>[0-9]+)@(?P<time>[^+=]+)(?:\+(?P<duration>[^=]+))?"
                         r"(?:=(?P<value>.+))?$")
# the value per kind: required, optional (locked: the drive's effort limit) or not taken
_VALUE_REQUIRED = {"torque_gain": "the gain on the command", "encoder_jump": "the offset [rad or m]",
                   "encoder_noise": "the noise std [rad or m]"}
_VALUE_OPTIONAL = {"locked": "the brake's holding torque or force [N m or N]"}
_VALUE_POSITIVE = ("locked", "encoder_noise")


def _field(name: str, key: str) -> str:
    return f"{name}.{key}" if name else key


def fault_problem(kind: str, time: float, duration: float, value: float | None, name: str = "") -> str | None:
    """Why these fields make no fault (None: they do); the message names ``name.field``."""
    if kind not in FAULT_KINDS:
        return f"{_field(name, 'kind')} must be one of {', '.join(FAULT_KINDS)}, got {kind!r}"
    if not (math.isfinite(time) and time >= 0.0):
        return f"{_field(name, 'time')} must be a finite number >= 0 [s], got {time!r}"
    if not duration > 0.0:           # NaN too; inf: to the end
        return f"{_field(name, 'duration')} must be > 0 [s] (or absent: to the end), got {duration!r}"
    if value is None:
        if kind in _VALUE_REQUIRED:
            return f"{_field(name, 'value')} is required for {kind} ({_VALUE_REQUIRED[kind]})"
        return None
    if kind not in _VALUE_REQUIRED and kind not in _VALUE_OPTIONAL:
        return f"{_field(name, 'value')} is not taken by {kind}, got {value!r}"
    if not math.isfinite(value) or (kind in _VALUE_POSITIVE and value <= 0.0):
        what = "a positive number" if kind in _VALUE_POSITIVE else "a finite number"
        return f"{_field(name, 'value')} of {kind} must be {what}, got {value!r}"
    return None


@dataclass(frozen=True)
class DriveFault:
    """A fault of drive ``drive`` (0-based) over sim time [time, time + duration) [s]: the
    steps that start and the samples taken within it.

    Kinds (``value`` a gain, or in the drive's units: rad or m for an encoder, N m or N for
    an effort):

    - ``torque_loss``: the drive free-wheels, it delivers nothing (what it reports is the
      plant's ``failed_effort``);
    - ``torque_gain``: it delivers ``value`` times its (saturated) command and reports the
      command;
    - ``locked``: its motor delivers nothing (reported as for torque_loss) and a brake holds it
      with up to ``value`` (None: the drive's effort limit), stiff and damped about the
      position it had when the fault began; beyond that the brake slips;
    - ``encoder_freeze``: its reading repeats the last one before the fault, its rate is 0;
    - ``encoder_jump``: ``value`` is added to its reading;
    - ``encoder_noise``: Gaussian noise of std ``value`` is added to its reading (a stream
      seeded by the plant's seed);
    - ``encoder_dropout``: NaN position and velocity ("no reading", DESIGN §10).

    Encoder faults act on what the drive reports: after the plant's own offset, noise and
    quantization; a drive that reports a true rate keeps it under jump and noise.
    """

    drive: int
    time: float
    kind: str = "torque_loss"
    duration: float = math.inf
    value: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.drive, bool) or not isinstance(self.drive, (int, np.integer)) or self.drive < 0:
            raise GeometryError(f"fault.drive must be a drive index >= 0 (0-based), got {self.drive!r}")
        problem = fault_problem(self.kind, float(self.time), float(self.duration),
                                None if self.value is None else float(self.value), "fault")
        if problem:
            raise GeometryError(problem)

    @property
    def end(self) -> float:
        """The first time the fault no longer acts [s] (inf: it lasts to the end)."""
        return self.time + self.duration

    def active(self, t: float) -> bool:
        """Does the fault act at sim time t [s] (within ``FAULT_TIME_TOLERANCE``)?"""
        return self.time - FAULT_TIME_TOLERANCE <= t < self.end - FAULT_TIME_TOLERANCE

    def to_entry(self) -> dict[str, Any]:
        """The plant-file entry (drive 1-based; duration and value only when given)."""
        entry: dict[str, Any] = {"kind": self.kind, "drive": self.drive + 1, "time": float(self.time)}
        if math.isfinite(self.duration):
            entry["duration"] = float(self.duration)
        if self.value is not None:
            entry["value"] = float(self.value)
        return entry


def _number(raw: Any, name: str, what: str) -> float:
    if isinstance(raw, bool):
        raise GeometryError(f"{name} must be {what}, got {raw!r}")
    try:
        return float(raw)
    except (TypeError, ValueError):
        raise GeometryError(f"{name} must be {what}, got {raw!r}") from None


def fault_from_entry(entry: Any, num_drives: int, name: str = "fault") -> DriveFault:
    """One plant-file fault entry ``{kind, drive, time, duration, value}`` (drive 1-based; no
    kind: torque_loss; no or empty duration: to the end) as a DriveFault.

    Raises:
        GeometryError: naming ``name`` and the field, e.g. "plant.faults[2].kind must be one of ...".
    """
    if not isinstance(entry, Mapping) or "drive" not in entry or "time" not in entry:
        raise GeometryError(f"{name} must be {{kind, drive: 1..{num_drives}, time: s, duration: s, value}} "
                            f"with at least drive and time, got {entry!r}")
    _check_keys(entry, FAULT_KEYS, name)
    kind = entry.get("kind") or "torque_loss"
    if not isinstance(kind, str) or kind not in FAULT_KINDS:
        raise GeometryError(f"{_field(name, 'kind')} must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
    raw_drive = entry["drive"]
    drive = None if isinstance(raw_drive, bool) else raw_drive
    try:
        drive = float(drive) if drive is not None else None
    except (TypeError, ValueError):
        drive = None
    if drive is None or not drive.is_integer() or not 1 <= drive <= num_drives:
        raise GeometryError(f"{_field(name, 'drive')} must be 1..{num_drives}, got {raw_drive!r}")
    time = _number(entry["time"], _field(name, "time"), "a finite number >= 0 [s]")
    raw_duration = entry.get("duration")
    duration = (math.inf if raw_duration in (None, "") else
                _number(raw_duration, _field(name, "duration"), "> 0 [s] (or absent: to the end)"))
    raw_value = entry.get("value")
    value = None if raw_value in (None, "") else _number(raw_value, _field(name, "value"), "a number")
    problem = fault_problem(kind, time, duration, value, name)
    if problem:
        raise GeometryError(problem)
    return DriveFault(int(drive) - 1, time, kind, duration, value)


def faults_from_entries(entries: Any, num_drives: int, name: str = "plant.faults") -> tuple[DriveFault, ...]:
    """A plant file's ``faults:`` list (None or empty: no faults), each entry checked by
    :func:`fault_from_entry` under the name ``name[i]``."""
    if entries in (None, ""):
        return ()
    if isinstance(entries, (str, bytes, Mapping)) or not hasattr(entries, "__iter__"):
        raise GeometryError(f"{name} must be a list of {{kind, drive, time, duration, value}}, got {entries!r}")
    return tuple(fault_from_entry(e, num_drives, f"{name}[{n}]") for n, e in enumerate(entries))


def fault_entry_from_spec(text: str) -> dict[str, Any]:
    """The plant-file entry of a command-line fault ``KIND:DRIVE@TIME[+DURATION][=VALUE]``,
    e.g. ``torque_loss:2@1.0``, ``encoder_noise:1@0.5+0.2=1e-4`` (drive 1-based, times [s]).

    Only the syntax is checked here (:func:`fault_from_entry` checks the values).

    Raises:
        ValueError: the text does not have that form (the message gives it).
    """
    match = _FAULT_SPEC.match(str(text).strip())
    bad = ValueError(f"{text!r} is not {FAULT_SPEC_SYNTAX} (e.g. torque_loss:2@1.0, "
                     f"encoder_jump:3@2.0=0.01, encoder_dropout:1@0.5+0.1; kinds: {', '.join(FAULT_KINDS)})")
    if match is None:
        raise bad
    entry: dict[str, Any] = {"kind": match["kind"], "drive": int(match["drive"])}
    try:
        entry["time"] = float(match["time"])
        if match["duration"] is not None:
            entry["duration"] = float(match["duration"])
        if match["value"] is not None:
            entry["value"] = float(match["value"])
    except ValueError:
        raise bad from None
    return entry


def fault_entries(specs, num_drives: int) -> list[dict[str, Any]]:
    """The checked plant-file entries of command-line faults (``KIND:DRIVE@TIME[+DURATION][=VALUE]``)
    for a robot of ``num_drives`` drives.

    Raises:
        ValueError: naming the option and why (its syntax, or the value at fault).
    """
    entries = []
    for text in specs:
        try:
            entries.append(fault_from_entry(fault_entry_from_spec(text), num_drives, name="").to_entry())
        except ValueError as exc:
            raise ValueError(f"--fault {text}: {exc}") from None
    return entries


@dataclass(frozen=True)
class PlantSpec:
    """The true robot and its sensors.

    Attributes:
        model: the true robot (geometry with deviations and true encoder offsets, friction).
        nominal: the robot the plant was drawn from (what a controller would be given).
        noise_sigma: encoder noise standard deviation [rad] (0: none).
        quantize: round readings to whole encoder counts.
        eccentricity: amplitude of the unmodelled once-per-revolution reading error (4,) [rad].
        eccentricity_phase: its phase (4,) [rad].
        velocity_source: "true" (drive reports its true rate) or "differenced" (rate from
            successive quantized readings, as a drive without a tachometer).
        faults: what fails during the run (:class:`DriveFault`, drives 0-based).
        failed_effort: what a drive whose motor delivers nothing (a torque_loss or locked
            fault) reports as its effort: "command" (its set-point, as many drives do) or "zero".
        seed: the seed the deviations (and the noise streams) come from.
        torque_resolution: the drives deliver their command rounded to this step [N m] (0:
            exactly), as a drive whose torque set-point is an integer on its bus (CiA 402:
            thousandths of the rated torque).
    """

    model: RobotModel
    nominal: RobotModel
    noise_sigma: float = 0.0
    quantize: bool = True
    eccentricity: np.ndarray = field(default_factory=lambda: np.zeros(NUM_DRIVES))
    eccentricity_phase: np.ndarray = field(default_factory=lambda: np.zeros(NUM_DRIVES))
    velocity_source: str = "true"
    faults: tuple[DriveFault, ...] = ()
    seed: int = 0
    torque_resolution: float = 0.0
    failed_effort: str = "command"

    def __post_init__(self) -> None:
        if not np.isfinite(self.noise_sigma) or self.noise_sigma < 0:
            raise GeometryError(f"encoders.noise_sigma must be >= 0 [rad], got {self.noise_sigma}")
        if not (np.isfinite(self.torque_resolution) and self.torque_resolution >= 0):
            raise GeometryError(f"torque_resolution must be >= 0 [N m], got {self.torque_resolution}")
        if self.velocity_source not in VELOCITY_SOURCES:
            raise GeometryError(f"velocity_source must be one of {', '.join(VELOCITY_SOURCES)}, "
                                f"got {self.velocity_source!r}")
        if self.failed_effort not in FAILED_EFFORTS:
            raise GeometryError(f"failed_effort must be one of {', '.join(FAILED_EFFORTS)}, "
                                f"got {self.failed_effort!r}")
        for name in ("eccentricity", "eccentricity_phase"):
            arr = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (NUM_DRIVES,)).copy()
            if not np.all(np.isfinite(arr)):
                raise GeometryError(f"encoders.{name} must be finite, got {arr.tolist()}")
            object.__setattr__(self, name, arr)
        for f in self.faults:
            if not isinstance(f, DriveFault) or not 0 <= f.drive < NUM_DRIVES:
                raise GeometryError(f"fault must be a DriveFault of drive 1..4 (0..3 0-based), got {f}")

    @property
    def has_unmodelled_error(self) -> bool:
        return bool(np.any(self.eccentricity != 0.0))

    def encoder_readings(self, arm_angles: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """What the encoders report for true arm angles (4,) [rad].

        reading = arm + offset + eccentricity error + noise, then rounded to whole counts.
        """
        reading = arm_angles + self.model.geometry.encoder_offset
        if self.has_unmodelled_error:
            reading = reading + self.eccentricity * np.sin(arm_angles + self.eccentricity_phase)
        if self.noise_sigma > 0.0 and rng is not None:
            reading = reading + rng.normal(0.0, self.noise_sigma, NUM_DRIVES)
        if self.quantize:
            res = self.model.encoder_resolution
            reading = np.round(reading / res) * res
        return reading


def draw_geometry(nominal: Geometry, rng: np.random.Generator, *, geometry_sigma: float,
                  offset_sigma: float) -> Geometry:
    """Nominal geometry plus Gaussian deviations, the datum quantities kept exact."""
    vec = nominal.to_vector()
    n_geo = (len(GEOMETRY_FIELDS) - 1) * NUM_DRIVES
    dev = np.concatenate([rng.normal(0.0, geometry_sigma, n_geo), rng.normal(0.0, offset_sigma, NUM_DRIVES)])
    dev[datum_indices()] = 0.0
    return Geometry.from_vector(vec + dev, elbow=nominal.elbow)


def generate_plant(nominal: RobotModel | None = None, *, seed: int = 0, geometry_sigma: float = 3e-4,
                   offset_sigma: float = 1e-3, friction_sigma: float = 0.0, noise_sigma: float = 0.0,
                   quantize: bool = True, eccentricity: float = 0.0, velocity_source: str = "true",
                   faults: tuple[DriveFault, ...] = (), torque_resolution: float = 0.0,
                   failed_effort: str = "command") -> PlantSpec:
    """Draw a plant from the nominal robot (default robot if None), reproducibly by ``seed``.

    Args:
        geometry_sigma: std of every length and position deviation [m] (DESIGN §4: 0.3 mm).
        offset_sigma: std of the encoder offsets [rad] (1 mrad).
        friction_sigma: relative std of the true friction coefficients (0: as nominal).
        eccentricity: amplitude of the unmodelled encoder error [rad], phases drawn at random.
        faults, failed_effort: see :class:`PlantSpec` (they draw nothing).
    """
    nominal = load_robot() if nominal is None else nominal
    for name, value in (("geometry_sigma", geometry_sigma), ("offset_sigma", offset_sigma),
                        ("friction_sigma", friction_sigma), ("eccentricity", eccentricity)):
        if not np.isfinite(value) or value < 0:
            raise GeometryError(f"{name} must be >= 0, got {value}")
    rng = np.random.default_rng(seed)
    geometry = draw_geometry(nominal.geometry, rng, geometry_sigma=geometry_sigma, offset_sigma=offset_sigma)
    drives = nominal.drives
    scale = np.clip(1.0 + friction_sigma * rng.normal(size=(2, NUM_DRIVES)), 0.0, None)
    if friction_sigma > 0:
        drives = dataclasses.replace(drives, viscous=drives.viscous * scale[0], coulomb=drives.coulomb * scale[1])
    phase = rng.uniform(-np.pi, np.pi, NUM_DRIVES)
    return PlantSpec(model=dataclasses.replace(nominal, geometry=geometry, drives=drives), nominal=nominal,
                     noise_sigma=noise_sigma, quantize=quantize, eccentricity=np.full(NUM_DRIVES, eccentricity),
                     eccentricity_phase=phase, velocity_source=velocity_source, faults=tuple(faults), seed=seed,
                     torque_resolution=float(torque_resolution), failed_effort=failed_effort)


def perfect_plant(nominal: RobotModel | None = None) -> PlantSpec:
    """A plant exactly equal to the nominal robot, with unquantized, noise-free encoders."""
    nominal = load_robot() if nominal is None else nominal
    return PlantSpec(model=nominal, nominal=nominal, quantize=False)


_PLANT_KEYS = ("mechanism", "nominal", "seed", "deviations", "encoders", "velocity_source", "faults",
               "torque_resolution", "failed_effort")


def plant_from_dict(data: Mapping[str, Any], *, base_dir: Path | None = None) -> PlantSpec:
    """Build a plant from its YAML description (see ``config/default_plant.yaml``)."""
    _check_keys(data, _PLANT_KEYS, "plant")
    if data.get("mechanism", "crosshead") != "crosshead":
        raise GeometryError(f"plant.mechanism must be 'crosshead' here, got {data['mechanism']!r}")
    nominal_ref = data.get("nominal", "default")
    if nominal_ref in (None, "default"):
        nominal = load_robot()
    else:
        path = Path(nominal_ref)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        nominal = load_robot(path)
    dev = dict(data.get("deviations") or {})
    _check_keys(dev, ("geometry_sigma", "encoder_offset_sigma", "friction_sigma"), "plant.deviations")
    enc = dict(data.get("encoders") or {})
    _check_keys(enc, ("noise_sigma", "quantize", "eccentricity"), "plant.encoders")
    faults = faults_from_entries(data.get("faults"), NUM_DRIVES)
    try:
        return generate_plant(
            nominal, seed=int(data.get("seed", 0)),
            geometry_sigma=float(dev.get("geometry_sigma", 3e-4)),
            offset_sigma=float(dev.get("encoder_offset_sigma", 1e-3)),
            friction_sigma=float(dev.get("friction_sigma", 0.0)),
            noise_sigma=float(enc.get("noise_sigma", 0.0)), quantize=bool(enc.get("quantize", True)),
            eccentricity=float(enc.get("eccentricity", 0.0)),
            velocity_source=str(data.get("velocity_source", "true")), faults=faults,
            torque_resolution=float(data.get("torque_resolution", 0.0)),
            failed_effort=str(data.get("failed_effort", "command")))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, GeometryError):
            raise
        raise GeometryError(f"plant: {exc}") from None


def load_plant(path: str | Path | None = None, **overrides: Any) -> PlantSpec:
    """Load a plant YAML file (``None``: the default plant); ``overrides`` replace its keys."""
    if path is None:
        from importlib import resources
        text = resources.files("crosshead_model").joinpath(PLANT_FILE).read_text()
        data, base = yaml.safe_load(text), None
    else:
        path = Path(path)
        data, base = read_yaml_mapping(path, "plant file"), path.parent
    data = {**data, **overrides}
    return plant_from_dict(data, base_dir=base)
