"""The run's CAN log: each frame packed into a batch as the loop sends it (`FRAME`), and
``can.log`` written from the packed frames in candump's ``-L`` format."""

from __future__ import annotations

import struct
from pathlib import Path

import can

__all__ = ["FRAME", "CandumpLog", "frame_flags"]


# a CAN frame in a batch: stamp, identifier, flags (extended, remote, error, received),
# length, 8 data bytes (a record of packed frames pickles in no time; tuples would not)
FRAME = struct.Struct("<dIBB8s")
_EXTENDED, _REMOTE, _ERROR, _RX = 1, 2, 4, 8  # as `frame_flags` makes them
_ERROR_CLASS = 0x20000080  # candump's error frame: CAN_ERR_FLAG | CAN_ERR_BUSERROR


def frame_flags(msg: can.Message) -> int:
    """A frame's kind, as `FRAME` packs it (the bits of `_EXTENDED`, `_REMOTE`, `_ERROR`,
    `_RX`)."""
    return (msg.is_extended_id | msg.is_remote_frame << 1 | msg.is_error_frame << 2
            | msg.is_rx << 3)


class CandumpLog:
    """``can.log`` in candump's ``-L`` format, as python-can's ``.log`` writer has it (and
    its reader reads), written from the packed frames of a batch: a `can.Message` made for
    each of them and formatted one by one was a third of the writer's time.

    ``(stamp) channel ID#DATA R|T`` (``T`` sent by the recording side, ``R`` received), the
    identifier in three hex digits, eight when extended; ``ID#R`` for a remote frame; an
    error frame as candump's error class ``20000080#DATA``, without a direction. As
    python-can does, a stamp earlier than the first frame's is written as the first's, and
    a channel that is a number is named ``canN``."""

    def __init__(self, path: Path, default_channel: str = "vcan0") -> None:
        self._file = open(path, "w", encoding="ascii")  # noqa: SIM115 - kept for the run
        self._default = default_channel
        self._first: float | None = None

    def write(self, packed: bytes, channel: str | int | None) -> None:
        """The frames `FRAME`-packed in ``packed``, all on ``channel``."""
        name = self._default if channel is None else channel
        if isinstance(name, int) or name.isdigit():
            name = f"can{name}"
        lines = []
        for ts, cid, flags, dlc, data in FRAME.iter_unpack(packed):
            if self._first is None:
                self._first = ts
            stamp = ts if ts >= self._first else self._first
            if flags & _ERROR:
                head, end = f"{_ERROR_CLASS:08X}", "\n"
            else:
                head = f"{cid:08X}" if flags & _EXTENDED else f"{cid:03X}"
                end = " R\n" if flags & _RX else " T\n"
            body = "R" if flags & _REMOTE else data[:min(dlc, 8)].hex().upper()
            lines.append(f"({stamp:f}) {name} {head}#{body}{end}")
        self._file.write("".join(lines))

    def close(self) -> None:
        self._file.close()
