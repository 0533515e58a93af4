"""A simulated CiA 402 servo drive that answers on the CAN bus like a real one.

Built on canopen's `LocalNode` with the drives' EDS: its SDO server serves the object
dictionary; NMT commands drive its NMT state. On top, what a real drive does and LocalNode
does not:

- the full 402 state machine of ``drivers.can.cia402`` (fault, fault reset on the rising
  edge of controlword bit 7, quick stop with the quick stop ramp);
- RPDOs decoded by the mapping the master wrote, latched at SYNC (synchronous transmission);
  SYNC-driven TPDOs encoded by their mapping;
- SYNC is the clock: every SYNC advances the motor by one period (`Motor`), so a simulation
  over the bus is lockstep and deterministic, and real time when SYNC is paced by a clock;
- a heartbeat producer counted in SYNCs (canopen's own one runs on wall-clock timers);
- EMCY on following error and on injected faults; encoder quantisation.

Fault injection for tests: `inject_fault`, `drop_tpdo_probability`, `silence`,
``heartbeat_enabled``, ``refused_modes``.
"""

from __future__ import annotations

import random
import struct

import can
import canopen
from canopen.sdo import SdoAbortedError

from drivers.can.cia402 import (
    CW_FAULT_RESET,
    MODE_CSP,
    SW_DRIVE_FOLLOWS,
    SW_FOLLOWING_ERROR,
    SW_REMOTE,
    SW_TARGET_REACHED,
    SW_VOLTAGE_ENABLED,
    Command,
    State,
    command_of,
    next_state,
)

from .motor import Motor, MotorParams

EMCY_FOLLOWING_ERROR = 0x8611
EMCY_REGISTER_GENERIC = 0x01
_FORMATS = {8: {True: "b", False: "B"}, 16: {True: "h", False: "H"}, 32: {True: "i", False: "I"}}
_SIGNED_TYPES = {canopen.objectdictionary.INTEGER8, canopen.objectdictionary.INTEGER16,
                 canopen.objectdictionary.INTEGER32}
_NMT_OPERATIONAL = next(code for code, name in canopen.nmt.NMT_STATES.items()
                        if name == "OPERATIONAL")
_POWERED = {State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
            State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE}


def _no_value(drive) -> None:
    return None


class SimulatedDrive:
    """One drive node; ``motor.position`` (counts) is what the transmission is fed."""

    def __init__(self, node_id: int, object_dictionary, motor: MotorParams, period_s: float,
                 initial_counts: float = 0.0, seed: int = 0,
                 drop_tpdo_probability: float = 0.0) -> None:
        self.node = canopen.LocalNode(node_id, object_dictionary)
        self.id = node_id
        # canopen's NMT slave would start a wall-clock heartbeat timer when 0x1017 is
        # written; here the heartbeat is counted in SYNCs, so that callback is replaced.
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.period_s = period_s
        self.motor = Motor(motor, initial_counts)
        self.state = State.SWITCH_ON_DISABLED  # transitions 0 and 1 happen at power-on
        self.mode = 0
        self.target = int(round(initial_counts))
        self._prev_target = float(initial_counts)
        self._last_cw = 0
        self._fixed_state: State | None = None  # a state the last controlword left alone
        self._sw_state: State | None = None  # the state `_sw_base` was made for
        self._sw_base = 0
        self.error_code = 0
        self._following_error_s = 0.0
        self._rng = random.Random(seed)
        self.drop_tpdo_probability = drop_tpdo_probability
        self.refused_modes: set[int] = set()
        self.sync_count = 0
        self.on_stepped = None  # called each SYNC after the motor's step, before the TPDO
        self._rpdo_data: bytes | None = None
        self._rpdo_layout = self._tpdo_layout = None
        self._layouts_dirty = True
        self._params: dict[tuple[int, int], int] = {}  # _param's cache, cleared on a write
        self._heartbeat_every: int | None = None  # SYNCs per heartbeat (0: none), likewise
        self._subscribed_rpdo: int | None = None
        self.network = None
        self.silent = False
        self.heartbeat_enabled = True
        self.wall_heartbeat = False  # True: beat on the wall clock (`beat_if_due`), not SYNCs
        self._next_beat_s = 0.0
        self.dropped_tpdos = 0

    # -- bus ---------------------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        network.add_node(self.node)
        self.network = network
        network.subscribe(0x80, self._on_sync)
        network.send_message(0x700 + self.id, bytes([0]))  # boot-up
        self.node.nmt.send_command(0x80)  # INITIALISING -> PRE-OPERATIONAL

    def silence(self) -> None:
        """The node dies: no SDO, NMT, PDO or heartbeat from now on."""
        self.silent = True
        self.node.remove_network()

    # -- object dictionary callbacks ----------------------------------------------------
    def _on_read(self, index, subindex, od):
        live = self._LIVE.get(index)
        return None if live is None else live(self)

    _LIVE = {0x6041: lambda self: self.statusword, 0x6064: lambda self: self.motor.encoder,
             0x6061: lambda self: self.mode, 0x6060: lambda self: self.mode,
             0x603F: lambda self: self.error_code, 0x607A: lambda self: self.target}

    def _param(self, index: int, subindex: int = 0) -> int:
        """A stored parameter (as written by SDO, else the EDS default), without going
        through the read callbacks."""
        cached = self._params.get((index, subindex))
        if cached is not None:
            return cached
        value = self._stored(index, subindex)
        self._params[(index, subindex)] = value
        return value

    def _stored(self, index: int, subindex: int) -> int:
        od = self.node.object_dictionary[index]
        if not isinstance(od, canopen.objectdictionary.ODVariable):
            od = od[subindex]
        raw = self.node.data_store.get(index, {}).get(subindex)
        if raw is not None:
            return od.decode_raw(raw)
        return od.value if od.value is not None else od.default

    def _on_write(self, index, subindex, od, data):
        self._params.clear()  # the store takes the value after the callbacks
        self._heartbeat_every = None
        if 0x1400 <= index <= 0x1BFF:
            self._layouts_dirty = True
        elif index == 0x6040:
            self._apply_controlword(struct.unpack_from("<H", data)[0])
        elif index == 0x6060:
            mode = struct.unpack_from("<b", data)[0]
            if mode not in self.refused_modes:
                self.mode = mode
        elif index == 0x607A:
            self.target = struct.unpack_from("<i", data)[0]
        elif index == 0x6085 and struct.unpack_from("<I", data)[0] == 0:
            raise SdoAbortedError(0x06090030)  # value range exceeded

    # -- 402 -----------------------------------------------------------------------------
    def _apply_controlword(self, cw: int) -> None:
        if cw == self._last_cw and self.state is self._fixed_state:
            return  # the same word, in the state it last left unchanged: nothing to do
        before = self.state
        self._apply_new_controlword(cw)
        self._fixed_state = self.state if self.state is before else None

    def _apply_new_controlword(self, cw: int) -> None:
        rising_reset = bool(cw & CW_FAULT_RESET) and not self._last_cw & CW_FAULT_RESET
        self._last_cw = cw
        if self.state is State.FAULT:
            if rising_reset:
                self.state = State.SWITCH_ON_DISABLED
                self.error_code = 0
                self._send_emcy(0, 0)  # error reset
            return
        if self.state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
            return
        command = command_of(cw)
        if command is Command.FAULT_RESET:
            return  # no fault to reset
        new = next_state(self.state, command)
        if new is State.OPERATION_ENABLED and self.state is not State.OPERATION_ENABLED:
            self._prev_target = self.motor.position
        self.state = new

    def inject_fault(self, code: int = 0x2310) -> None:
        """A drive fault (default 0x2310, continuous over-current): EMCY, fault reaction."""
        self._fault(code)

    def _fault(self, code: int) -> None:
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.error_code = code
        self.state = State.FAULT_REACTION_ACTIVE
        self._send_emcy(code, EMCY_REGISTER_GENERIC)

    def _send_emcy(self, code: int, register: int) -> None:
        if self.network is not None and not self.silent:
            self.node.emcy.send(code, register)

    @property
    def statusword(self) -> int:
        state = self.state
        if state is not self._sw_state:  # the state's own bits, made once per state
            self._sw_state = state
            self._sw_base = state.bits | SW_REMOTE | (SW_VOLTAGE_ENABLED if state in _POWERED
                                                      else 0)
        sw = self._sw_base
        if state is State.OPERATION_ENABLED and self.mode == MODE_CSP:
            sw |= SW_DRIVE_FOLLOWS
            if abs(self.target - self.motor.encoder) <= self._window() // 10:
                sw |= SW_TARGET_REACHED
        if self._following_error_s > 0:
            sw |= SW_FOLLOWING_ERROR
        return sw

    def _window(self) -> int:
        return self._param(0x6065)

    # -- one SYNC: latch, move, report --------------------------------------------------
    def _on_sync(self, can_id, data, timestamp) -> None:
        if self.silent:  # a dead node: its motor stands, the plant behind it goes on
            if self.on_stepped is not None:
                self.on_stepped()
            return
        self.sync_count += 1
        operational = self.node.nmt._state == _NMT_OPERATIONAL  # `state`'s name, unmade
        if operational:
            if self._layouts_dirty:
                self._build_layouts()
            if self._rpdo_data is not None:
                self._latch_rpdo(self._rpdo_data)
        self._step()
        if self.on_stepped is not None:  # the plant behind the motor, before it is reported
            self.on_stepped()
        if operational and self._tpdo_layout is not None:
            self._send_tpdo()
        self._heartbeat()

    def _step(self) -> None:
        T = self.period_s
        if self.state is State.OPERATION_ENABLED and self.mode == MODE_CSP:
            self.motor.follow(self._prev_target, float(self.target), T)
            self._prev_target = float(self.target)
            self._check_following_error()
            return
        self._following_error_s = 0.0
        if self.state in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self.motor.decelerate(float(self._param(0x6085)), T)
            if self.state is State.FAULT_REACTION_ACTIVE and self.motor.velocity == 0.0:
                self.state = State.FAULT  # transition 14
        else:
            self.motor.coast(T)
        self._prev_target = self.motor.position

    def _check_following_error(self) -> None:
        if abs(self.target - self.motor.encoder) > self._window():
            self._following_error_s += self.period_s
            if self._following_error_s * 1000.0 > self._param(0x6066):
                self._fault(EMCY_FOLLOWING_ERROR)
        else:
            self._following_error_s = 0.0

    def beat_if_due(self, now_s: float) -> None:
        """With ``wall_heartbeat``: the heartbeat when its producer time has passed on the
        wall clock, as a real drive's (called often, from a thread of the bank's)."""
        period_ms = self._param(0x1017)
        if self.silent or not self.heartbeat_enabled or period_ms <= 0 or self.network is None:
            return
        if now_s >= self._next_beat_s:
            self._next_beat_s = max(self._next_beat_s + period_ms / 1000.0, now_s)
            self.network.send_message(0x700 + self.id, bytes([self.node.nmt._state]))

    def _heartbeat(self) -> None:
        if self.wall_heartbeat:
            return
        every = self._heartbeat_every
        if every is None:  # after a write: from the producer time, 0 for none
            period_ms = self._param(0x1017)
            every = self._heartbeat_every = 0 if period_ms <= 0 else max(
                1, round(period_ms / 1000.0 / self.period_s))
        if every == 0 or not self.heartbeat_enabled:
            return
        if self.sync_count % every == 0:
            self.network.send_message(0x700 + self.id, bytes([self.node.nmt._state]))

    # -- PDOs ------------------------------------------------------------------------------
    def _layout(self, comm: int, mapping: int):
        cob_id = self._param(comm, 1)
        if cob_id & 0x80000000:
            return None
        fields, fmt = [], "<"
        for sub in range(1, self._param(mapping, 0) + 1):
            entry = self._param(mapping, sub)
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            od = self.node.object_dictionary[index]
            if not isinstance(od, canopen.objectdictionary.ODVariable):
                od = od[subindex]
            fmt += _FORMATS[bits][od.data_type in _SIGNED_TYPES]
            fields.append(index)
        return cob_id & 0x7FF, struct.Struct(fmt), tuple(fields)

    def _build_layouts(self) -> None:
        self._rpdo_layout = self._layout(0x1400, 0x1600)
        self._tpdo_layout = self._layout(0x1800, 0x1A00)
        if self._tpdo_layout is not None:  # one frame refilled each SYNC: the bus copies it
            cob_id, layout, fields = self._tpdo_layout
            self._tpdo_message = can.Message(arbitration_id=cob_id, is_extended_id=False,
                                             data=bytes(layout.size))
            # a mapped object that is not live has no value to send: packing it fails
            self._tpdo_values = tuple(self._LIVE.get(index, _no_value) for index in fields)
        if self._subscribed_rpdo is not None:
            self.network.unsubscribe(self._subscribed_rpdo, self._on_rpdo)
            self._subscribed_rpdo = None
        if self._rpdo_layout is not None:
            self._subscribed_rpdo = self._rpdo_layout[0]
            self.network.subscribe(self._subscribed_rpdo, self._on_rpdo)
        self._layouts_dirty = False

    def _on_rpdo(self, can_id, data, timestamp) -> None:
        self._rpdo_data = bytes(data)  # applied at the next SYNC

    def _latch_rpdo(self, data: bytes) -> None:
        _, layout, fields = self._rpdo_layout
        if len(data) != layout.size:
            return  # a malformed RPDO is ignored, as a drive does
        for index, value in zip(fields, layout.unpack(data), strict=True):
            if index == 0x6040:
                self._apply_controlword(value)
            elif index == 0x607A:
                self.target = value
            elif index == 0x6060 and value not in self.refused_modes:
                self.mode = value
        self._rpdo_data = None

    def _send_tpdo(self) -> None:
        if self.drop_tpdo_probability and self._rng.random() < self.drop_tpdo_probability:
            self.dropped_tpdos += 1
            return
        msg = self._tpdo_message
        msg.data = self._tpdo_layout[1].pack(*[value(self) for value in self._tpdo_values])
        network = self.network
        with network.send_lock:
            network.bus.send(msg)
