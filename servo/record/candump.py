"""The run's CAN log: each frame packed into a batch as the loop sends it (`FRAME`), and
the log written from the packed frames by python-can's writer (`FrameLog`)."""

from __future__ import annotations

import struct
from pathlib import Path

import can

__all__ = ["CAN_LOG_FORMATS", "FRAME", "FrameLog", "can_log_problem", "frame_flags"]

# python-can's writers by extension (`can.Logger`), those that need nothing more installed
CAN_LOG_FORMATS = {".log": "candump -L", ".asc": "Vector ASC", ".blf": "Vector BLF",
                   ".csv": "python-can CSV", ".trc": "PEAK TRC", ".txt": "plain text"}


# a CAN frame in a batch: stamp, identifier, flags (extended, remote, error, received),
# length, 8 data bytes (a record of packed frames pickles in no time; tuples would not)
FRAME = struct.Struct("<dIBB8s")
_EXTENDED, _REMOTE, _ERROR, _RX = 1, 2, 4, 8  # as `frame_flags` makes them


def frame_flags(msg: can.Message) -> int:
    """A frame's kind, as `FRAME` packs it (the bits of `_EXTENDED`, `_REMOTE`, `_ERROR`,
    `_RX`)."""
    return (msg.is_extended_id | msg.is_remote_frame << 1 | msg.is_error_frame << 2
            | msg.is_rx << 3)


def can_log_problem(name: str) -> str | None:
    """Why ``name`` is not a CAN log's file name in a run's folder, or None."""
    path = Path(name)
    if path.name != name or name in ("", ".", ".."):
        return "a file name in the output folder, no folders"
    if path.suffix.lower() not in CAN_LOG_FORMATS:
        return ("its extension picks python-can's writer: one of "
                + ", ".join(f"{k} ({v})" for k, v in CAN_LOG_FORMATS.items()))
    return None


class FrameLog:
    """The run's CAN log, written by python-can's own writer for the file's extension
    (``.log`` candump -L, ``.asc``, ``.blf``, ...: `can.Logger`) from the packed frames of a
    batch, each made a `can.Message` again here, in the writer's process.

    Measured on 2026-12-21 (20,000 frames, this machine): python-can's ``.log`` writer 3.6 us
    a frame with the message made again, against 1.9 us for the hand-written formatter it
    replaced; at 13 frames a cycle and 250 Hz that is 1.2 % of the writer process's time,
    off the loop (the loop only packs, `FRAME`, about 1 us a frame)."""

    def __init__(self, path: Path, default_channel: str = "vcan0") -> None:
        self._writer = can.Logger(str(path))
        self._default = default_channel

    def write(self, packed: bytes, channel: str | int | None) -> None:
        """The frames `FRAME`-packed in ``packed``, all on ``channel``."""
        name = self._default if channel is None else channel
        on_message = self._writer.on_message_received
        for ts, cid, flags, dlc, data in FRAME.iter_unpack(packed):
            on_message(can.Message(
                timestamp=ts, arbitration_id=cid, is_extended_id=bool(flags & _EXTENDED),
                is_remote_frame=bool(flags & _REMOTE), is_error_frame=bool(flags & _ERROR),
                is_rx=bool(flags & _RX), dlc=dlc,
                data=b"" if flags & _REMOTE else data[:min(dlc, 8)], channel=name,
                check=False))

    def close(self) -> None:
        self._writer.stop()
