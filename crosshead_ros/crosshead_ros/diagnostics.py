"""/diagnostics statuses with one naming rule and one value format.

Naming rule: a node's status is called "<node name>: <what>" ("sim_node: drives",
"controller_node: control"), so that it can be told from the others on a shared
/diagnostics; ``hardware_id`` names the thing behind it.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

LEVELS = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN, "error": DiagnosticStatus.ERROR,
          "stale": DiagnosticStatus.STALE}


def format_value(value: Any) -> str:
    """A value as /diagnostics carries it: floats with 6 significant digits, the rest as str."""
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def status(node_name: str, what: str, level: str, message: str, values: Mapping[str, Any],
           hardware_id: str = "crosshead") -> DiagnosticStatus:
    """One status named by the rule above; ``level`` is a key of LEVELS."""
    st = DiagnosticStatus(level=LEVELS[level], name=f"{node_name}: {what}", message=message,
                          hardware_id=hardware_id)
    st.values = [KeyValue(key=str(k), value=format_value(v)) for k, v in values.items()]
    return st


def array(stamp, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    """A DiagnosticArray stamped ``stamp`` (builtin_interfaces/Time) holding the statuses."""
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = list(statuses)
    return msg


def values_of(st) -> dict[str, str]:
    """A status's key-value pairs as a dict (for readers of /diagnostics)."""
    return {kv.key: kv.value for kv in st.values}
