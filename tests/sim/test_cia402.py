"""The CiA 402 profile pieces of the drive backend: states, commands, transitions, units, bus load.

The state machine is checked against the profile's transition table (CiA 402 part 2, the
numbered transitions), the scaling both ways and at its limits, the bus load against a
count of the bits of every frame of one period.
"""
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from crosshead_sim import cia402
from crosshead_sim.cia402 import CONTROLWORDS, STATUSWORDS, Command, DriveScaling, State

S, C = State, Command

#: (from, command, to) for every numbered transition a master triggers.
TRANSITIONS = [
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN, S.READY_TO_SWITCH_ON),            # 2
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON, S.SWITCHED_ON),                  # 3
    (S.SWITCHED_ON, C.ENABLE_OPERATION, S.OPERATION_ENABLED),            # 4
    (S.OPERATION_ENABLED, C.SWITCH_ON, S.SWITCHED_ON),                   # 5 (disable operation)
    (S.SWITCHED_ON, C.SHUTDOWN, S.READY_TO_SWITCH_ON),                   # 6
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),     # 7
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP, S.SWITCH_ON_DISABLED),          # 7
    (S.OPERATION_ENABLED, C.SHUTDOWN, S.READY_TO_SWITCH_ON),             # 8
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),      # 9
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),            # 10
    (S.SWITCHED_ON, C.QUICK_STOP, S.SWITCH_ON_DISABLED),                 # 10
    (S.OPERATION_ENABLED, C.QUICK_STOP, S.QUICK_STOP_ACTIVE),            # 11
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),      # 12
    (S.FAULT, C.FAULT_RESET, S.SWITCH_ON_DISABLED),                      # 15
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION, S.OPERATION_ENABLED),      # 16
]


@pytest.mark.parametrize("state", list(State))
def test_every_state_shows_as_itself(state):
    assert cia402.state_of(STATUSWORDS[state]) is state
    # bits 7-15 (warning, remote, target reached, limits, mode and manufacturer bits) and
    # voltage enabled (4) do not change the state
    assert cia402.state_of(STATUSWORDS[state] | 0xFF90) is state
    assert cia402.state_of(STATUSWORDS[state] & ~cia402.VOLTAGE_ENABLED) is state


def test_a_statusword_of_no_state_is_named():
    with pytest.raises(cia402.StatuswordError, match="0x0001"):
        cia402.state_of(0x0001)


@pytest.mark.parametrize("command", list(Command))
def test_every_controlword_gives_its_command(command):
    assert cia402.command_of(CONTROLWORDS[command], previous=0) is command


def test_fault_reset_is_the_rising_edge_of_bit_7_only():
    assert cia402.command_of(0x0080, previous=0x0000) is C.FAULT_RESET
    assert cia402.command_of(0x0080, previous=0x0080) is None
    assert cia402.command_of(0x0006, previous=0x0080) is C.SHUTDOWN


@pytest.mark.parametrize("start, command, end", TRANSITIONS)
def test_the_numbered_transitions(start, command, end):
    assert cia402.next_state(start, command) is end


def test_commands_a_state_does_not_take_leave_it_alone():
    table = {(s, c) for s, c, _ in TRANSITIONS}
    for state in State:
        for command in Command:
            if (state, command) in table:
                continue
            after = cia402.next_state(state, command)
            if state is S.READY_TO_SWITCH_ON and command is C.ENABLE_OPERATION:
                assert after is S.OPERATION_ENABLED          # 3 and 4 in one go
            elif state is S.SWITCH_ON_DISABLED and command is C.QUICK_STOP or command is C.DISABLE_VOLTAGE \
                    and state not in (S.FAULT, S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
                assert after is S.SWITCH_ON_DISABLED
            elif state is S.OPERATION_ENABLED and command is C.ENABLE_OPERATION:
                assert after is S.OPERATION_ENABLED
            elif state is S.SWITCHED_ON and command is C.SWITCH_ON:
                assert after is S.SWITCHED_ON
            elif state is S.READY_TO_SWITCH_ON and command is C.SHUTDOWN:
                assert after is S.READY_TO_SWITCH_ON
            else:
                assert after is state, (state, command, after)


@pytest.mark.parametrize("start", [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.QUICK_STOP_ACTIVE,
                                   S.FAULT, S.OPERATION_ENABLED])
def test_the_enable_sequence_reaches_operation_enabled_one_transition_at_a_time(start):
    state, previous = start, 0
    for controlword in cia402.enable_sequence(start):
        after = cia402.next_state(state, cia402.command_of(controlword, previous))
        assert after is not state                            # every word moves the drive on
        state, previous = after, controlword
    assert state is S.OPERATION_ENABLED
    assert cia402.delivers_torque(state)


def test_only_an_enabled_drive_delivers_torque_and_a_reacting_one_cannot_be_enabled():
    assert [s for s in State if cia402.delivers_torque(s)] == [S.OPERATION_ENABLED]
    with pytest.raises(cia402.StatuswordError, match="fault reaction active"):
        cia402.enable_sequence(S.FAULT_REACTION_ACTIVE)


# -- units ----------------------------------------------------------------------------------------
SCALE = DriveScaling(counts_per_revolution=2**17, rated_torque=1.0)


@given(st.integers(-(2**31), 2**31 - 1))
def test_counts_to_radians_and_back_is_exact(counts):
    assert SCALE.counts(SCALE.angle(counts)) == counts
    assert SCALE.counts_per_second(SCALE.rate(counts)) == counts


@given(st.floats(-100.0, 100.0))
def test_an_angle_is_off_by_at_most_half_a_count(angle):
    assert abs(SCALE.angle(SCALE.counts(angle)) - angle) <= math.pi / 2**17 + 1e-12


def test_torque_goes_in_thousandths_of_the_rated_torque():
    scale = DriveScaling(counts_per_revolution=4096, rated_torque=2.5)
    assert scale.torque_step == 0.0025
    assert scale.target(1.0) == 400 and scale.torque(400) == pytest.approx(1.0)
    assert scale.target(0.00124) == 0 and scale.target(0.00126) == 1     # the nearest step
    assert scale.target(-1e6) == -32768 and scale.target(1e6) == 32767   # held within int16
    with pytest.raises(ValueError, match="finite"):
        scale.target(float("nan"))


@given(st.floats(-15.0, 15.0))
def test_a_torque_is_off_by_at_most_half_a_step(torque):
    assert abs(SCALE.torque(SCALE.target(torque)) - torque) <= SCALE.torque_step / 2 + 1e-12


def test_scaling_refuses_nonsense_and_positions_beyond_32_bits():
    with pytest.raises(ValueError, match="counts_per_revolution"):
        DriveScaling(counts_per_revolution=0, rated_torque=1.0)
    with pytest.raises(ValueError, match="rated_torque"):
        DriveScaling(counts_per_revolution=4096, rated_torque=float("inf"))
    with pytest.raises(ValueError, match="32-bit"):
        SCALE.counts(1e6)


# -- bus load -------------------------------------------------------------------------------------
def test_frame_bits_count_every_field():
    # SOF 1, identifier 11, RTR 1, IDE 1, r0 1, DLC 4, data, CRC 15, delimiter 1, ACK 2, EOF 7, IFS 3
    assert cia402.frame_bits(0) == 1 + 11 + 1 + 1 + 1 + 4 + 15 + 1 + 2 + 7 + 3
    assert cia402.frame_bits(8) == cia402.frame_bits(0) + 64
    # a stuff bit after every 4 of the 34 + 8n bits from SOF to CRC, at most
    assert cia402.frame_bits(8, worst_case=True) - cia402.frame_bits(8) == (34 + 64 - 1) // 4
    with pytest.raises(ValueError):
        cia402.frame_bits(9)


def test_the_loop_of_four_drives_at_500_hz_needs_a_1_mbit_bus():
    load = cia402.bus_load(4, 0.002, 1e6)
    # four RPDOs of 4 bytes, eight TPDOs of 6 bytes, one SYNC
    nominal = 4 * (47 + 32) + 8 * (47 + 48) + 47
    assert load.bits[0] == nominal == 1123
    assert load.bits[0] < load.bits[1] < 1.25 * load.bits[0]
    assert load.load[0] == pytest.approx(0.5615)
    cia402.check_bus_load(load)                                   # 56-68 %: accepted
    with pytest.raises(cia402.BusLoadError, match=r"1123-\d+ bits every 2 ms = 0.56-0.\d\d Mbit/s, 112-1\d\d % "
                                                  r"of a 0.5 Mbit/s bus \(at most 80 %\)"):
        cia402.check_bus_load(cia402.bus_load(4, 0.002, 500e3))
    cia402.check_bus_load(cia402.bus_load(4, 0.004, 500e3))      # 250 Hz fits half the bit rate


def test_pdo_mappings_are_whole_bytes_within_a_frame():
    assert cia402.pdo_bytes(cia402.RPDO_MAPPING) == 4
    assert [cia402.pdo_bytes(m) for m in cia402.TPDO_MAPPINGS] == [6, 6]
    with pytest.raises(ValueError, match="whole bytes"):
        cia402.pdo_bytes([(0x6040, 0, 12)])
    with pytest.raises(ValueError, match="at most 8"):
        cia402.pdo_bytes([(0x6064, 0, 32)] * 3)
