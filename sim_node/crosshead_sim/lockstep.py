"""The sim node's loop logic without ROS: command checks, the lockstep gate, the watchdog.

Lockstep protocol (DESIGN §3): the sim publishes state k stamped t_k and waits for the
``drive_commands`` message stamped t_k. Commands with another stamp are counted and dropped.
Without an answer for ``command_timeout`` (wall time) it re-publishes state k; after
``stop_timeout`` since state k was first published it gives up with an error naming the
stamp. Before the first command ever accepted, it only gives up when ``start_timeout`` > 0
(a controller may take a while to start).

Free-run (DESIGN §5): the last valid command is held; one older than ``watchdog_timeout``
(sim time since it arrived) gives zero torque, as a drive's watchdog does.

Everything here takes times as arguments (wall time from ``time.monotonic``, sim time in
integer nanoseconds), so it is deterministic and testable without a clock.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from crosshead_model.geometry import DRIVE_NAMES
from crosshead_ros.conversions import format_stamp, preview
from crosshead_ros.errors import InputError

#: Reasons a command is dropped; each has its counter in diagnostics.
DROP_REASONS = ("wrong_length", "wrong_names", "not_finite", "out_of_range", "wrong_stamp", "not_running")

#: Largest torque magnitude a command may carry [N m]. The drives saturate far below it
#: (15 N m), so a larger value is garbage rather than a demand to saturate.
MAX_ABS_TORQUE = 1e6


class CommandError(InputError):
    """A command is malformed; ``reason`` is one of DROP_REASONS."""


class CommandParser:
    """Turns command messages into torques (4,) in drive order, or a CommandError.

    A stamped command (JointState) names its joints; any order is accepted, but the names
    must be exactly drive_1..drive_4 once each (missing, unknown or duplicate names are
    refused). The common case (names in drive order) is checked with one comparison.
    Lengths are checked before anything is converted, so a huge message costs no more than
    a small one; torques must be finite and within +-MAX_ABS_TORQUE.
    """

    def __init__(self, names: Sequence[str] = DRIVE_NAMES):
        self.names = tuple(names)
        self._index = {name: i for i, name in enumerate(self.names)}
        self._last_order: tuple[str, ...] | None = None
        self._last_perm: np.ndarray | None = None

    def _check_values(self, values: np.ndarray, what: str) -> np.ndarray:
        # math.isfinite on 4 floats is cheaper than np.isfinite(...).all() on a tiny array
        for v in values:
            if not math.isfinite(v):
                raise CommandError("not_finite", f"{what} must be finite, got {values.tolist()}")
            if abs(v) > MAX_ABS_TORQUE:
                raise CommandError("out_of_range", f"{what} must be within +-{MAX_ABS_TORQUE:g} N m, "
                                   f"got {values.tolist()}")
        return values

    def _check_length(self, values, what: str) -> None:
        if len(values) != len(self.names):
            raise CommandError("wrong_length", f"{what} must have {len(self.names)} entries, got {len(values)}")

    def joint_state(self, names: Sequence[str], efforts) -> np.ndarray:
        """Torques from a JointState's name and effort fields.

        Raises:
            CommandError: wrong_names, wrong_length, not_finite or out_of_range.
        """
        if len(names) != len(self.names):
            raise CommandError("wrong_names", f"name must list {', '.join(self.names)} once each, "
                               f"got {preview(names)}")
        order = tuple(names)
        if order == self.names:
            self._check_length(efforts, "effort")
            return self._check_values(np.array(efforts, dtype=float), "effort")
        if order != self._last_order:
            perm = self._permutation(order)
            self._last_order, self._last_perm = order, perm
        self._check_length(efforts, "effort")
        out = np.empty(len(self.names))
        out[self._last_perm] = np.array(efforts, dtype=float)
        return self._check_values(out, "effort")

    def _permutation(self, order: tuple[str, ...]) -> np.ndarray:
        unknown = [n for n in order if n not in self._index]
        if unknown or len(set(order)) != len(order):
            raise CommandError("wrong_names", f"name must list {', '.join(self.names)} once each, "
                               f"got {list(order)}")
        return np.array([self._index[n] for n in order])

    def array(self, data) -> np.ndarray:
        """Torques from a Float64MultiArray's data (drive order).

        Raises:
            CommandError: wrong_length, not_finite or out_of_range.
        """
        self._check_length(data, "data")
        return self._check_values(np.array(data, dtype=float), "data")


class GateAction:
    """What the gate tells the node to do after a timeout check."""

    NONE = "none"
    REPUBLISH = "republish"
    GIVE_UP = "give_up"


@dataclass
class LockstepGate:
    """Which stamp the sim waits for, and when to re-publish or give up.

    Attributes:
        command_timeout: re-publish after this wall time without the command [s].
        stop_timeout: give up after this wall time since the state was first published [s].
        start_timeout: before any command was accepted, give up after this wall time [s]
            (0: never).
        start_republish: before any command was accepted, re-publish at least this often [s]
            (a controller that subscribed late gets the first state without a long wait).
    """

    command_timeout: float
    stop_timeout: float
    start_timeout: float = 0.0
    start_republish: float = 0.1
    expected_ns: int | None = None
    answered_once: bool = False
    republishes: int = 0
    _first_publish: float = 0.0
    _last_publish: float = 0.0
    _started: float | None = None

    def published(self, stamp_ns: int, now: float) -> None:
        """State stamped stamp_ns was published (for the first time) at wall time now."""
        self.expected_ns = stamp_ns
        self._first_publish = self._last_publish = now
        if self._started is None:
            self._started = now

    def accepts(self, stamp_ns: int) -> bool:
        """Is a command with this stamp the awaited one?"""
        return stamp_ns == self.expected_ns

    def answered(self) -> None:
        """The awaited command came (the node steps and publishes the next state)."""
        self.answered_once = True
        self.expected_ns = None

    def poll(self, now: float) -> str:
        """Check the timeouts at wall time now; a GateAction. REPUBLISH restarts the short timer."""
        if self.expected_ns is None:
            return GateAction.NONE
        if self.answered_once:
            if now - self._first_publish >= self.stop_timeout:
                return GateAction.GIVE_UP
        elif self.start_timeout > 0.0 and now - self._started >= self.start_timeout:
            return GateAction.GIVE_UP
        interval = self.command_timeout if self.answered_once else min(self.command_timeout, self.start_republish)
        if now - self._last_publish >= interval:
            self._last_publish = now
            self.republishes += 1
            return GateAction.REPUBLISH
        return GateAction.NONE

    def give_up_message(self, now: float) -> str:
        """The error for GIVE_UP: which command was awaited and for how long."""
        waited = now - (self._first_publish if self.answered_once else self._started)
        which = "stop_timeout" if self.answered_once else "start_timeout"
        return (f"lockstep: no drive_commands stamped {format_stamp(self.expected_ns)} came within "
                f"{which} = {self.stop_timeout if self.answered_once else self.start_timeout} s "
                f"(waited {waited:.2f} s, {self.republishes} re-publishes in total); stopping")


@dataclass
class Watchdog:
    """Free-run command hold with a timeout in sim time.

    Attributes:
        timeout_ns: a command older than this (sim time since it arrived) is not applied.
        drives: how many drives the commands hold.
    """

    timeout_ns: int
    drives: int = 4
    trips: int = 0
    _torques: np.ndarray = field(init=False)
    _received_ns: int | None = None
    _tripped: bool = False

    def __post_init__(self) -> None:
        self._torques = np.zeros(self.drives)

    def hold(self, torques: np.ndarray, now_ns: int) -> None:
        """A valid command arrived at sim time now_ns."""
        self._torques = np.asarray(torques, dtype=float).copy()
        self._received_ns = now_ns
        self._tripped = False

    def clear(self) -> None:
        """Forget the held command (after a reset)."""
        self._received_ns = None
        self._tripped = False

    @property
    def tripped(self) -> bool:
        """True while the held command is too old (zero torque applied)."""
        return self._tripped

    @property
    def has_command(self) -> bool:
        return self._received_ns is not None

    def torques(self, now_ns: int) -> np.ndarray:
        """The torques to apply over the period starting at sim time now_ns."""
        if self._received_ns is None:
            return np.zeros_like(self._torques)
        if now_ns - self._received_ns > self.timeout_ns:
            if not self._tripped:
                self._tripped = True
                self.trips += 1
            return np.zeros_like(self._torques)
        return self._torques


class RingStats:
    """The last N samples of a quantity (e.g. a round trip in seconds), for p50/p99."""

    def __init__(self, size: int = 2000):
        self._data = np.zeros(size)
        self._n = 0

    def add(self, value: float) -> None:
        self._data[self._n % self._data.size] = value
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self._data.size)

    def percentiles(self, *qs: float) -> list[float]:
        """The requested percentiles of the samples kept (NaN when empty)."""
        n = len(self)
        if n == 0:
            return [math.nan for _ in qs]
        return [float(v) for v in np.percentile(self._data[:n], qs)]


class CommandLatency:
    """Free-run: how long each state took to be answered by its command, and whether the
    answer came in time.

    A state published at step k (stamp k Ts) is answered in time when its command arrives
    before the sim integrates step k -> k + 1, that is while state k is still the current
    one; a later answer (the sim had to use an older command for that step) is a deadline
    miss, and a state never answered is counted once it is ``keep`` states old.

    Args:
        keep: publish times remembered (states older than this are counted as unanswered).
    """

    #: Width of the histogram's bins [s] and their count (the last one also takes longer ones).
    BIN = 250e-6
    BINS = 24

    def __init__(self, keep: int = 256):
        self.latency = RingStats(100_000)
        self.histogram = np.zeros(self.BINS, dtype=int)
        self.max = 0.0
        self.on_time = 0
        self.late = 0
        self.unanswered = 0
        self._keep = keep
        self._published: dict[int, float] = {}

    def published(self, stamp_ns: int, wall: float) -> None:
        """State ``stamp_ns`` went out at ``wall`` [s, perf_counter]."""
        self._published[stamp_ns] = wall
        if len(self._published) > self._keep:
            oldest = next(iter(self._published))
            del self._published[oldest]
            self.unanswered += 1

    def answered(self, stamp_ns: int, wall: float, current_ns: int) -> None:
        """The command for state ``stamp_ns`` arrived at ``wall`` while ``current_ns`` was the
        current state. A second command for one state, or one for a state not remembered, is
        not counted."""
        sent = self._published.pop(stamp_ns, None)
        if sent is None:
            return
        delay = wall - sent
        self.latency.add(delay)
        self.max = max(self.max, delay)
        self.histogram[min(int(delay / self.BIN), self.BINS - 1)] += 1
        if current_ns == stamp_ns:
            self.on_time += 1
        else:
            self.late += 1

    def figures(self) -> dict[str, float | int | str]:
        """For /diagnostics: latency p50/p99/max [us], commands on time, deadline misses, and
        ``latency_histogram``: the counts of the BIN-wide bins from 0, space-separated."""
        p50, p99 = self.latency.percentiles(50, 99)
        return {"latency_us_p50": p50 * 1e6, "latency_us_p99": p99 * 1e6, "latency_us_max": self.max * 1e6,
                "answered_on_time": self.on_time, "deadline_misses": self.late + self.unanswered,
                "answered_late": self.late, "unanswered": self.unanswered,
                "latency_histogram": " ".join(str(int(n)) for n in self.histogram)}


#: A horizon that never holds the loop (a node that will not act on it any more).
HORIZON_NEVER_NS = (2**31 - 1) * 1_000_000_000 + 999_999_999


@dataclass
class HorizonGate:
    """Lockstep with nodes that act on the loop at sim times of their own choosing.

    A node that changes the loop at a sim time it fixes in advance (the calibration applies a
    geometry at ``geometry_apply_time``) publishes its *horizon* H: states stamped before H
    may go out, the state stamped H or later must wait until the node has made and delivered
    its decision and moved H on. The sim holds a stepped state until every listed node's
    horizon is past its stamp, so that the change lands at the same step however long the
    decision took: the run is the same on any machine. A node that does not move its horizon
    on within ``timeout`` s of wall time (dead, or far too slow) is no longer waited for,
    and the run is then no longer reproducible; ``timeouts`` counts those.

    Attributes:
        names: the nodes waited for.
        timeout: wall time a state may be held for one node [s].
    """

    names: tuple[str, ...]
    timeout: float
    horizons: dict[str, int | None] = field(default_factory=dict)
    ignored: set[str] = field(default_factory=set)
    held_since: float | None = None
    holds: int = 0
    held_wall: float = 0.0
    timeouts: int = 0
    refused: int = 0

    def __post_init__(self) -> None:
        self.horizons = {name: None for name in self.names}

    def update(self, name: str, horizon_ns: int) -> bool:
        """A node's new horizon; False if it is not one of the nodes waited for, or if it
        goes back (a horizon only moves on: one that went back would hold the loop for
        nothing, and comes from a confused or foreign publisher)."""
        if name not in self.horizons:
            return False
        previous = self.horizons[name]
        if previous is not None and horizon_ns < previous:
            self.refused += 1
            return False
        self.horizons[name] = int(horizon_ns)
        return True

    def blocking(self, stamp_ns: int) -> list[str]:
        """The nodes that do not (yet) let a state stamped stamp_ns go out."""
        return [name for name, h in self.horizons.items()
                if name not in self.ignored and (h is None or stamp_ns >= h)]

    def allows(self, stamp_ns: int, now: float) -> bool:
        """May the state stamped stamp_ns go out at wall time now? Starts or ends a hold."""
        if self.blocking(stamp_ns):
            if self.held_since is None:
                self.held_since = now
                self.holds += 1
            return False
        if self.held_since is not None:
            self.held_wall += now - self.held_since
            self.held_since = None
        return True

    def expire(self, stamp_ns: int, now: float) -> list[str]:
        """The nodes that have held a state for longer than ``timeout``: they are no longer
        waited for (returned once, so that the caller can say so)."""
        if self.held_since is None or now - self.held_since < self.timeout:
            return []
        late = self.blocking(stamp_ns)
        self.ignored.update(late)
        self.timeouts += len(late)
        return late
