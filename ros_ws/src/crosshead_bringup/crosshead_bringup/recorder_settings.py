"""Settings of the recorder node: one table of parameters and their checks (no rclpy).

The node declares each entry of :data:`PARAMETERS` as a read-only ROS parameter with its
description and range and runs :func:`validate` on the values it got, so the rules live in
one place and hold for plain-Python users of :func:`crosshead_bringup.recorder_node.record`
too. Every refusal names the parameter, what was expected and what came.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from crosshead_model.parameter_spec import ParameterSpec
from crosshead_ros.errors import StartupError

#: Chunk compressions the bag writer offers.
COMPRESSIONS = ('zstd', 'lz4', 'none')
#: Parameters holding a list of topic names.
STRING_ARRAYS = ('topics', 'exclude_topics')

PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec('output', '', 'bag directory; must not exist or be empty; empty = '
                  "rosbag2's default name in the working directory", read_only=True),
    ParameterSpec('topics', [], 'topics to record; empty = every topic discovered',
                  read_only=True),
    ParameterSpec('exclude_topics', [], 'topics never recorded', read_only=True),
    ParameterSpec('include_hidden_topics', False, 'also record hidden topics when recording all',
                  read_only=True),
    ParameterSpec('discovery_period', 0.5, 'period of topic discovery [s]', 0.01, 60.0, True),
    ParameterSpec('chunk_size', 1 << 20, 'uncompressed MCAP chunk size [bytes]', 1, 1 << 30,
                  True),
    ParameterSpec('compression', 'zstd', "chunk compression: 'zstd', 'lz4' or 'none'",
                  read_only=True),
    ParameterSpec('flush_period', 5.0, 'close the open chunk at least this often [s]; 0 = only '
                  'when full (bounds what a hard kill loses)', 0.0, 3600.0, True),
    ParameterSpec('queue_depth', 2000, 'history depth of each subscription', 1, 100000, True),
    ParameterSpec('diagnostics_period', 1.0, 'period of the /diagnostics status [s]', 0.1, 60.0,
                  True),
    ParameterSpec('lockstep_lag', 0.0, 'lockstep: publish lockstep/horizon = the stamp of the last '
                  'recorded message of horizon_topic plus this, so that a sim waiting for this node '
                  '(its horizon_nodes) never runs further ahead and no writer history overflows '
                  'before the recorder has the message; 0 = publish no horizon [s]', 0.0, 3600.0, True),
    ParameterSpec('horizon_topic', 'joint_states', 'with lockstep_lag: the stamped topic whose '
                  'recorded stamps the horizon follows', read_only=True),
    ParameterSpec('max_message_size', 64 << 20, 'a serialized message larger than this is not '
                  'recorded, only counted [bytes]', 1, 1 << 30, True),
)

SPECS: dict[str, ParameterSpec] = {spec.name: spec for spec in PARAMETERS}


class RecorderSettingsError(StartupError):
    """A recorder parameter value is invalid; ``field`` names the parameter (the text is
    "parameter 'field': message")."""


def expected(name: str) -> str:
    """What a parameter's value must be, for messages: "an integer in 1 .. 1073741824"."""
    if name in STRING_ARRAYS:
        return 'a list of topic names (strings)'
    if name == 'compression':
        return f'one of {", ".join(COMPRESSIONS)}'
    return SPECS[name].expected()


def defaults() -> dict[str, Any]:
    """Parameter name -> default value (lists copied)."""
    return {spec.name: (list(spec.default) if isinstance(spec.default, list) else spec.default)
            for spec in PARAMETERS}


def _check(spec: ParameterSpec, value: Any) -> None:
    name = spec.name
    if name in STRING_ARRAYS:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v
                                                           for v in value):
            raise RecorderSettingsError(name, f'expected {expected(name)}, got {value!r:.80}')
        return
    default = spec.default
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, float) and math.isfinite(value)
    else:
        ok = isinstance(value, str)
    if ok and spec.low is not None:
        ok = spec.low <= value <= spec.high
    if ok and name == 'compression':
        ok = value in COMPRESSIONS
    if not ok:
        raise RecorderSettingsError(name, f'expected {expected(name)}, got {value!r:.80}')


def validate(values: Mapping[str, Any]) -> dict[str, Any]:
    """Check a set of recorder parameter values; missing ones take their defaults.

    Returns:
        The complete set of values.

    Raises:
        RecorderSettingsError: the first invalid value, or an unknown parameter name.
    """
    unknown = sorted(set(values) - set(SPECS))
    if unknown:
        raise RecorderSettingsError(unknown[0], f'unknown parameter; the recorder has '
                                                f'{", ".join(SPECS)}')
    complete = {**defaults(), **values}
    for spec in PARAMETERS:
        _check(spec, complete[spec.name])
    return complete
