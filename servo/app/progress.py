"""The commands' progress on stderr: tqdm's bar on a terminal; anywhere else (a log file, a
pipe, CI) a few plain lines instead of a redrawn bar: the start, every `PLAIN_STEP_PERCENT`,
the end with the time it took. A message always gets a line of its own (`message_line`):
on a terminal the bar steps aside for it and is drawn again below it."""

from __future__ import annotations

import logging
import sys
import time
from contextlib import AbstractContextManager
from typing import TextIO

from tqdm import tqdm

__all__ = ["PLAIN_STEP_PERCENT", "message_line", "progress_bar"]

PLAIN_STEP_PERCENT = 10  # between the plain lines written when stderr is not a terminal


def progress_bar(label: str, stream: TextIO | None = None):
    """``show(done, total)`` for a command's progress on ``stream`` (stderr): a bar on a
    terminal, plain lines elsewhere; nothing when logging is quieter than info
    (``--quiet``)."""
    if logging.getLogger().getEffectiveLevel() > logging.INFO:
        return lambda done, total: None
    stream = stream if stream is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    return _Bar(label, stream) if callable(isatty) and isatty() else _Lines(label, stream)


def message_line() -> AbstractContextManager:
    """Around a message written to stderr: an open bar is cleared first and drawn again
    after it, so the message never lands on the bar's line."""
    return tqdm.external_write_mode(file=sys.stderr)


class _Bar:
    """tqdm's bar, made at the first call (its total known then), closed at the end."""

    def __init__(self, label: str, stream: TextIO) -> None:
        self.label, self.stream = label, stream
        self.bar: tqdm | None = None

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            self.bar = tqdm(total=total, desc=self.label, file=self.stream,
                            dynamic_ncols=True, mininterval=0.2, leave=True)
        self.bar.update(done - self.bar.n)
        if done >= total:
            self.bar.close()


class _Lines:
    """``label: done/total (p %)`` at the start, at every `PLAIN_STEP_PERCENT`, and at the
    end with the seconds it took."""

    def __init__(self, label: str, stream: TextIO) -> None:
        self.label, self.stream = label, stream
        self.step = -1  # the last step written
        self.start = time.monotonic()
        self.finished = False

    def __call__(self, done: int, total: int) -> None:
        if self.finished:
            return
        pct = 100 * done // max(total, 1)
        step = pct // PLAIN_STEP_PERCENT
        if step <= self.step and done < total:
            return
        if self.step < 0:
            self.start = time.monotonic()
        self.step = step
        end = f", {time.monotonic() - self.start:.1f} s" if done >= total else ""
        self.stream.write(f"{self.label}: {done}/{total} ({pct} %){end}\n")
        self.stream.flush()
        self.finished = done >= total
