"""A node parameter's description, shared by every node (plain data, no ROS imports).

Each node keeps a table of these and turns them into ROS parameter descriptors; the table is
the one place that names a parameter, its default (whose Python type fixes the ROS type),
its meaning with unit, its range and whether it may change after start-up.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter.

    Attributes:
        name: parameter name.
        default: default value; its Python type fixes the ROS type (float, int, str, bool,
            list of float).
        description: what it means, with its unit.
        low, high: inclusive range of a scalar number (None: no range).
        read_only: fixed after start-up (structural settings).
    """

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = False

    @property
    def is_integer(self) -> bool:
        return isinstance(self.default, int) and not isinstance(self.default, bool)

    def expected(self) -> str:
        """What a value must be, for error messages: "a double in 0.0001 .. 1.0"."""
        if isinstance(self.default, list):
            kind = f"a list of {len(self.default)} doubles (write 1.0, not 1)"
        else:
            kind = {bool: "a bool", int: "an integer", float: "a double", str: "a string"}[type(self.default)]
        rng = f" in {self.low} .. {self.high}" if self.low is not None else ""
        return f"{kind}{rng}"

    def check(self, value: Any) -> str | None:
        """Why ``value`` cannot be this parameter's value, or None when it can.

        The ROS type is the default's (an int is no double, a bool no int), numbers are
        finite, a scalar lies in ``low .. high`` (a list's entries too, when the spec has a
        range) and a list has the default's length. Cross-field rules are the node's.
        """
        d = self.default
        if isinstance(d, bool):
            ok = isinstance(value, bool)
        elif isinstance(d, (int, float)):
            kind = int if isinstance(d, int) else float
            ok = (isinstance(value, kind) and not isinstance(value, bool) and math.isfinite(value)
                  and self._in_range(value))
        elif isinstance(d, str):
            ok = isinstance(value, str)
        else:
            ok = (not isinstance(value, (str, bytes)) and hasattr(value, "__len__") and len(value) == len(d)
                  and all(isinstance(v, float) and math.isfinite(v) and self._in_range(v) for v in value))
        if ok:
            return None
        sequence = hasattr(value, "__len__") and not isinstance(value, (str, bytes))
        text = repr(list(value) if sequence else value)
        text = text[:120] + ("..." if len(text) > 120 else "")
        if isinstance(d, list) and sequence and len(value) != len(d):
            text += f" ({len(value)} entries; it must have {len(d)} entries)"
        return f"parameter '{self.name}': expected {self.expected()}, got {text}"

    def _in_range(self, value: float) -> bool:
        return (self.low is None or value >= self.low) and (self.high is None or value <= self.high)
