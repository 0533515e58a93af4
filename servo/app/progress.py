"""The commands' progress bar on stderr, and the line it leaves open for a message."""

from __future__ import annotations

import logging
import sys

__all__ = ["end_bar_line", "progress_bar"]


def progress_bar(label: str):
    """A text progress bar on stderr, redrawn every 1 %; nothing when logging is quieter
    than info (``--quiet``)."""
    if logging.getLogger().getEffectiveLevel() > logging.INFO:
        return lambda done, total: None
    state = {"last": -1}

    def show(done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if pct != state["last"]:
            state["last"] = pct
            bar = "#" * (pct // 4) + "." * (25 - pct // 4)
            sys.stderr.write(f"\r{label} [{bar}] {done}/{total}")
            BAR_LINE["open"] = done < total
            if done >= total:
                sys.stderr.write("\n")
            sys.stderr.flush()
    return show


# whether a progress bar is drawn on stderr's current line: a message ends that line first
BAR_LINE = {"open": False}


def end_bar_line() -> None:
    """Before a message on stderr: the bar's line ended, so the message starts its own."""
    if BAR_LINE["open"]:
        sys.stderr.write("\n")
        BAR_LINE["open"] = False
