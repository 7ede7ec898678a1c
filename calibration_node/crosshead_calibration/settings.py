"""Parameters of the calibration node: one table, and the checks across them (no ROS).

The node declares each entry of :data:`PARAMETERS` with its description and range and runs
:func:`validate` at start-up and on every change, so the rules live here and are testable
without ROS. Times named "sim time" are counted in the stamps of ``joint_states``, never on
a clock of the node.
"""
from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from crosshead_model.mechanism import Mechanism, mechanism_names
from crosshead_model.parameter_spec import ParameterSpec
from crosshead_ros.errors import StartupError

MODES = ("self", "external")
#: A node name relative to the calibration node's namespace, or absolute: ROS name tokens.
_NODE_NAME = re.compile(r"/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")
MAX_TARGETS = 100


class SettingsError(StartupError):
    """A parameter value is invalid: "parameter 'field': expected ..., got ..."; ``field``
    names the parameter. At start-up the node cannot start; at run time the change is
    refused with this text as the reason."""


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("robot_file", "", "robot YAML the suite runs with (it names its mechanism; '' = the default "
                  "robot of 'mechanism'): start point and datum", read_only=True),
    ParameterSpec("mechanism", "", "the robot's mechanism (crosshead, delta_3prs); '' = the robot file's, or the "
                  "Crosshead", read_only=True),
    ParameterSpec("mode", "self", "'self': encoders only (needs a redundant drive; a robot without one is "
                  "calibrated in external mode); 'external': encoders plus measured poses from ground_truth/pose",
                  read_only=True),
    ParameterSpec("external.position_sigma", 1e-5, "std of the external position measurement [m]", 1e-9, 1e-2, True),
    ParameterSpec("external.angle_sigma", 1e-4, "std of the external angle measurement [rad]", 1e-9, 1e-1, True),
    ParameterSpec("external.add_noise", False, "add that noise to ground_truth/pose (simulated tracker)",
                  read_only=True),
    ParameterSpec("external.noise_seed", 0, "seed of that noise; a sample's noise depends on seed and stamp only",
                  0, 2**31 - 1, True),
    ParameterSpec("sample.min_step", 5e-4, "least drive motion between kept samples [rad, or m for linear "
                  "drives]; repeated readings carry no information", 0.0, 0.1),
    ParameterSpec("estimate_period", 2.0, "sim time between solves, counted in joint_states stamps [s]",
                  0.01, 3600.0, True),
    ParameterSpec("final_time", 0.0, "sim time of the final solve with every sample, after which input is ignored "
                  "[s]; 0 = none (the final solve then comes at shutdown)", 0.0, 1e7, True),
    ParameterSpec("apply_delay", 1.0, "an adopted estimate is applied at the stamp that closed its batch plus this "
                  "sim time (geometry_apply_time of the targets) [s]", 0.0, 3600.0),
    ParameterSpec("max_stamp_jump", 10.0, "largest step between successive stamps of an input stream; a larger one "
                  "is refused as malformed [s sim time]", 1e-3, 1e7, True),
    ParameterSpec("min_samples", 1000, "fit samples needed before convergence can be declared", 50, 10_000_000),
    ParameterSpec("max_samples", 20000, "raw samples kept for re-linearisation; older ones are folded into "
                  "accumulated information", 100, 10_000_000, True),
    ParameterSpec("holdout_every", 5, "every n-th kept sample is held out for validation", 2, 1000, True),
    ParameterSpec("prior_sigma", 3e-4, "manufacturing tolerance of every parameter [m] (angular offsets as arc "
                  "lengths)", 1e-7, 1e-1, True),
    ParameterSpec("eccentricity_terms", False, "estimate an eccentricity error per encoder, s sin(arm) + c cos(arm), "
                  "with the geometry (the Crosshead only): 36 parameters, the 28 then eccentricity_sin[1..4], "
                  "eccentricity_cos[1..4] [rad]; only the 28 are applied", read_only=True),
    ParameterSpec("eccentricity_sigma", 1e-3, "prior std of an eccentricity term [rad] (with eccentricity_terms)",
                  1e-6, 1e-1, True),
    ParameterSpec("truncation_ratio", 1.0, "a direction is identified when its std is below this times prior_sigma",
                  1e-3, 1e3, True),
    ParameterSpec("huber_threshold", 2.5, "Huber corner [robust scales]", 0.5, 100.0, True),
    ParameterSpec("reject_threshold", 8.0, "samples beyond this many robust scales are outliers [robust scales]; "
                  "must be above huber_threshold", 1.0, 1000.0, True),
    ParameterSpec("convergence.change_threshold", 0.5, "RMS parameter change between solves below which the "
                  "estimate is stable [std]", 1e-4, 100.0),
    ParameterSpec("convergence.holdout_tolerance", 0.05, "relative change of the held-out error below which it is "
                  "stable", 1e-6, 10.0),
    ParameterSpec("convergence.required", 2, "consecutive stable solves needed", 1, 1000),
    ParameterSpec("apply", True, "apply a converged, better estimate to the target nodes"),
    ParameterSpec("target_nodes", ["controller_node", "planner_node"], "nodes whose geometry.* parameters are set "
                  "(one atomic call each; names relative to this node's namespace)"),
    ParameterSpec("apply_min_improvement", 0.05, "an estimate is applied when its held-out error is this fraction "
                  "below the current model's, or, no worse there, its stds (RMS) this fraction smaller", 0.0, 1.0),
    ParameterSpec("output_file", "", "calibrated robot YAML written when a converged, better estimate is adopted "
                  "('' = none)"),
    ParameterSpec("diagnostics_period", 1.0, "period of the /diagnostics status [s wall]", 0.05, 60.0, True),
    ParameterSpec("solver_process", False, "run the solves in a child process instead of a worker thread (for a "
                  "process that runs other nodes too: the solves then do not hold up their callbacks)",
                  read_only=True),
)

SPECS: dict[str, ParameterSpec] = {spec.name: spec for spec in PARAMETERS}


def defaults() -> dict[str, Any]:
    """Parameter name -> default value (lists copied)."""
    return {s.name: (list(s.default) if isinstance(s.default, list) else s.default) for s in PARAMETERS}


def expected(spec: ParameterSpec) -> str:
    """What a value must be, for messages: "a double in 0.01 .. 3600.0"."""
    if isinstance(spec.default, list):
        return "a list of strings"
    return spec.expected()


def check_target_nodes(names: Any) -> str | None:
    """Why ``names`` cannot be the target_nodes (None: it can)."""
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        return f"expected a list of node names, got {names!r}"
    if len(names) > MAX_TARGETS:
        return f"expected at most {MAX_TARGETS} node names, got {len(names)}"
    for name in names:
        if len(name) > 255 or not _NODE_NAME.fullmatch(name):
            return f"expected node names of letters, digits and '_' (optionally with a namespace), got {name[:80]!r}"
    if len(set(names)) != len(names):
        return f"expected each node once, got {list(names)}"
    return None


def check_output_file(path: Any) -> str | None:
    """Why ``path`` cannot be the output_file (None: it can; '' = none)."""
    if not isinstance(path, str):
        return f"expected a file path, got {path!r}"
    if not path:
        return None
    if "\0" in path or len(path) > 4096:
        return f"expected a file path, got {path[:80]!r}"
    target = Path(path).expanduser()
    if target.is_dir():
        return f"expected a file, got the folder {target}"
    if not target.parent.is_dir():
        return f"expected a file in an existing folder, folder {target.parent} does not exist"
    return None


def validate(values: Mapping[str, Any]) -> None:
    """Check a complete set of parameter values.

    Types and ranges are checked here too (not only by the ROS descriptors), so that
    plain-Python users get the same rules.

    Raises:
        SettingsError: the first invalid value, naming the parameter, what was expected and
            what came.
    """
    for spec in PARAMETERS:
        if spec.name not in values:
            raise SettingsError(spec.name, "missing")
        if isinstance(spec.default, list):
            continue                    # target_nodes, a list of names: checked below
        reason = spec.check(values[spec.name])
        if reason:
            raise SettingsError(spec.name, reason.removeprefix(f"parameter '{spec.name}': "))
    if values["mode"] not in MODES:
        raise SettingsError("mode", f"expected one of {', '.join(MODES)}, got {values['mode']!r}")
    if values["mechanism"] not in ("", *mechanism_names()):
        raise SettingsError("mechanism", f"expected '' or one of {', '.join(mechanism_names())}, "
                            f"got {values['mechanism']!r}")
    if values["reject_threshold"] <= values["huber_threshold"]:
        raise SettingsError("reject_threshold", f"expected more than huber_threshold ({values['huber_threshold']}), "
                            f"got {values['reject_threshold']}")
    for name, check in (("target_nodes", check_target_nodes), ("output_file", check_output_file)):
        reason = check(values[name])
        if reason:
            raise SettingsError(name, reason)



def effective_mode(requested: str, mechanism: Mechanism) -> tuple[str, str]:
    """The mode the node calibrates in, and why it is not the requested one ('' when it is).

    Self-calibration needs a redundant drive: without one, forward kinematics fits the
    readings of every posture exactly whatever the geometry, so the encoders alone carry no
    information about it; such a robot is calibrated in external mode. Self-calibration is
    implemented for the Crosshead only.

    Raises:
        SettingsError: self mode on a redundant robot other than the Crosshead.
    """
    if requested != "self":
        return requested, ""
    if mechanism.redundancy == 0:
        return "external", (f"{mechanism.name} has no redundant drive: encoders alone cannot see its geometry; "
                            "calibrating in external mode from ground_truth/pose")
    if mechanism.name != "crosshead":
        raise SettingsError("mode", f"expected 'external' for mechanism {mechanism.name} (self-calibration is "
                            "implemented for the crosshead only), got 'self'")
    return requested, ""


def eccentricity_terms(values: Mapping[str, Any], mechanism: Mechanism) -> bool:
    """Whether the encoder eccentricity terms are estimated.

    Raises:
        SettingsError: the terms asked for another mechanism than the Crosshead.
    """
    if values["eccentricity_terms"] and mechanism.name != "crosshead":
        raise SettingsError("eccentricity_terms", f"expected false for mechanism {mechanism.name} (eccentricity "
                            "terms are implemented for the crosshead only), got true")
    return bool(values["eccentricity_terms"])


def pose_sigma(values: Mapping[str, Any], mechanism: Mechanism) -> np.ndarray:
    """The std of each measured task coordinate, (m,): ``external.position_sigma`` for one
    in m, ``external.angle_sigma`` for one in rad."""
    by_unit = {"m": values["external.position_sigma"], "rad": values["external.angle_sigma"]}
    return np.array([float(by_unit[c.unit]) for c in mechanism.task])
