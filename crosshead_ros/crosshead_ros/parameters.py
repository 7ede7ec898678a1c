"""Node parameters from ParameterSpec tables: descriptors, declaration, one error format.

A node keeps its parameters in a table of :class:`crosshead_model.parameter_spec.ParameterSpec`
(name, default whose type fixes the ROS type, description with unit, range, read-only). This
module turns the table into declared ROS parameters; every refusal, at start-up or at run
time, reads "parameter 'name': expected <what>, got <what came>".
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.parameter import Parameter

from crosshead_model.parameter_spec import ParameterSpec

from .errors import StartupError


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The ROS descriptor of a spec: description, read-only and the range of a scalar number."""
    desc = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.low is not None and not isinstance(spec.default, (bool, list)):
        if spec.is_integer:
            desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                            to_value=float(spec.high), step=0.0)]
    return desc


def declare(node, specs: Iterable[ParameterSpec]) -> dict[str, Any]:
    """Declare every spec on ``node``; returns name -> value (lists as Python lists).

    Raises:
        StartupError: a value given at start-up (a params file, ``-p``, overrides) has the
            wrong type or lies outside the range, named with what was expected and what came.
    """
    values: dict[str, Any] = {}
    for spec in specs:
        try:
            node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except ParameterException as exc:
            override = getattr(node, "_parameter_overrides", {}).get(spec.name)
            got = repr(override.value) if override is not None else str(exc)
            raise StartupError(spec.name, f"expected {spec.expected()}, got {got}") from None
        value = node.get_parameter(spec.name).value
        problem = spec.check(list(value) if isinstance(spec.default, list) else value)
        if problem:
            raise StartupError("", problem)
        values[spec.name] = list(value) if isinstance(spec.default, list) else value
    return values


def declare_string_array(node, name: str, description: str, *, read_only: bool = True,
                         expected: str = "a list of strings") -> list[str]:
    """Declare a string-array parameter without a default (rclpy would type an empty list as
    bytes); unset means empty. Returns its value.

    Raises:
        StartupError: a value of another type given at start-up, "parameter 'x': expected
            <expected>, got <what came>".
    """
    try:
        node.declare_parameter(name, Parameter.Type.STRING_ARRAY,
                               ParameterDescriptor(description=description, read_only=read_only))
    except ParameterException as exc:
        override = getattr(node, "_parameter_overrides", {}).get(name)
        got = repr(override.value) if override is not None else str(exc)
        raise StartupError(name, f"expected {expected}, got {got}") from None
    try:
        value = node.get_parameter(name).value
    except ParameterUninitializedException:
        return []
    return [str(v) for v in (value or ())]


class NamedRefusals:
    """Mixin for a Node: rclpy's own refusals (type, range, read-only) name the parameter, so
    that the reason of a refused batch says which entry was at fault."""

    def _apply_descriptor(self, parameter, descriptor=None, check_read_only=True):
        result = super()._apply_descriptor(parameter, descriptor, check_read_only)
        if not result.successful and parameter.name not in result.reason:
            result.reason = f"parameter '{parameter.name}': {result.reason}"
        return result
