"""The load a drive group puts on its bus: each frame's worst-case length in bits, per cycle
and per second, against the bitrate."""

from __future__ import annotations

from .drive import DriveGroup

__all__ = ["bus_load_percent", "frame_bits"]


def frame_bits(data_bytes: int) -> int:
    """Worst-case length of a standard (11-bit) data frame with ``data_bytes`` bytes: 47 bits
    of frame and interframe space plus the data, and one stuff bit per 4 bits of the 34 + 8n
    stuffed bits after the first (ISO 11898-1)."""
    stuffed = 34 + 8 * data_bytes
    return 47 + 8 * data_bytes + (stuffed - 1) // 4


def bus_load_percent(group: DriveGroup, rate_hz: float, heartbeat_ms: int,
                     bitrate: int) -> float:
    bits = frame_bits(0)  # SYNC
    for d in group.drives:
        bits += frame_bits(d.rpdo[1].size) + frame_bits(d.tpdo[1].size)
    per_s = bits * rate_hz
    if heartbeat_ms > 0:
        per_s += len(group.drives) * frame_bits(1) * 1000.0 / heartbeat_ms
    return 100.0 * per_s / bitrate
