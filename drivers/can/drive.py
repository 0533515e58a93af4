"""CiA 402 drives in cyclic synchronous position, over canopen, as one group per bus.

Start-up (`DriveGroup.start`): NMT pre-operational; per node, by SDO: device type and CSP
support checked, heartbeat producer time, RPDO1 = (controlword, target position) and TPDO1 =
(statusword, position actual, mode display), both synchronous (transmission type 1), mode 8
written and its display read back; NMT operational; then the 402 sequence to OPERATION
ENABLED, one hop per cycle with the target held at the actual position.

Each cycle (`DriveGroup.cycle`): one RPDO per drive, one SYNC, then the SYNC-driven TPDOs.
A real-time loop splits it (`send`, then `collect` at its next cycle): the drives answer
while the loop sleeps, the same feedback the next cycle would have used, without the round
trip in the cycle's time.

canopen's traps, and what is done instead:

- `BaseNode402.op_mode` logs a refused mode and returns: the mode display is read back
  and a refusal raises `DriveSetupError`;
- its state helpers wait for TPDOs on the wall clock and never send SYNC, which deadlocks a
  SYNC-clocked drive and breaks with event-driven TPDOs: the 402 sequence here runs cycle by
  cycle on the SYNC-driven TPDO;
- `setup_pdos` asserts on the NMT state: the NMT state is commanded and checked here, and
  PDOs are written with `PdoMap.save` only in PRE-OPERATIONAL;
- per-cycle encoding goes through a precompiled `struct` per PDO, not per-variable objects.

A fault (EMCY, drive FAULT, lost heartbeat, missing TPDOs, error frame, bus failure) is a
`DriveFault` in the feedback; from the next cycle on every drive gets a quick stop with its
target held, and nothing moves until `reset_faults`. `close` quick-stops and disables; the
context manager calls it on every exit path.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

import can
import canopen
import numpy as np
from canopen.profiles.p402 import BaseNode402

from . import cia402
from .bus import add_listener
from .cia402 import MODE_CSP, State
from .config import CanSettings, DriveSpec
from .errors import CanError, DriveFault, DriveSetupError, FaultKind, SetpointRefused
from .feedback import Feedback, NodeState
from .protocols import TimesPeers
from .setup import configure, load_od
from .supervision import BusWatcher, check_drive, describe_emcy

log = logging.getLogger(__name__)

_ENABLE_OPERATION = cia402.Command.ENABLE_OPERATION.value

# what `BusWatcher.drain` reports, as faults
_WATCHED = {"bus_off": FaultKind.BUS_OFF, "error": FaultKind.BUS_ERROR,
            "failed": FaultKind.BUS_FAILED}


class DriveGroup:
    """All CiA 402 drives on one canopen network, cycled together."""

    def __init__(self, network: canopen.Network, specs: Sequence[DriveSpec],
                 settings: CanSettings, clock: Callable[[], float] | None = None) -> None:
        if network.bus is None:
            raise CanError("the canopen network must be connected before the drives")
        self.network = network
        self.settings = settings
        self._lock = threading.Lock()
        self._all_in = threading.Event()
        self._cycle = 0
        self._clock = clock or (lambda: self._cycle * settings.period_s)
        self.drives: list[NodeState] = []
        self.faults: list[DriveFault] = []
        self.faulted = False
        self._emcy: list[tuple[NodeState, int, int]] = []
        self._reported: set[tuple[FaultKind, int]] = set()
        self._started = False
        self._decode_s = 0.0
        self._waiting = 0  # TPDOs still to come in this cycle
        self.last_cost_s = math.nan  # controller time of the last cycle, without the wait
        # from the last SYNC sent to its last TPDO in (NaN while one is missing)
        self.round_trip_s = math.nan
        self._pending = False  # a SYNC sent, its feedback not collected
        self._sync_sent = 0.0  # perf_counter at that SYNC
        self._send_cost_s = 0.0
        self.send_failures = 0  # cycles whose frames the bus refused
        self._send_error: str | None = None  # this cycle's, for supervision
        self._bus_checked: object = None  # the bus last checked for `TimesPeers`
        self._times_peers = False
        self._sync = can.Message(arbitration_id=0x80, is_extended_id=False, data=b"")
        self.watcher = BusWatcher()
        add_listener(network, self.watcher)
        ids = [s.node_id for s in specs]
        if len(set(ids)) != len(ids):
            raise CanError(f"node ids {ids} are not unique")
        for spec in specs:
            node = BaseNode402(spec.node_id, load_od(settings, spec))
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = settings.sdo_timeout_s
            drive = NodeState(spec, node)
            node.emcy.add_callback(lambda err, d=drive: self._on_emcy(d, err))
            node.nmt.add_heartbeat_callback(lambda state, d=drive: self._on_heartbeat(d))
            self.drives.append(drive)
        # the joint ranges as plain pairs, for the per-cycle setpoint check
        self._ranges = [(d.spec.lower, d.spec.upper) for d in self.drives]

    # -- start-up ------------------------------------------------------------------------
    def start(self) -> Feedback:
        """Configure every drive, then enable them all; nothing is enabled on failure."""
        for d in self.drives:
            d.node.nmt.state = "PRE-OPERATIONAL"
        for d in self.drives:
            configure(self.network, d, self.settings,
                      lambda cid, data, ts, d=d: self._on_tpdo(d, data))
        for d in self.drives:
            d.node.nmt.state = "OPERATIONAL"
        self._started = True
        try:
            return self.enable()
        except BaseException:
            self.close()
            raise

    def enable(self) -> Feedback:
        """Bring every drive to OPERATION ENABLED, targets held at the actual positions.

        Also the way out of a fault: a FAULT gets a fresh rising edge of the fault-reset bit.
        """
        self.faulted = False
        # a drive standing in FAULT is what this resets, not a new fault
        self._reported = {(FaultKind.DRIVE_FAULT, d.spec.node_id) for d in self.drives}
        fb = self._exchange(hold=True)
        for _ in range(self.settings.enable_timeout_cycles):
            if self.faulted:
                self._disable_all()
                raise DriveSetupError("fault while enabling: " + "; ".join(
                    str(f) for f in self.faults))
            pending = [d for d in self.drives if d.state is not State.OPERATION_ENABLED]
            if not pending and all(d.mode == MODE_CSP for d in self.drives):
                self._reported.clear()
                return fb
            for d in pending:
                state = d.state
                if state is None or state in (State.FAULT_REACTION_ACTIVE,
                                              State.NOT_READY_TO_SWITCH_ON):
                    continue  # wait: automatic transitions
                hop = cia402.path_to(state, State.OPERATION_ENABLED)[0][1]
                if hop & cia402.CW_FAULT_RESET and d.controlword & cia402.CW_FAULT_RESET:
                    hop = 0  # the reset acts on a rising edge: release the bit first
                d.controlword = hop
            fb = self._exchange(hold=True)
        stuck = [f"{d.spec.label} in {d.state.label if d.state else 'no feedback'}"
                 for d in self.drives if d.state is not State.OPERATION_ENABLED]
        self._disable_all()
        raise DriveSetupError(f"drives not enabled within {self.settings.enable_timeout_cycles}"
                              f" cycles: {'; '.join(stuck)}")

    def reset_faults(self) -> Feedback:
        """Operator reset: clear the group's fault, re-enable (targets at actual)."""
        self.faults.clear()
        return self.enable()

    # -- cyclic ------------------------------------------------------------------------
    def check_setpoints(self, targets: Sequence[float]) -> None:
        """Raise `SetpointRefused` for a target outside its joint range or not finite."""
        if len(targets) != len(self.drives):
            raise SetpointRefused(f"{len(targets)} setpoints for {len(self.drives)} drives")
        for (lower, upper), value in zip(self._ranges, targets, strict=True):
            if not lower <= value <= upper:  # NaN fails too; an infinite one lies outside
                self._refuse(targets)

    def _refuse(self, targets: Sequence[float]) -> None:
        for d, value in zip(self.drives, targets, strict=True):
            s = d.spec
            if not (math.isfinite(value) and s.lower <= value <= s.upper):
                raise SetpointRefused(f"{s.label}: setpoint {float(value)!r} outside the joint "
                                      f"range [{s.lower:g}, {s.upper:g}]; nothing sent")

    def cycle(self, targets: Sequence[float] | np.ndarray) -> Feedback:
        """Send each drive its target (joint units), one SYNC, and collect the feedback:
        `send` then `collect`.

        Targets are checked against the joint ranges before anything is sent. In fault the
        targets are ignored: every drive is quick-stopped with its target held.
        """
        self.send(targets)
        return self.collect()

    def send(self, targets: Sequence[float] | np.ndarray) -> None:
        """The first half of `cycle`: the targets and the SYNC sent, not waited on. The
        TPDOs that SYNC asks for come in while the caller does something else (a real-time
        loop: its sleep to the next deadline); `collect` takes them."""
        # plain floats: numpy scalars make every comparison and conversion below slower
        targets = targets.tolist() if isinstance(targets, np.ndarray) else list(targets)
        self.check_setpoints(targets)
        if not self.faulted:
            for d, value in zip(self.drives, targets, strict=True):
                d.target = d.spec.to_counts(value)
        self._send(hold=False)

    @property
    def pending(self) -> bool:
        """A SYNC was sent whose feedback is not collected yet."""
        return self._pending

    def _exchange(self, hold: bool) -> Feedback:
        """One RPDO per drive, SYNC, wait for the TPDOs, supervise."""
        self._send(hold)
        return self.collect()

    def _send(self, hold: bool) -> None:
        """One RPDO per drive and the SYNC. A SYNC still uncollected is collected first:
        every SYNC's feedback is supervised."""
        if self._pending:
            self.collect()
        t_start = self._sync_sent = time.perf_counter()
        with self._lock:
            for d in self.drives:
                d.received = False
            self._waiting = len(self.drives)
            self._all_in.clear()
            self._decode_s = 0.0
            self.round_trip_s = math.nan
        peer_s = 0.0
        try:
            bus = self.network.bus
            if bus is None:
                raise RuntimeError("not connected to a CAN bus")
            # a bus that runs its peers inside send (the simulation's direct bus) says how
            # long they took: their work, not this client's (the check once per bus)
            if bus is not self._bus_checked:
                self._bus_checked, self._times_peers = bus, isinstance(bus, TimesPeers)
            peer0 = bus.peer_s if self._times_peers else None
            # one message object per PDO, refilled each cycle: the bus copies what it sends
            with self.network.send_lock:
                for d in self.drives:
                    if d.rpdo is None:
                        continue
                    if self.faulted:
                        d.controlword = cia402.Command.QUICK_STOP.value
                        d.target = d.position
                    elif hold:
                        d.target = d.position
                    elif d.state is State.OPERATION_ENABLED:
                        d.controlword = _ENABLE_OPERATION
                    msg = d.rpdo_message
                    msg.data = d.rpdo[1].pack(d.controlword, d.target)
                    bus.send(msg)
                self._sync_sent = time.perf_counter()
                bus.send(self._sync)
            if peer0 is not None:
                peer_s = bus.peer_s - peer0
        except (can.CanError, OSError, RuntimeError) as exc:
            # a fault once (`_bus_faults`); a bus that stays dead fails every cycle after
            # it: counted
            self.send_failures += 1
            self._send_error = self._send_error or f"send failed: {exc}"
        self._pending = True
        self._send_cost_s = time.perf_counter() - t_start - peer_s

    def collect(self) -> Feedback:
        """The second half of `cycle`: wait for the last SYNC's TPDOs, up to the feedback
        timeout counted from the SYNC (already over when they came during the caller's own
        wait), then supervise: the feedback, with this cycle's new faults."""
        waited = time.perf_counter() - self._sync_sent
        self._all_in.wait(max(0.0, self.settings.feedback_timeout_ms / 1000.0 - waited))
        t_back = time.perf_counter()
        self._pending = False
        self._cycle += 1
        now = self._clock()
        faults = self._supervise(now)
        fb = self._feedback(now, faults)
        # the feedback's decoding happened in the peers' time on a direct bus, in the wait
        # on a threaded one: added either way
        self.last_cost_s = self._send_cost_s + (time.perf_counter() - t_back) + self._decode_s
        return fb

    def _on_tpdo(self, d: NodeState, data: bytes) -> None:
        t0 = time.perf_counter()
        if d.tpdo is None or len(data) != d.tpdo[1].size:
            return
        statusword, position, mode = d.tpdo[1].unpack(data)
        state = cia402.state_of(statusword)
        with self._lock:
            d.statusword, d.position, d.mode, d.state = statusword, position, mode, state
            if not d.received:
                d.received = d.ever_received = True
                self._waiting -= 1
                if self._waiting == 0:
                    self.round_trip_s = t0 - self._sync_sent
                    self._all_in.set()
            self._decode_s += time.perf_counter() - t0

    def _on_heartbeat(self, d: NodeState) -> None:
        d.last_heartbeat_s = self._clock()

    def _on_emcy(self, d: NodeState, err) -> None:
        if err.code != 0:  # 0x0000 is "error reset"
            with self._lock:
                self._emcy.append((d, err.code, err.register))

    def _bus_faults(self, fault: Callable[..., None]) -> None:
        """The bus's and the drives' own reports: EMCYs, error frames, a receive thread
        that died, an interface in error."""
        emcy = []
        if self._emcy:  # one read without the lock; one arriving now is taken next cycle
            with self._lock:
                emcy, self._emcy = self._emcy, []
        for d, code, register in emcy:
            fault(FaultKind.EMCY, d.spec.node_id, describe_emcy(code, register), once=False)
        for kind, text in self.watcher.drain():
            fault(_WATCHED[kind], 0, text, once=False)
        if self._send_error is not None:
            fault(FaultKind.BUS_FAILED, 0, self._send_error)
            self._send_error = None
        if (FaultKind.BUS_FAILED, 0) not in self._reported:  # (canopen logs each check)
            try:
                self.network.check()
            except Exception as exc:  # the notifier hit an error: the bus is gone
                fault(FaultKind.BUS_FAILED, 0, f"receive failed: {exc}")
        bus_state = getattr(self.network.bus, "state", can.BusState.ACTIVE)
        if bus_state is can.BusState.ERROR:
            fault(FaultKind.BUS_OFF, 0, "interface reports bus state ERROR")

    def _supervise(self, now: float) -> list[DriveFault]:
        new: list[DriveFault] = []
        s = self.settings

        def fault(kind: FaultKind, node: int, detail: str, once: bool = True) -> None:
            if once and (kind, node) in self._reported:
                return
            self._reported.add((kind, node))
            new.append(DriveFault(kind, node, now, detail))

        self._bus_faults(fault)
        started = self._started
        heartbeat = started and s.heartbeat_period_ms > 0
        for d in self.drives:
            check_drive(d, self.settings, now, started, heartbeat, fault)
        if new:
            for f in new:
                log.error("FAULT %s", f)
            self.faults.extend(new)
            self.faulted = True
        return new

    def _feedback(self, now: float, faults: list[DriveFault]) -> Feedback:
        with self._lock:
            drives = self.drives
            positions = np.array([d.position / d.counts_per_unit for d in drives])
            fresh = np.array([d.received for d in drives])
            states = tuple([d.state for d in drives])
        return Feedback(cycle=self._cycle, time_s=now, positions=positions, states=states,
                        fresh=fresh, faults=tuple(faults), faulted=self.faulted)

    # -- stopping ----------------------------------------------------------------------
    def quick_stop(self, max_cycles: int = 250) -> None:
        """Quick stop every drive and wait (in cycles) until they stand still; gives up
        after `max_missed_feedback` cycles without any feedback (the drives' heartbeat
        watchdogs are then what stops them)."""
        previous = [d.position for d in self.drives]
        silent = 0
        for _ in range(max_cycles):
            for d in self.drives:
                d.controlword = cia402.Command.QUICK_STOP.value
            fb = self.send_controlwords([d.controlword for d in self.drives])
            silent = 0 if fb.fresh.any() else silent + 1
            if silent >= self.settings.max_missed_feedback:
                log.error("quick stop unconfirmed: no feedback for %d cycles", silent)
                return
            # a drive silent for a run of cycles is past confirming anything
            live = [(d, p) for d, p in zip(self.drives, previous, strict=True)
                    if d.missed_run < self.settings.max_missed_feedback]
            if all(abs(d.position - p) <= 1 and d.state is not State.OPERATION_ENABLED
                   for d, p in live):
                return
            previous = [d.position for d in self.drives]

    def send_controlwords(self, controlwords: Sequence[int]) -> Feedback:
        """One cycle with these controlwords and every target held at its actual position
        (diagnostics, and the stop sequences)."""
        for d, cw in zip(self.drives, controlwords, strict=True):
            d.controlword = cw
        was_faulted, self.faulted = self.faulted, False  # send these words, not the stop
        try:
            return self._exchange(hold=True)
        finally:
            self.faulted = self.faulted or was_faulted

    def _disable_all(self) -> None:
        for _ in range(3):
            self.send_controlwords([cia402.Command.DISABLE_VOLTAGE.value] * len(self.drives))

    def close(self) -> None:
        """Quick stop, disable voltage, NMT pre-operational. Never raises."""
        if not self._started:
            return
        self._started = False
        try:
            self.quick_stop()
            self._disable_all()
            for d in self.drives:
                d.node.nmt.state = "PRE-OPERATIONAL"
        except Exception as exc:  # the bus may be what failed; the drives' own watchdogs
            log.error("drive shutdown incomplete: %s", exc)  # (heartbeat) take over

    def __enter__(self) -> DriveGroup:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- lookups -------------------------------------------------------------------------
    def index_of(self, instrument: str, joint) -> int:
        for i, d in enumerate(self.drives):
            if d.spec.instrument == instrument and d.spec.joint is joint:
                return i
        raise KeyError(f"no drive for {instrument} {joint}")

    @property
    def missed_feedback(self) -> int:
        return sum(d.missed_total for d in self.drives)
