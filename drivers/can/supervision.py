"""Supervision that canopen does not give: CAN error frames, bus state, interface failure.

canopen's message listener drops error frames and remote frames, so a python-can listener
of our own sits beside it on the same notifier and records what the bus says about itself.
EMCY codes are decoded with canopen's `EmcyError` table plus the CiA 402 codes drives send
most.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import can
from canopen.emcy import EmcyError

from .cia402 import MODE_CSP, State
from .config import CanSettings
from .errors import FaultKind

# SocketCAN error classes in the error frame's identifier (linux/can/error.h)
CAN_ERR_BUSOFF = 0x40
CAN_ERR_CRTL = 0x04
_ERROR_CLASSES = {0x01: "TX timeout", 0x02: "arbitration lost", 0x04: "controller problem",
                  0x08: "protocol violation", 0x10: "transceiver status", 0x20: "no ACK",
                  0x40: "bus off", 0x80: "bus error", 0x100: "controller restarted"}

_EMCY_CODES = {0x2310: "continuous over-current", 0x3210: "DC link over-voltage",
               0x3220: "DC link under-voltage", 0x4310: "drive over-temperature",
               0x5530: "EEPROM fault", 0x7121: "motor blocked", 0x7305: "incremental sensor 1",
               0x8130: "heartbeat / life guard error", 0x8611: "following error",
               0x8612: "reference limit", 0xFF00: "device specific"}


def describe_emcy(code: int, register: int) -> str:
    """``0x8611 following error (Monitoring), error register 0x01``."""
    specific = _EMCY_CODES.get(code)
    general = EmcyError(code, register, b"", 0.0).get_desc()
    name = f"{specific} ({general})" if specific and general else specific or general or "?"
    return f"EMCY 0x{code:04X} {name}, error register 0x{register:02X}"


def describe_error_frame(msg: can.Message) -> tuple[bool, str]:
    """(bus off?, text) for an error frame."""
    classes = [text for bit, text in _ERROR_CLASSES.items() if msg.arbitration_id & bit]
    detail = ", ".join(classes) or "unspecified"
    return bool(msg.arbitration_id & CAN_ERR_BUSOFF), f"error frame: {detail}"


# An interface that fails fails again at once: python-can's notifier calls `recv` again
# after a handled error, and a dead remote server answers each call at once with the same
# error. Each failure after the first waits this long in the notifier's thread, so a dead bus
# costs no CPU, and is reported at most once per FAILURE_REPORT_S.
FAILURE_PAUSE_S = 0.05
FAILURE_REPORT_S = 1.0


_FAULT_STATES = frozenset((State.FAULT, State.FAULT_REACTION_ACTIVE))


def check_drive(d, settings: CanSettings, now: float, started: bool, heartbeat: bool,
                fault: Callable[..., None]) -> None:
    """One drive's feedback this cycle (``d``: the group's state of it): its TPDO missing
    for `max_missed_feedback` cycles, a fault state, a mode other than CSP, a heartbeat
    older than the timeout; each through ``fault(kind, node, detail)``."""
    n = d.node_id
    if d.received:
        d.missed_run = 0
    elif d.tpdo is not None:
        d.missed_run += 1
        d.missed_total += 1
        if d.missed_run >= settings.max_missed_feedback:
            fault(FaultKind.FEEDBACK_MISSING, n,
                  f"{d.missed_run} cycles in a row without TPDO 0x{d.tpdo[0]:03X}")
    state = d.state
    if state in _FAULT_STATES:
        fault(FaultKind.DRIVE_FAULT, n, f"statusword 0x{d.statusword:04X} ({state.label})")
    if started and d.mode != MODE_CSP and d.ever_received:
        fault(FaultKind.MODE_CHANGED, n, f"mode display {d.mode}")
    if heartbeat:
        last = d.last_heartbeat_s
        if last != last:  # NaN: supervision starts with the first cycle
            d.last_heartbeat_s = now
        elif (now - last) * 1000.0 > settings.heartbeat_timeout_ms:
            fault(FaultKind.HEARTBEAT_LOST, n, f"no heartbeat for {(now - last) * 1000:.0f} ms")


class BusWatcher(can.Listener):
    """Collects error frames and interface failures from the notifier thread. The first
    failure is an event at once; those after it are counted (``interface_failures``) and
    reported as one event per `FAILURE_REPORT_S`, each pausing the thread that hit it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: list[tuple[str, str]] = []
        self.error_frames = 0
        self.interface_failures = 0
        self._unreported = 0
        self._reported_at = -math.inf

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            bus_off, text = describe_error_frame(msg)
            with self._lock:
                self.error_frames += 1
                self._events.append(("bus_off" if bus_off else "error", text))

    def frame(self, msg: can.Message, channel) -> None:
        """A frame read where it was sent (the simulation's direct bus): it is only read."""
        self.on_message_received(msg)

    def on_error(self, exc: Exception) -> None:
        now = time.monotonic()
        with self._lock:
            self.interface_failures += 1
            first = self.interface_failures == 1
            if first or now - self._reported_at >= FAILURE_REPORT_S:
                more = f" ({self._unreported} more since the last report)" \
                    if self._unreported else ""
                self._events.append(("failed", f"{type(exc).__name__}: {exc}{more}"))
                self._reported_at, self._unreported = now, 0
            else:
                self._unreported += 1
        if not first:
            time.sleep(FAILURE_PAUSE_S)

    def drain(self) -> list[tuple[str, str]]:
        if not self._events:  # the usual cycle: nothing to take (one read, no lock)
            return []
        with self._lock:
            events, self._events = self._events, []
        return events
