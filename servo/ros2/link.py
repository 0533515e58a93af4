"""The loop's side of the ROS 2 peer (`peer`): `Ros2Link` starts the peer's process, hands
it the run's telemetry and takes the master's commands it forwards; `Ros2Teleop` turns those
into teleop samples, through the same `CommandGate` as the UDP path.

The telemetry costs the loop nothing of its own: the peer is given the batches the run's
recording already makes (`RunRecording.share`: its sender thread sends each pickled batch to
the writer's process and, as it is, to the peer's), so the cycle adds a record to one batch
whoever reads it. (A packet of its own, a cycle, cost the loop 30 to 80 µs on this
project's machine: the system call just after the loop's sleep; a link-side batch and
copies into shared memory, 40 and 50 µs median in ``bench servo``: the cold code after the
sleep.) The batches then come every `recording.SHARED_BATCH_PERIOD_S`, so a ROS subscriber
gets the joint states at the control rate, a few at a time.

Nothing here waits on the peer: a batch that does not fit in the socket's buffer (the peer
is behind, or gone) is dropped and its records counted (``dropped``); the commands are
drained without blocking, at most ``max_per_poll`` a poll (more is a flood, dropped and
counted). A peer that failed is reported by `check` and in ``error``; the loop goes on
without it.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import socket
from collections import Counter

import numpy as np

from drivers.teleop.base import TeleopError, TeleopSample, TeleopSource
from drivers.teleop.gate import CommandGate

from .peer import Ros2Settings, serve

__all__ = ["Ros2Error", "Ros2Link", "Ros2Teleop"]

READY_TIMEOUT_S = 30.0
SEND_BUFFER = 4 << 20  # bytes the run may be ahead of the peer by (a batch is ~10-60 kB)
_PICKLE = pickle.HIGHEST_PROTOCOL


class Ros2Error(TeleopError):
    """The ROS 2 peer could not be started (bad input or a missing DDS library)."""


class Ros2Link:
    """The peer's process, for instruments ``names`` with joints ``joints`` and channel exits
    ``exits`` (name: ``T_cam_exit``, published on ``/tf_static``); `attach` gives it a
    recording's telemetry."""

    def __init__(self, names: list[str], joints: tuple[str, ...], settings: Ros2Settings,
                 sim: bool = False, exits: dict[str, list] | None = None) -> None:
        self.names, self.settings = list(names), settings
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        ctx = mp.get_context("spawn")  # the run has threads: no fork under them
        self._process = ctx.Process(
            target=serve, name="endoservo-ros2", daemon=True,
            args=(theirs, settings, self.names, [f"{n}/{j}" for n in names for j in joints],
                  sim, exits))
        self._process.start()
        theirs.close()
        self._sock = ours
        self.counters: Counter = Counter(sent=0, dropped=0, flood=0)
        self.error: str | None = None
        self.topics: list[str] = []
        self._closed = False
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

    def attach(self, recording) -> None:
        """Publish ``recording``'s telemetry (a `RunRecording`), stamped on its clock."""
        self._sock.send(pickle.dumps(("start", recording.start_ns), _PICKLE))
        recording.share(self.feed)

    def feed(self, batch: bytes, records: int) -> None:
        """One pickled batch of the recording's (its sender thread's call)."""
        try:
            self._sock.send(batch)
            self.counters["sent"] += records
        except OSError:  # full (the peer is behind), too big, or the peer is gone
            self.counters["dropped"] += records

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
        if self.error is None and not self._closed and not self._process.is_alive():
            self.error = f"the ROS 2 peer exited ({self._process.exitcode})"
        return self.error

    def close(self) -> None:
        """(After the recording's close: its last batches are the peer's too.)"""
        self._closed = True
        if self._sock.fileno() >= 0:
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

