"""What a run sends its recording's writer process: one named type per kind of record.

The run's side builds them from plain values (floats, lists, bytes: an estimate with its
arrays took 23 us to pickle, as floats 1 us); the writer hands each to the handler of its
type. The CAN frames travel packed, as runs of one channel (`Channel`, then `CanFrames`).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["Annotated", "CanFrames", "Channel", "Close", "Cycle", "Estimate", "Event",
           "Image", "Record", "State"]

Vec = list[float]


class Cycle(NamedTuple):
    """One control cycle: every drive's demand and actual position (joint units), each
    instrument's tip target (None: none heard) and, in simulation, its true tip."""

    t_s: float
    demand: list[Vec]
    actual: list[Vec]
    targets: list[tuple[float, ...] | None]
    true_tips: list[tuple[float, ...]] | None


class State(NamedTuple):
    """Instrument ``i``'s supervisor entered ``state``, because ``why``."""

    t_s: float
    i: int
    state: str
    why: str


class Event(NamedTuple):
    """A line of the run's log: ``level`` info, warn or error."""

    t_s: float
    level: str
    name: str
    text: str


class Image(NamedTuple):
    """A camera frame, JPEG-encoded (``annotated``: the view with the estimates drawn)."""

    t_s: float
    jpeg: bytes
    annotated: bool


class Annotated(NamedTuple):
    """An annotated view: into the telemetry and into ``annotated.mp4``."""

    t_s: float
    jpeg: bytes


class Estimate(NamedTuple):
    """Instrument ``i``'s estimate of one frame, its arrays flat in C order."""

    t_s: float
    i: int
    capture_s: float
    valid: bool
    reason: str
    residual_px: float
    q: Vec
    cov_q: Vec
    tip: Vec
    cov_tip: Vec
    q_prior: Vec
    pixels: Vec
    sigma_px: Vec
    frame: int
    model: Vec | None = None  # what the tracker learnt of its model (`LearntModel.flat`)


class Channel(NamedTuple):
    """The CAN frames that follow went on this channel."""

    name: str | None


class CanFrames(NamedTuple):
    """CAN frames packed back to back (`candump.FRAME`)."""

    data: bytes


class Close(NamedTuple):
    """The run is over: finish the files."""


Record = Cycle | State | Event | Image | Annotated | Estimate | Channel | CanFrames | Close
