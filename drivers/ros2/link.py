"""The loop's side of the ROS 2 peer (`peer`): `Ros2Link` takes the run's telemetry calls
(the recorder's: ``cycle``, ``supervisors``, ``estimate``, ``image_jpeg``) and hands them to
the peer's process, and `Ros2Teleop` turns the master's commands the peer forwards into
teleop samples, through the same `CommandGate` as the UDP path.

The telemetry goes in batches, one packet every `BATCH_S` at most: a packet sent costs
the loop a system call, 30 to 80 µs on this project's machine when the loop has just woken
from its sleep (measured), against a microsecond to add a record to the batch; so a ROS
subscriber gets the joint states at the control rate, two or three at a time. Nothing here
waits on the peer: a batch that does not fit in the socket's buffer (the peer is behind, or
gone) is dropped and its records counted (``dropped``); the commands are drained
without blocking, at most ``max_per_poll`` a poll (more is a flood, dropped and counted).
A peer that failed is reported by `check` and in ``error``; the loop goes on without it.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import socket
import time
from collections import Counter

import numpy as np

from ..teleop.base import TeleopError, TeleopSample, TeleopSource
from ..teleop.gate import CommandGate
from .peer import Ros2Settings, serve

__all__ = ["Ros2Error", "Ros2Link", "Ros2Teleop"]

READY_TIMEOUT_S = 30.0
BATCH_S = 0.01  # a batch of records is sent when it is this old
SEND_BUFFER = 4 << 20  # bytes the loop may be ahead of the peer by (images are ~50 kB)
_PICKLE = pickle.HIGHEST_PROTOCOL


class Ros2Error(TeleopError):
    """The ROS 2 peer could not be started (bad input or a missing DDS library)."""


class Ros2Link:
    def __init__(self, names: list[str], joints: tuple[str, ...], settings: Ros2Settings,
                 start_ns: int, sim: bool = False) -> None:
        self.names, self.settings, self.start_ns = list(names), settings, int(start_ns)
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        ctx = mp.get_context("spawn")  # the run has threads: no fork under them
        self._process = ctx.Process(
            target=serve, name="endoservo-ros2", daemon=True,
            args=(theirs, settings, self.names, [f"{n}/{j}" for n in names for j in joints],
                  sim))
        self._process.start()
        theirs.close()
        self._sock = ours
        self.counters: Counter = Counter(sent=0, dropped=0, flood=0)
        self.error: str | None = None
        self.topics: list[str] = []
        self._last_state: list[str | None] = [None] * len(self.names)
        self._cycle = 0
        self._batch: list[tuple] = []
        self._batch_since = 0.0
        self._wait_ready()
        ours.setblocking(False)

    def _wait_ready(self) -> None:
        self._sock.settimeout(READY_TIMEOUT_S)
        try:
            item = pickle.loads(self._sock.recv(1 << 16))
        except (TimeoutError, EOFError, pickle.UnpicklingError, OSError) as exc:
            self.close()
            raise Ros2Error(f"the ROS 2 peer did not start ({type(exc).__name__})") from None
        if item[0] != "ready":
            self.close()
            raise Ros2Error(f"the ROS 2 peer could not start: {item[1]}")
        self.topics = item[1]["topics"]

    # -- the recorder's calls (the loop's thread) --------------------------------------------
    def _put(self, item: tuple) -> None:
        now = time.monotonic()
        if not self._batch:
            self._batch_since = now
        self._batch.append(item)
        if now - self._batch_since >= BATCH_S:
            self.flush()

    def flush(self) -> None:
        """Send the batch now."""
        batch, self._batch = self._batch, []
        if not batch:
            return
        try:
            self._sock.send(pickle.dumps(batch, _PICKLE))
            self.counters["sent"] += len(batch)
        except BlockingIOError:
            self.counters["dropped"] += len(batch)
        except OSError:
            self.counters["dropped"] += len(batch)
            self.check()

    def _ns(self, t_s: float) -> int:
        return self.start_ns + int(round(t_s * 1e9))

    def cycle(self, t_s: float, demand: np.ndarray, actual: np.ndarray, targets: list,
              true_tips: list | None = None) -> None:
        k, self._cycle = self._cycle, self._cycle + 1
        if k % self.settings.joints_every:
            return
        self._put(("cycle", self._ns(t_s), np.ravel(demand).tolist(),
                   np.ravel(actual).tolist(),
                   None if true_tips is None else [np.ravel(p).tolist() for p in true_tips]))

    def supervisors(self, t_s: float, supervisors) -> None:
        for i, sup in enumerate(supervisors):
            state = sup.state.value
            if state != self._last_state[i]:
                self._last_state[i] = state
                self._put(("state", i, state))

    def event(self, t_s: float, level: str, name: str, text: str) -> None:
        """(The run's log lines go to its recording, not to ROS.)"""

    def estimate(self, t_s: float, i: int, e, q_prior=None, pixels=None, sigma_px=None,
                 frame: int = -1) -> None:
        if not e.valid:
            return
        self._put(("estimate", i, self._ns(float(e.time_s)), np.ravel(e.p_cam_tip).tolist(),
                   np.ravel(e.cov_tip).tolist()))

    def image_jpeg(self, t_s: float, jpeg: bytes, annotated: bool = False) -> None:
        if not annotated and self.settings.images:
            self._put(("image", self._ns(t_s), bytes(jpeg)))

    # -- the commands (the loop's thread) ----------------------------------------------------
    def commands(self, most: int) -> list[tuple]:
        """What the peer forwarded since the last call, at most ``most`` (the rest is read
        and counted as a flood)."""
        out: list[tuple] = []
        while True:
            try:
                data = self._sock.recv(1 << 16)
            except BlockingIOError:
                return out
            except OSError:
                self.check()
                return out
            if not data:
                self.check()
                return out
            if len(out) >= most:
                self.counters["flood"] += 1
                continue
            item = pickle.loads(data)
            if item[0] == "error":
                self.error = item[1]
                continue
            out.append(item)

    def check(self) -> str | None:
        """Why the peer is not there any more, or None."""
        if self.error is None and not self._process.is_alive():
            self.error = f"the ROS 2 peer exited ({self._process.exitcode})"
        return self.error

    def close(self) -> None:
        if self._sock.fileno() >= 0:
            self.flush()
            self._sock.close()
        self._process.join(timeout=5)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=5)

    def __enter__(self) -> Ros2Link:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Ros2Teleop(TeleopSource):
    """The master's ``/NAME/tip_command`` (a target), ``/NAME/tip_velocity`` and
    ``/NAME/enable`` (the deadman, held from its last message; false until heard), through
    the UDP path's `CommandGate`: the same clamps, order and counters. A command is ordered
    by its header's stamp; an unstamped one (0) by its arrival."""

    def __init__(self, link: Ros2Link, workspace: dict[str, tuple[np.ndarray, np.ndarray]],
                 max_per_poll: int = 64) -> None:
        self.link = link
        self._gate = CommandGate(workspace)
        self.counters: Counter = self._gate.counters
        self.max_per_poll = max_per_poll

    def poll(self, t: float) -> dict[str, TeleopSample]:
        for item in self.link.commands(self.max_per_poll):
            kind, name = item[0], item[1]
            if kind == "enable":
                self._gate.enable(name, item[2])
                continue
            stamp, vector = item[2], np.array(item[3], float)
            seq = stamp if stamp > 0 else self._gate.last_seq(name) + 1
            self._gate.offer(t, name, seq, self._gate.deadman.get(name, False), vector,
                             velocity=kind == "velocity")
        self.counters["flood"] = self.link.counters["flood"]
        return dict(self._gate.last)

    def close(self) -> None:
        """(The link is the caller's to close.)"""

