"""The CiA 402 drive profile (CANopen) as far as a torque-driven drive node needs it; no bus I/O.

What a CiA 402 drive backend and an emulated drive share:

- the object indices of the profile it uses, and cyclic synchronous torque mode (10);
- the power state machine: the state a statusword shows (:func:`state_of`), the command a
  controlword gives (:func:`command_of`), what a drive does with it (:func:`next_state`),
  the statusword a drive shows in a state (:data:`STATUSWORDS`), and the controlwords that
  take a drive from where it is to "operation enabled" (:func:`enable_sequence`);
- the unit scaling of one drive (:class:`DriveScaling`): encoder counts and counts/s against
  rad and rad/s, target and actual torque in thousandths of the rated torque (object 0x6076)
  against N m;
- the PDO mapping of the loop (:data:`RPDO_MAPPING`, :data:`TPDO_MAPPINGS`) and the bus load
  it makes at a control period (:func:`bus_load`, :func:`check_bus_load`).
"""
from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

# -- objects ------------------------------------------------------------------------------------
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
#: Modes of operation (0x6060): cyclic synchronous torque.
CYCLIC_SYNCHRONOUS_TORQUE = 10

#: What the loop sends each drive every period: (index, subindex, bits).
RPDO_MAPPING: tuple[tuple[int, int, int], ...] = ((CONTROLWORD, 0, 16), (TARGET_TORQUE, 0, 16))
#: What each drive sends back every period, in two TPDOs (a CAN frame holds 8 bytes).
TPDO_MAPPINGS: tuple[tuple[tuple[int, int, int], ...], ...] = (
    ((STATUSWORD, 0, 16), (POSITION_ACTUAL, 0, 32)),
    ((VELOCITY_ACTUAL, 0, 32), (TORQUE_ACTUAL, 0, 16)),
)


class State(enum.Enum):
    """The power states of a CiA 402 drive."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# statusword bits 0-3, 5, 6 (mask, value) per state, in the profile's table
_STATE_BITS = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)
#: The statusword an emulated drive shows in each state (bit 4, voltage enabled, where the
#: power stage is on).
STATUSWORDS = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021,
    State.SWITCHED_ON: 0x0033,
    State.OPERATION_ENABLED: 0x0037,
    State.QUICK_STOP_ACTIVE: 0x0017,
    State.FAULT_REACTION_ACTIVE: 0x001F,
    State.FAULT: 0x0008,
}
#: Statusword bit 4: voltage enabled.
VOLTAGE_ENABLED = 0x0010


class StatuswordError(ValueError):
    """A statusword that shows no state of the profile."""


def state_of(statusword: int) -> State:
    """The state a statusword (0x6041) shows.

    Raises:
        StatuswordError: the bits match no state (the value is named).
    """
    for mask, value, state in _STATE_BITS:
        if statusword & mask == value:
            return state
    raise StatuswordError(f"statusword 0x{statusword:04X} shows no CiA 402 state")


class Command(enum.Enum):
    """What a controlword (0x6040) asks of the state machine."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


#: The controlword a master sends for each command.
CONTROLWORDS = {
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.FAULT_RESET: 0x0080,
}


def command_of(controlword: int, previous: int = 0) -> Command | None:
    """The command of a controlword given the one before it (a fault reset is the rising
    edge of bit 7); None for a combination the profile does not define.

    Bits 0-3 (switch on, enable voltage, quick stop (low = active), enable operation) decide
    the others in the profile's order: disable voltage wins over quick stop, which wins
    over the rest.
    """
    if controlword & 0x80 and not previous & 0x80:
        return Command.FAULT_RESET
    if controlword & 0x80:
        return None                        # bit 7 held: no new command
    if not controlword & 0x02:
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:
        return Command.QUICK_STOP
    low = controlword & 0x0F
    if low == 0x06 or low == 0x0E:
        return Command.SHUTDOWN
    if low == 0x07:
        return Command.SWITCH_ON           # also "disable operation" from operation enabled
    if low == 0x0F:
        return Command.ENABLE_OPERATION    # also "switch on" + enable from switched on
    return None


def next_state(state: State, command: Command | None) -> State:
    """The state a drive goes to on a command (the profile's transitions 2-12, 15, 16);
    unchanged for a command the state does not take. "switch on" from operation enabled is
    "disable operation" (back to switched on); "enable operation" from ready to switch on
    passes through switched on at once (3 then 4)."""
    s, c = State, Command
    if command is None:
        return state
    if state is s.FAULT:
        return s.SWITCH_ON_DISABLED if command is c.FAULT_RESET else state
    if state in (s.NOT_READY_TO_SWITCH_ON, s.FAULT_REACTION_ACTIVE):
        return state                       # the drive leaves these by itself
    if command is c.DISABLE_VOLTAGE:
        return s.SWITCH_ON_DISABLED        # 7, 9, 10, 12
    if state is s.SWITCH_ON_DISABLED:
        return s.READY_TO_SWITCH_ON if command is c.SHUTDOWN else state                      # 2
    if state is s.QUICK_STOP_ACTIVE:
        return s.OPERATION_ENABLED if command is c.ENABLE_OPERATION else state               # 16
    if command is c.QUICK_STOP:
        return s.QUICK_STOP_ACTIVE if state is s.OPERATION_ENABLED else s.SWITCH_ON_DISABLED  # 11; 7, 10
    if command is c.SHUTDOWN:
        return s.READY_TO_SWITCH_ON                                                           # 6, 8
    if command is c.SWITCH_ON:
        return s.SWITCHED_ON                                                                  # 3, 5
    if command is c.ENABLE_OPERATION:
        return s.OPERATION_ENABLED                                                            # 3 + 4, 4
    return state


def enable_sequence(state: State) -> list[int]:
    """The controlwords that take a drive from ``state`` to operation enabled, one
    transition each (a fault is reset first)."""
    steps = {
        State.FAULT: [Command.FAULT_RESET, Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION],
        State.SWITCH_ON_DISABLED: [Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION],
        State.READY_TO_SWITCH_ON: [Command.SWITCH_ON, Command.ENABLE_OPERATION],
        State.SWITCHED_ON: [Command.ENABLE_OPERATION],
        State.QUICK_STOP_ACTIVE: [Command.ENABLE_OPERATION],
        State.OPERATION_ENABLED: [],
    }
    if state not in steps:
        raise StatuswordError(f"a drive in '{state.value}' cannot be enabled; it leaves that state by itself")
    return [CONTROLWORDS[c] for c in steps[state]]


def delivers_torque(state: State) -> bool:
    """Only an enabled drive applies its target torque."""
    return state is State.OPERATION_ENABLED


# -- units --------------------------------------------------------------------------------------
INT16 = (-(2**15), 2**15 - 1)
INT32 = (-(2**31), 2**31 - 1)


@dataclass(frozen=True)
class DriveScaling:
    """One drive's units on the bus.

    Attributes:
        counts_per_revolution: encoder counts per revolution of the arm.
        rated_torque: the drive's rated torque, object 0x6076 [N m]; target and actual
            torque (0x6071, 0x6077) count thousandths of it.
    """

    counts_per_revolution: int
    rated_torque: float

    def __post_init__(self):
        if not (isinstance(self.counts_per_revolution, int) and self.counts_per_revolution > 0):
            raise ValueError(f"counts_per_revolution must be a positive integer, got {self.counts_per_revolution!r}")
        if not (math.isfinite(self.rated_torque) and self.rated_torque > 0):
            raise ValueError(f"rated_torque must be a positive number of N m, got {self.rated_torque!r}")

    @property
    def torque_step(self) -> float:
        """The smallest torque step on the bus [N m]."""
        return self.rated_torque / 1000.0

    def angle(self, counts: int) -> float:
        """Position actual (0x6064) [counts] -> angle [rad]."""
        return counts * 2.0 * math.pi / self.counts_per_revolution

    def counts(self, angle: float) -> int:
        """Angle [rad] -> position [counts], rounded to the nearest; refused outside int32."""
        return _fit(round(angle * self.counts_per_revolution / (2.0 * math.pi)), INT32, "position")

    def rate(self, counts_per_second: int) -> float:
        """Velocity actual (0x606C) [counts/s] -> angular rate [rad/s]."""
        return counts_per_second * 2.0 * math.pi / self.counts_per_revolution

    def counts_per_second(self, rate: float) -> int:
        """Angular rate [rad/s] -> velocity [counts/s], rounded to the nearest."""
        return _fit(round(rate * self.counts_per_revolution / (2.0 * math.pi)), INT32, "velocity")

    def target(self, torque: float) -> int:
        """Torque [N m] -> target torque (0x6071) [per mille of rated], rounded to the
        nearest step and held within int16."""
        if not math.isfinite(torque):
            raise ValueError(f"torque must be finite, got {torque!r}")
        return max(INT16[0], min(INT16[1], round(torque / self.torque_step)))

    def torque(self, per_mille: int) -> float:
        """Target or actual torque (0x6071, 0x6077) [per mille of rated] -> torque [N m]."""
        return per_mille * self.torque_step


def _fit(value: int, bounds: tuple[int, int], what: str) -> int:
    if not bounds[0] <= value <= bounds[1]:
        raise ValueError(f"{what} {value} counts does not fit the 32-bit object")
    return value


# -- bus load -----------------------------------------------------------------------------------
#: A classic CAN data frame with an 11-bit identifier, without stuffing: start of frame,
#: identifier, RTR, IDE, r0, DLC (19), CRC and its delimiter (16), ACK (2), end of frame (7),
#: and the 3-bit interframe space.
FRAME_OVERHEAD_BITS = 47
#: The bits of a frame that bit stuffing acts on: start of frame to the end of the CRC, 34 of
#: them without the data.
_STUFFED_BITS = 34
#: Highest bus load the backend accepts: above it a late frame delays the next period's.
MAX_BUS_LOAD = 0.8


def frame_bits(data_bytes: int, *, worst_case: bool = False) -> int:
    """Bits on the wire of one CAN frame with ``data_bytes`` (0-8) of data, nominal or with
    the most stuff bits the frame can need."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a CAN frame holds 0 to 8 data bytes, got {data_bytes}")
    bits = FRAME_OVERHEAD_BITS + 8 * data_bytes
    if worst_case:
        bits += (_STUFFED_BITS + 8 * data_bytes - 1) // 4
    return bits


def pdo_bytes(mapping: Sequence[tuple[int, int, int]]) -> int:
    """Data bytes of a PDO with this mapping ((index, subindex, bits), ...)."""
    bits = sum(entry[2] for entry in mapping)
    if bits % 8 or not 0 < bits <= 64:
        raise ValueError(f"a PDO maps whole bytes, at most 8, got {bits} bits")
    return bits // 8


@dataclass(frozen=True)
class BusLoad:
    """The loop's traffic per control period.

    Attributes:
        bits: per period, nominal and with worst-case bit stuffing.
        period: the control period [s].
        bitrate: the bus bit rate [bit/s].
    """

    bits: tuple[int, int]
    period: float
    bitrate: float

    @property
    def bit_rate_needed(self) -> tuple[float, float]:
        """[bit/s], nominal and worst case."""
        return self.bits[0] / self.period, self.bits[1] / self.period

    @property
    def load(self) -> tuple[float, float]:
        """Fraction of the bus, nominal and worst case."""
        return self.bit_rate_needed[0] / self.bitrate, self.bit_rate_needed[1] / self.bitrate

    def describe(self) -> str:
        (nominal, worst), (low, high) = self.bit_rate_needed, self.load
        return (f"{self.bits[0]}-{self.bits[1]} bits every {self.period * 1e3:g} ms = {nominal / 1e6:.2f}-"
                f"{worst / 1e6:.2f} Mbit/s, {100 * low:.0f}-{100 * high:.0f} % of a {self.bitrate / 1e6:g} Mbit/s bus")


def bus_load(drives: int, period: float, bitrate: float, *, rpdo=RPDO_MAPPING, tpdos=TPDO_MAPPINGS,
             sync: bool = True) -> BusLoad:
    """The loop's traffic: per drive one RPDO and its TPDOs, plus one SYNC, every period."""
    if drives < 1 or not period > 0 or not bitrate > 0:
        raise ValueError("drives, period and bitrate must be positive")
    frames = [pdo_bytes(rpdo)] * drives + [pdo_bytes(m) for m in tpdos] * drives + ([0] if sync else [])
    bits = (sum(frame_bits(n) for n in frames), sum(frame_bits(n, worst_case=True) for n in frames))
    return BusLoad(bits, period, bitrate)


class BusLoadError(ValueError):
    """The loop's traffic does not fit the bus; the message gives the figures."""


def check_bus_load(load: BusLoad, limit: float = MAX_BUS_LOAD) -> None:
    """Refuse a bus load above ``limit`` (worst case), with the figures.

    Raises:
        BusLoadError: e.g. "bus load too high: 1123-1355 bits every 2 ms = 0.56-0.68
            Mbit/s, 112-136 % of a 0.5 Mbit/s bus (at most 80 %)".
    """
    if load.load[1] > limit:
        raise BusLoadError(f"bus load too high: {load.describe()} (at most {100 * limit:.0f} %)")
