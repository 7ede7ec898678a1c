"""Path files: a scenario in YAML (a list of segments), validated with line and field.

Format (every key but ``segments`` optional)::

    name: my_path                    # default: the file name without suffix
    description: text
    mechanism: crosshead             # default: the robot's (the Crosshead without a robot)
    start: [0.0, 0.0, 0.0]           # start pose x [m], y [m], psi [rad]; default home
    approach:                        # segments before the laps, run once
      - line: {to: [-0.05, -0.05]}
    segments:                        # one lap
      - line: {to: [0.05, -0.05], psi: {sine: {amplitude: 0.3, wavelength: lap}}}
      - arc: {centre: [0.05, 0.0], angle: 3.141592653589793, psi: {sine: {amplitude: 0.3, wavelength: lap}}}
      - arc: {via: [0.0, 0.1], to: [-0.05, 0.05], psi: 0.2}
    laps: 2
    hold: 0.5                        # rest at the end [s]
    limits: {v_max: 0.4, a_max: 4.0, j_max: 100.0, omega_max: 3.0, alpha_max: 30.0}
    torque_fraction: 0.8

A segment is a mapping with one key, ``line`` or ``arc``:
- ``line``: ``to`` [x, y] [m].
- ``arc``: ``centre`` [x, y] [m] and ``angle`` [rad] (positive counter-clockwise), or
  ``via`` [x, y] and ``to`` [x, y] (the circle through the current point, via and to).
- both: optional ``from`` [x, y] (checked against where the path is: a gap is an error),
  optional ``psi``: a number (the end psi, reached along a smoothstep), or
  ``{sine: {amplitude, wavelength, phase, mean}}`` with the wavelength in metres or
  ``lap`` (the lap length) and psi = mean + amplitude sin(2 pi s / wavelength + phase),
  s counted from the lap start, or ``{ramp: {to: value}}`` (a linear rise to the value
  along the segment); absent: psi stays.

The key ``psi`` is the mechanism's third task coordinate by its name: ``psi`` [rad] on the
Crosshead, ``z`` [m] on the Delta 3-PRS (``z: {ramp: {to: 0.13}}`` on an arc makes a
helix). ``start`` is in the mechanism's task coordinates and defaults to its home pose.

Every error is a :class:`PathFileError` whose message starts ``file:line: field:``.
"""
from __future__ import annotations

import math
from pathlib import Path as FilePath
from typing import Any, NoReturn

import numpy as np
import yaml

from crosshead_model.errors import GeometryError
from crosshead_model.mechanism import DEFAULT_MECHANISM, Mechanism, get_mechanism, mechanism_of

from .errors import LimitsError, PathError, PathFileError
from .scenarios import Scenario
from .segments import PathBuilder, RampTo, Sine
from .time_law import Limits

DEFAULT_LIMITS = Limits(0.3, 3.0, 100.0, 3.0, 30.0)
_TOP_KEYS = ("name", "description", "mechanism", "start", "approach", "segments", "laps", "hold", "limits",
             "torque_fraction")


class _Reader:
    """Reads values out of a composed YAML node tree, raising errors with line and field."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, node: yaml.Node | None, field: str, message: str, segment: int | None = None) -> NoReturn:
        line = node.start_mark.line + 1 if node is not None else None
        where = f"{self.source}:{line}" if line is not None else self.source
        raise PathFileError(f"{where}: {field}: {message}", path=self.source, line=line, field=field,
                            segment=segment)

    def mapping(self, node: yaml.Node, field: str, allowed: tuple[str, ...]) -> dict[str, yaml.Node]:
        if not isinstance(node, yaml.MappingNode):
            self.fail(node, field, f"expected a mapping, got {_kind(node)}")
        out: dict[str, yaml.Node] = {}
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
            name = f"{field}.{key}" if field else str(key)
            if key not in allowed:
                self.fail(key_node, name, f"unknown key (expected one of {', '.join(allowed)})")
            if key in out:
                self.fail(key_node, name, "appears twice")
            out[key] = value_node
        return out

    def number(self, node: yaml.Node, field: str, *, positive: bool = False,
               non_negative: bool = False) -> float:
        value = self._scalar(node)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(node, field, f"expected a finite number, got {_shown(node)}")
        if positive and value <= 0:
            self.fail(node, field, f"expected a positive number, got {value}")
        if non_negative and value < 0:
            self.fail(node, field, f"expected a non-negative number, got {value}")
        return float(value)

    def integer(self, node: yaml.Node, field: str, minimum: int) -> int:
        value = self._scalar(node)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            self.fail(node, field, f"expected an integer >= {minimum}, got {_shown(node)}")
        return int(value)

    def string(self, node: yaml.Node, field: str) -> str:
        if not isinstance(node, yaml.ScalarNode):
            self.fail(node, field, f"expected a string, got {_kind(node)}")
        return str(node.value)

    def vector(self, node: yaml.Node, field: str, size: int, unit: str) -> np.ndarray:
        if not isinstance(node, yaml.SequenceNode) or len(node.value) != size:
            self.fail(node, field, f"expected a list of {size} numbers [{unit}], got {_shown(node)}")
        return np.array([self.number(v, f"{field}[{i}]") for i, v in enumerate(node.value)])

    def _scalar(self, node: yaml.Node) -> Any:
        if not isinstance(node, yaml.ScalarNode):
            return node
        return yaml.safe_load(node.value) if node.tag != "tag:yaml.org,2002:str" else node.value


def _kind(node: yaml.Node) -> str:
    return {yaml.MappingNode: "a mapping", yaml.SequenceNode: "a list"}.get(type(node), "a scalar")


def _shown(node: yaml.Node) -> str:
    if isinstance(node, yaml.ScalarNode):
        return repr(node.value)
    if isinstance(node, yaml.SequenceNode):
        return f"a list of {len(node.value)}"
    return _kind(node)


def load_path_file(path: str | FilePath, *, model: Any = None) -> Scenario:
    """Read a path file into a :class:`Scenario`.

    Args:
        path: the file.
        model: the robot it is for (its mechanism names the coordinates, its home is the
            default start); None: the mechanism the file names, with its default robot.

    Raises:
        PathFileError: unreadable file, YAML syntax, or a malformed field (line and field
            named), a file for another mechanism than the model's, or a geometric problem
            of a segment (its line, ``segment`` set).
    """
    path = FilePath(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise PathFileError(f"{path}: cannot read the path file: {exc.strerror}", path=str(path)) from None
    return parse_path_text(text, source=str(path), default_name=path.stem, model=model)


def _mechanism(reader: _Reader, top: dict[str, yaml.Node], model: Any) -> tuple[Mechanism, np.ndarray]:
    """The file's mechanism (checked against the model's) and the default start pose."""
    node = top.get("mechanism")
    named = reader.string(node, "mechanism") if node is not None else None
    if model is not None:
        mech = mechanism_of(model)
        if named is not None and named != mech.name:
            reader.fail(node, "mechanism", f"the path file is for the {named} mechanism, but the robot is a "
                                           f"{mech.name}")
        return mech, np.asarray(mech.home_pose(model), dtype=float)
    try:
        mech = get_mechanism(named or DEFAULT_MECHANISM)
    except GeometryError as exc:
        reader.fail(node, "mechanism", str(exc))
    return mech, np.asarray(mech.home_pose(mech.default_robot()), dtype=float)


def parse_path_text(text: str, *, source: str = "<path>", default_name: str = "path_file",
                    model: Any = None) -> Scenario:
    """Parse the YAML text of a path file (see the module docstring); ``model`` as for
    :func:`load_path_file`."""
    reader = _Reader(source)
    try:
        root = yaml.compose(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        raise PathFileError(f"{source}:{line}: not valid YAML: {getattr(exc, 'problem', exc)}",
                            path=source, line=line) from None
    if root is None:
        reader.fail(None, "segments", "the file is empty")
    top = reader.mapping(root, "", _TOP_KEYS)
    mech, home = _mechanism(reader, top, model)
    third = mech.task[2]
    name = reader.string(top["name"], "name") if "name" in top else default_name
    description = reader.string(top["description"], "description") if "description" in top else \
        f"path file {source}"
    units = ", ".join(c.unit for c in mech.task)
    start = reader.vector(top["start"], "start", 3, units) if "start" in top else home
    if "segments" not in top:
        reader.fail(root, "segments", "missing (a list of line/arc segments)")
    approach_nodes = _segment_list(reader, top.get("approach"), "approach", allow_empty=True)
    lap_nodes = _segment_list(reader, top["segments"], "segments", allow_empty=False)
    # the lap length is known before psi profiles are placed (psi does not change lengths)
    lap_length = _lap_length(reader, start, approach_nodes, lap_nodes, third.name)
    builder = PathBuilder(start, third=third)
    for i, node in enumerate(approach_nodes):
        _add_segment(reader, builder, node, f"approach[{i}]", lap_length, i, third.name)
    builder.mark()
    first = len(builder.segments)
    for i, node in enumerate(lap_nodes):
        _add_segment(reader, builder, node, f"segments[{i}]", lap_length, first + i, third.name)
    laps = reader.integer(top["laps"], "laps", 1) if "laps" in top else 1
    hold = reader.number(top["hold"], "hold", non_negative=True) if "hold" in top else 0.5
    fraction = reader.number(top["torque_fraction"], "torque_fraction", positive=True) \
        if "torque_fraction" in top else 0.8
    if fraction > 1.0:
        reader.fail(top["torque_fraction"], "torque_fraction", f"expected a value in (0, 1], got {fraction}")
    limits = DEFAULT_LIMITS
    if "limits" in top:
        names = tuple(DEFAULT_LIMITS.as_dict())
        given = reader.mapping(top["limits"], "limits", names)
        values = {k: reader.number(v, f"limits.{k}", positive=True) for k, v in given.items()}
        try:
            limits = DEFAULT_LIMITS.with_overrides(**values)
        except LimitsError as exc:
            reader.fail(top["limits"], "limits", str(exc))
    scenario = Scenario(name, description, (float(start[0]), float(start[1]), float(start[2])),
                        tuple(builder.segments[:first]), tuple(builder.segments[first:]), limits,
                        torque_fraction=fraction, laps=laps, hold=hold, mechanism=mech.name)
    if laps > 1:
        lap_start = builder.segments[first].evaluate(np.zeros(1))[0][0]
        end = builder.pose
        psi0 = builder.segments[first].psi.evaluate(np.zeros(1))[0][0]
        if np.hypot(*(end[:2] - lap_start)) > 1e-6 or abs(end[2] - psi0) > 1e-6:
            reader.fail(top["laps"], "laps", f"{laps} laps need a closed lap, but the lap ends at "
                        f"({end[0]:.4f}, {end[1]:.4f}, {end[2]:.4f}) and starts at "
                        f"({lap_start[0]:.4f}, {lap_start[1]:.4f}, {psi0:.4f})")
    try:
        scenario.path()
    except PathError as exc:
        reader.fail(root, "segments", str(exc), segment=exc.segment)
    return scenario


def _segment_list(reader: _Reader, node: yaml.Node | None, field: str, *, allow_empty: bool) -> list:
    if node is None:
        return []
    if not isinstance(node, yaml.SequenceNode):
        reader.fail(node, field, f"expected a list of segments, got {_kind(node)}")
    if not node.value and not allow_empty:
        reader.fail(node, field, "expected at least one segment")
    return list(node.value)


def _segment_kind(reader: _Reader, node: yaml.Node, field: str) -> tuple[str, yaml.Node]:
    if not isinstance(node, yaml.MappingNode) or len(node.value) != 1:
        reader.fail(node, field, "expected a mapping with one key, line or arc")
    key_node, body = node.value[0]
    kind = key_node.value
    if kind not in ("line", "arc"):
        reader.fail(key_node, f"{field}.{kind}", "unknown segment type (expected line or arc)")
    return kind, body


def _lap_length(reader: _Reader, start, approach_nodes, lap_nodes, third: str) -> float:
    """Lay the geometry without psi to measure the lap (for ``wavelength: lap``)."""
    builder = PathBuilder(start)
    lap_start = None
    for prefix, nodes in (("approach", approach_nodes), ("segments", lap_nodes)):
        if prefix == "segments":
            lap_start = len(builder.segments)
        for i, node in enumerate(nodes):
            _add_segment(reader, builder, node, f"{prefix}[{i}]", None, len(builder.segments), third,
                         geometry_only=True)
    return float(sum(seg.length for seg in builder.segments[lap_start:]))


def _add_segment(reader: _Reader, builder: PathBuilder, node: yaml.Node, field: str, lap_length,
                 index: int, third: str, *, geometry_only: bool = False) -> None:
    """Append one segment; ``third`` is the key of the third coordinate's profile ("psi", "z")."""
    kind, body = _segment_kind(reader, node, field)
    field = f"{field}.{kind}"
    allowed = ("to", "from", third) if kind == "line" else ("centre", "angle", "via", "to", "from", third)
    keys = reader.mapping(body, field, allowed)
    if "from" in keys:
        given = reader.vector(keys["from"], f"{field}.from", 2, "m")
        here = builder.pose[:2]
        gap = float(np.hypot(*(given - here)))
        if gap > 1e-6:
            reader.fail(keys["from"], f"{field}.from",
                        f"segment {index} starts at ({given[0]:.6f}, {given[1]:.6f}) m but the path is at "
                        f"({here[0]:.6f}, {here[1]:.6f}) m: gap {gap:.3g} m", segment=index)
    psi = None if geometry_only or third not in keys else _psi(reader, keys[third], f"{field}.{third}", lap_length)
    try:
        if kind == "line":
            if "to" not in keys:
                reader.fail(body, f"{field}.to", "missing (the end point [x, y] in m)")
            to = reader.vector(keys["to"], f"{field}.to", 2, "m")
            builder.line_to(to[0], to[1], psi)
        elif "centre" in keys:
            if "via" in keys or "to" in keys:
                reader.fail(body, field, "give either centre and angle, or via and to")
            if "angle" not in keys:
                reader.fail(body, f"{field}.angle", "missing (the swept angle in rad)")
            centre = reader.vector(keys["centre"], f"{field}.centre", 2, "m")
            builder.arc(centre, reader.number(keys["angle"], f"{field}.angle"), psi)
        else:
            if "via" not in keys or "to" not in keys:
                reader.fail(body, field, "an arc needs centre and angle, or via and to")
            via = reader.vector(keys["via"], f"{field}.via", 2, "m")
            to = reader.vector(keys["to"], f"{field}.to", 2, "m")
            builder.arc_through(via, to, psi)
    except PathError as exc:
        if isinstance(exc, PathFileError):
            raise
        reader.fail(node, field, str(exc), segment=index)


def _psi(reader: _Reader, node: yaml.Node, field: str, lap_length: float | None):
    """The profile spec of the third coordinate: a number, a sine or a ramp."""
    if isinstance(node, yaml.ScalarNode):
        return reader.number(node, field)
    keys = reader.mapping(node, field, ("sine", "ramp"))
    if len(keys) != 1:
        reader.fail(node, field, "expected one of sine or ramp")
    if "ramp" in keys:
        ramp = reader.mapping(keys["ramp"], f"{field}.ramp", ("to",))
        if "to" not in ramp:
            reader.fail(keys["ramp"], f"{field}.ramp.to", "missing (the value at the segment's end)")
        return RampTo(reader.number(ramp["to"], f"{field}.ramp.to"))
    sine = reader.mapping(keys["sine"], f"{field}.sine", ("amplitude", "wavelength", "phase", "mean"))
    for required in ("amplitude", "wavelength"):
        if required not in sine:
            reader.fail(keys["sine"], f"{field}.sine.{required}", "missing")
    wl_node = sine["wavelength"]
    if isinstance(wl_node, yaml.ScalarNode) and wl_node.value == "lap":
        if lap_length is None:
            reader.fail(wl_node, f"{field}.sine.wavelength", "the lap length is not known here")
        wavelength = lap_length
    else:
        wavelength = reader.number(wl_node, f"{field}.sine.wavelength", positive=True)
    return Sine(reader.number(sine["amplitude"], f"{field}.sine.amplitude"), wavelength,
                reader.number(sine["phase"], f"{field}.sine.phase") if "phase" in sine else 0.0,
                reader.number(sine["mean"], f"{field}.sine.mean") if "mean" in sine else 0.0)
