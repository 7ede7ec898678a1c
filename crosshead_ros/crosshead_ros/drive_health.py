"""What the controller's per-drive /diagnostics statuses say about each drive and encoder.

The controller publishes one status per drive, ``<controller node>: <drive name>``, at once
when it declares a fault (and with its other diagnostics): ERROR with the fault's kind and
the time it was detected, and whether the drive and its encoder are still in use. Nodes that
must follow the controller's accommodation (the planner re-times for the drives left, the
calibration leaves a faulted encoder out) read it here, so the format has one reader.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from .diagnostics import values_of

#: The controller's node name, the prefix of its per-drive statuses.
CONTROLLER_NODE = "controller_node"


@dataclass(frozen=True)
class DriveHealth:
    """One drive as the controller last reported it.

    Attributes:
        drive: the drive's index (0-based). name: its name (``drive_1``, ...).
        encoder_in_use: the controller's pose uses this encoder.
        drive_in_use: the controller commands this drive (False: commanded zero).
        kind: the last declared fault's kind, '' when none.
        time_detected: when that fault was declared [s] (sim time), NaN when none.
    """

    drive: int
    name: str
    encoder_in_use: bool
    drive_in_use: bool
    kind: str = ""
    time_detected: float = math.nan

    @property
    def faulted(self) -> bool:
        return bool(self.kind) or not (self.encoder_in_use and self.drive_in_use)


def health_of(drive: int, name: str, values: Mapping[str, str]) -> DriveHealth:
    """One drive's health from the key-value pairs of its status (what is missing or does not
    read counts as in use, no fault, no time)."""
    try:
        detected = float(values.get("time_detected", "nan"))
    except ValueError:
        detected = math.nan
    return DriveHealth(drive=drive, name=name, encoder_in_use=values.get("encoder", "in use") == "in use",
                       drive_in_use=values.get("drive", "in use") == "in use",
                       kind=values.get("kind", ""), time_detected=detected)


def drive_health(msg, drive_names: Sequence[str], controller: str = CONTROLLER_NODE) -> list[DriveHealth] | None:
    """The controller's per-drive statuses in ``msg`` (a DiagnosticArray), in drive order, or
    None when the message does not carry all of them (another node's diagnostics)."""
    by_name = {st.name: st for st in msg.status}
    out = []
    for i, name in enumerate(drive_names):
        st = by_name.get(f"{controller}: {name}")
        if st is None:
            return None
        out.append(health_of(i, name, values_of(st)))
    return out


def status_time(msg) -> float | None:
    """The stamp of a DiagnosticArray [s]: the controller stamps its per-drive statuses with
    the state that showed the change, so a reader can act on the loop's time; None when unset."""
    stamp = msg.header.stamp
    t = stamp.sec + 1e-9 * stamp.nanosec
    return t if t > 0.0 else None


def faulted_drives(health: Sequence[DriveHealth]) -> list[int]:
    """Indices of the drives the controller no longer commands."""
    return [h.drive for h in health if not h.drive_in_use]


def faulted_encoders(health: Sequence[DriveHealth]) -> list[int]:
    """Indices of the encoders the controller's pose leaves out."""
    return [h.drive for h in health if not h.encoder_in_use]
