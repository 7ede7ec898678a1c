"""Errors of the planner. Each subclasses ValueError, so callers may catch either."""
from __future__ import annotations

from crosshead_ros.errors import InputError as MessageError


class PlannerError(ValueError):
    """Base of the planner's errors."""


class PathError(PlannerError):
    """A path is malformed: segments that do not join, degenerate segments.

    Attributes:
        segment: index of the offending segment, or None.
    """

    def __init__(self, message: str, *, segment: int | None = None):
        super().__init__(message)
        self.segment = segment


class PathFileError(PathError):
    """A path file is malformed.

    Attributes:
        path: the file. line: 1-based line of the offending node, or None.
        field: dotted name of the field, e.g. ``segments[2].arc.centre``.
    """

    def __init__(self, message: str, *, path: str = "", line: int | None = None, field: str = "",
                 segment: int | None = None):
        super().__init__(message, segment=segment)
        self.path = path
        self.line = line
        self.field = field


class LimitsError(PlannerError):
    """Time-law limits or planner settings are invalid; the message names the field."""


class PlanningError(PlannerError):
    """The planner refuses a path: unreachable, too close to a singularity, or infeasible.

    Attributes:
        reason: what is wrong, for logs and diagnostics.
        segment: index of the first bad segment, or None.
        s: arc length within that segment of the first bad point [m], or None.
        point: the first bad pose (3,) in task coordinates ([m, m, rad] on the Crosshead,
            [m, m, m] on the Delta), or None.
    """

    def __init__(self, reason: str, *, segment: int | None = None, s: float | None = None,
                 point=None):
        super().__init__(reason)
        self.reason = reason
        self.segment = segment
        self.s = s
        self.point = point


class InputError(PlannerError, MessageError):
    """A message or parameter value handed to the planner is malformed or out of range; the
    message names the field, what was expected and what came.

    Also a ``crosshead_ros.errors.InputError``: ``reason`` is the short key it is counted
    under ("not_finite", "bad_orientation", "too_many_poses", ...; "invalid_value" for a
    parameter value).
    """

    def __init__(self, message: str, reason: str = "invalid_value"):
        MessageError.__init__(self, reason, message)
