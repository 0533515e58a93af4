"""CiA 402 (IEC 61800-7-201) drive state machine: states, commands, transitions.

The statusword patterns, controlword commands and transition numbers follow the standard's
state diagram; both the drive client (which chooses controlwords) and the simulated drive
(which executes them) use these tables, so a test of every pair covers both sides.

::

    NOT READY TO SWITCH ON --1--> SWITCH ON DISABLED <--7,9,10,12--+
                                   |  ^ 15 (fault reset)           |
                                 2 v  |                            |
                           READY TO SWITCH ON <--6,8--+            |
                                 3 v                  |            |
                               SWITCHED ON <--5-- OPERATION ENABLED
                                 4 +-----------------> ^    | 11
                                                    16 |    v
                                                  QUICK STOP ACTIVE
    any --13--> FAULT REACTION ACTIVE --14--> FAULT
"""

from __future__ import annotations

import enum

__all__ = ["Command", "MODE_CSP", "State", "TRANSITIONS", "command_of", "controlword_for",
           "next_state", "path_to", "state_of"]

MODE_CSP = 8  # modes of operation 0x6060: cyclic synchronous position
SUPPORTS_CSP_BIT = 1 << 7  # in 0x6502, supported drive modes

# statusword bits
SW_TARGET_REACHED = 1 << 10
SW_FOLLOWING_ERROR = 1 << 13
SW_DRIVE_FOLLOWS = 1 << 12  # CSP: target position ignored (0) / followed (1)
SW_REMOTE = 1 << 9
SW_VOLTAGE_ENABLED = 1 << 4
CW_FAULT_RESET = 1 << 7


class State(enum.Enum):
    """Drive states with their statusword (mask, value)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def bits(self) -> int:
        return self.value[1]

    @property
    def label(self) -> str:
        return self.name.replace("_", " ")


class Command(enum.Enum):
    """Controlword commands (bits 0-3 and 7) and the word the client sends for each."""

    SHUTDOWN = 0x06
    SWITCH_ON = 0x07  # also "disable operation" from OPERATION ENABLED
    ENABLE_OPERATION = 0x0F
    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    FAULT_RESET = 0x80


# (from, command) -> (to, transition number of the standard)
TRANSITIONS: dict[tuple[State, Command], tuple[State, int]] = {
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 2),
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): (State.SWITCHED_ON, 3),
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): (State.SWITCHED_ON, 3),
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 4),
    (State.OPERATION_ENABLED, Command.SWITCH_ON): (State.SWITCHED_ON, 5),
    (State.SWITCHED_ON, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 6),
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 7),
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, 7),
    (State.OPERATION_ENABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 8),
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 9),
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 10),
    (State.SWITCHED_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, 10),
    (State.OPERATION_ENABLED, Command.QUICK_STOP): (State.QUICK_STOP_ACTIVE, 11),
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 12),
    (State.FAULT, Command.FAULT_RESET): (State.SWITCH_ON_DISABLED, 15),
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 16),
}

# Transitions the client never uses to reach a state: re-enabling straight out of QUICK STOP
# ACTIVE (16) would resume motion without the operator's reset; the route goes through
# SWITCH ON DISABLED instead, where the target is re-aligned with the actual position.
_CLIENT_AVOIDS = {16}


def _decode(bits: int) -> State | None:
    for state in State:
        mask, value = state.value
        if bits & mask == value:
            return state
    return None


# every state is decided by statusword bits 0-6: a table instead of a search per TPDO
_STATE_BY_LOW_BITS = tuple(_decode(bits) for bits in range(0x80))


def state_of(statusword: int) -> State | None:
    """The state a statusword shows, or None for a pattern the standard does not define."""
    return _STATE_BY_LOW_BITS[statusword & 0x7F]


def command_of(controlword: int) -> Command:
    """The command a controlword carries (bit 7 = fault reset is edge-triggered by the
    drive; here it is read as level, the drive keeps the edge)."""
    if controlword & CW_FAULT_RESET:
        return Command.FAULT_RESET
    if not controlword & 0x02:  # enable voltage off
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:  # quick stop is active low
        return Command.QUICK_STOP
    if controlword & 0x01:
        return Command.ENABLE_OPERATION if controlword & 0x08 else Command.SWITCH_ON
    return Command.SHUTDOWN


def next_state(state: State, command: Command) -> State:
    """The drive's response to a command: the table's transition, else unchanged."""
    hit = TRANSITIONS.get((state, command))
    return hit[0] if hit else state


def controlword_for(state: State, target: State) -> int | None:
    """Controlword of the direct transition state -> target, None if there is none."""
    for (src, command), (dst, _) in TRANSITIONS.items():
        if src is state and dst is target:
            return command.value
    return None


def path_to(state: State, target: State) -> list[tuple[State, int]]:
    """Shortest route ``[(next state, controlword), ...]`` from state to target (breadth
    first over `TRANSITIONS`, without transition 16); empty when already there.

    Raises ValueError when no route exists (FAULT and the automatic states cannot be
    entered on purpose).
    """
    routes: dict[State, list[tuple[State, int]]] = {state: []}
    frontier = [state]
    while frontier and target not in routes:
        nxt = []
        for current in frontier:
            for (src, command), (dst, number) in TRANSITIONS.items():
                if src is current and dst not in routes and number not in _CLIENT_AVOIDS:
                    routes[dst] = routes[current] + [(dst, command.value)]
                    nxt.append(dst)
        frontier = nxt
    if target not in routes:
        raise ValueError(f"no CiA 402 route from {state.label} to {target.label}")
    return routes[target]
