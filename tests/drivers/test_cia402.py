import itertools

import pytest

from drivers.can.cia402 import (
    TRANSITIONS,
    Command,
    State,
    command_of,
    controlword_for,
    next_state,
    path_to,
    state_of,
)
from drivers.sim.drive import SimulatedDrive
from drivers.sim.motor import MotorParams
from tests.conftest import ROOT

EDS = ROOT / "configs" / "drives" / "endoservo_csp_drive.eds"


def test_statusword_patterns_round_trip():
    for state in State:
        mask, value = state.value
        for noise in (0x0000, 0xFF90 & ~mask):  # bits outside the mask do not matter
            assert state_of(value | noise) is state
    assert state_of(0x0027 | 0x1000) is State.OPERATION_ENABLED


def test_controlword_commands_decode():
    for command in Command:
        assert command_of(command.value) is command
    assert command_of(0x000F | 0x0100) is Command.ENABLE_OPERATION  # halt bit ignored here
    assert command_of(0x0004) is Command.DISABLE_VOLTAGE
    assert command_of(0x000B) is Command.QUICK_STOP


def _drive_in(state: State) -> SimulatedDrive:
    d = SimulatedDrive(1, str(EDS), MotorParams(), 0.004)
    d.state = state
    return d


@pytest.mark.parametrize("state, command", list(itertools.product(State, Command)))
def test_every_state_command_pair_on_the_simulated_drive(state, command):
    d = _drive_in(state)
    d._apply_controlword(command.value)
    if state is State.FAULT:
        expected = State.SWITCH_ON_DISABLED if command is Command.FAULT_RESET else State.FAULT
    elif state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
        expected = state  # automatic states ignore commands
    else:
        expected = TRANSITIONS.get((state, command), (state, None))[0]
    assert d.state is expected
    assert next_state(state, command) is TRANSITIONS.get((state, command), (state, 0))[0]


def test_fault_reset_needs_a_rising_edge():
    d = _drive_in(State.FAULT)
    d._last_cw = Command.FAULT_RESET.value  # bit 7 already high
    d._apply_controlword(Command.FAULT_RESET.value)
    assert d.state is State.FAULT
    d._apply_controlword(0)
    d._apply_controlword(Command.FAULT_RESET.value)
    assert d.state is State.SWITCH_ON_DISABLED


def test_transition_numbers_cover_the_standard():
    numbers = {n for _, n in TRANSITIONS.values()}
    assert numbers == {2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 15, 16}  # 0, 1, 13, 14 automatic


@pytest.mark.parametrize("src, dst", sorted({(s, d) for (s, _), (d, _) in TRANSITIONS.items()},
                                            key=str))
def test_every_direct_pair_has_its_controlword(src, dst):
    cw = controlword_for(src, dst)
    assert cw is not None and next_state(src, command_of(cw)) is dst


def test_routes_to_operation_enabled_avoid_resuming_from_quick_stop():
    route = path_to(State.QUICK_STOP_ACTIVE, State.OPERATION_ENABLED)
    assert [s for s, _ in route] == [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
                                     State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert [cw for _, cw in path_to(State.FAULT, State.OPERATION_ENABLED)] == [
        0x80, 0x06, 0x07, 0x0F]
    with pytest.raises(ValueError, match="no CiA 402 route"):
        path_to(State.OPERATION_ENABLED, State.FAULT)
