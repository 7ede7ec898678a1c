"""The plant: the true robot the simulator integrates, with its imperfections.

A plant is the nominal robot plus seeded deviations (DESIGN §4): geometric errors on every
length and position, encoder offsets, optionally different friction, encoder quantization and
noise, and optionally an error the model does not contain (encoder eccentricity: a reading
error that varies once per revolution of the arm). The deviations respect the calibration
datum (``geometry.DATUM``): those quantities are exact, as if measured.

The controller never sees a plant; it only knows the nominal or a calibrated robot file.
"""
from __future__ import annotations

import dataclasses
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


@dataclass(frozen=True)
class DriveFault:
    """Drive ``drive`` (0-based) delivers no torque from sim time ``time`` [s] on."""

    drive: int
    time: float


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
        faults: drives that fail during the run.
        seed: the seed the deviations (and the noise stream) come from.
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

    def __post_init__(self) -> None:
        if not np.isfinite(self.noise_sigma) or self.noise_sigma < 0:
            raise GeometryError(f"encoders.noise_sigma must be >= 0 [rad], got {self.noise_sigma}")
        if not (np.isfinite(self.torque_resolution) and self.torque_resolution >= 0):
            raise GeometryError(f"torque_resolution must be >= 0 [N m], got {self.torque_resolution}")
        if self.velocity_source not in VELOCITY_SOURCES:
            raise GeometryError(f"velocity_source must be one of {', '.join(VELOCITY_SOURCES)}, "
                                f"got {self.velocity_source!r}")
        for name in ("eccentricity", "eccentricity_phase"):
            arr = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (NUM_DRIVES,)).copy()
            if not np.all(np.isfinite(arr)):
                raise GeometryError(f"encoders.{name} must be finite, got {arr.tolist()}")
            object.__setattr__(self, name, arr)
        for f in self.faults:
            if not (0 <= f.drive < NUM_DRIVES) or not np.isfinite(f.time):
                raise GeometryError(f"fault must name drive 1..4 and a finite time, got {f}")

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
                   faults: tuple[DriveFault, ...] = (), torque_resolution: float = 0.0) -> PlantSpec:
    """Draw a plant from the nominal robot (default robot if None), reproducibly by ``seed``.

    Args:
        geometry_sigma: std of every length and position deviation [m] (DESIGN §4: 0.3 mm).
        offset_sigma: std of the encoder offsets [rad] (1 mrad).
        friction_sigma: relative std of the true friction coefficients (0: as nominal).
        eccentricity: amplitude of the unmodelled encoder error [rad], phases drawn at random.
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
                     torque_resolution=float(torque_resolution))


def perfect_plant(nominal: RobotModel | None = None) -> PlantSpec:
    """A plant exactly equal to the nominal robot, with unquantized, noise-free encoders."""
    nominal = load_robot() if nominal is None else nominal
    return PlantSpec(model=nominal, nominal=nominal, quantize=False)


_PLANT_KEYS = ("mechanism", "nominal", "seed", "deviations", "encoders", "velocity_source", "faults", "torque_resolution")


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
    faults = []
    for n, f in enumerate(data.get("faults") or []):
        if not isinstance(f, Mapping) or set(f) != {"drive", "time"}:
            raise GeometryError(f"plant.faults[{n}] must be {{drive: 1..4, time: s}}, got {f!r}")
        drive = int(f["drive"])
        if not 1 <= drive <= NUM_DRIVES:
            raise GeometryError(f"plant.faults[{n}].drive must be 1..4, got {drive}")
        faults.append(DriveFault(drive - 1, float(f["time"])))
    try:
        return generate_plant(
            nominal, seed=int(data.get("seed", 0)),
            geometry_sigma=float(dev.get("geometry_sigma", 3e-4)),
            offset_sigma=float(dev.get("encoder_offset_sigma", 1e-3)),
            friction_sigma=float(dev.get("friction_sigma", 0.0)),
            noise_sigma=float(enc.get("noise_sigma", 0.0)), quantize=bool(enc.get("quantize", True)),
            eccentricity=float(enc.get("eccentricity", 0.0)),
            velocity_source=str(data.get("velocity_source", "true")), faults=tuple(faults),
            torque_resolution=float(data.get("torque_resolution", 0.0)))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, GeometryError):
            raise
        raise GeometryError(f"plant: {exc}") from None


def load_plant(path: str | Path | None = None, **overrides: Any) -> PlantSpec:
    """Load a plant YAML file (``None``: the default plant); ``overrides`` replace its keys."""
    if path is None:
        from importlib import resources
        text = resources.files("crosshead_model").joinpath("config/default_plant.yaml").read_text()
        data, base = yaml.safe_load(text), None
    else:
        path = Path(path)
        data, base = read_yaml_mapping(path, "plant file"), path.parent
    data = {**data, **overrides}
    return plant_from_dict(data, base_dir=base)
