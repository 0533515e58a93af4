"""The run's plots, drawn with matplotlib (Agg), each as PNG and SVG.

Per instrument a tip sheet (target, actual and estimate per axis, then the tracking error)
and a joint sheet (demand, motor and true value per joint), the supervisor's HOLD and FAULT
intervals shaded on every panel. A curve breaks where
there is no data: an estimate is drawn only across frames that follow each other, so a
stretch without a valid estimate shows as a gap, never as a line. Ticks are matplotlib's
round ones; every axis says its unit. The files are the same bytes for the same run (no
date in them, SVG ids from a fixed salt), so ``report`` makes again exactly what ``sim``
wrote.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display, no GUI toolkit

import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)
import numpy as np  # noqa: E402

__all__ = ["MOST_POINTS", "Series", "decimated", "save", "sheet", "shaded_intervals",
           "with_gaps"]

MOST_POINTS = 1500  # per curve: the panels are 900 px wide

# SVG text as text (smaller, and a third quicker to write than glyph paths)
plt.rcParams.update({"svg.hashsalt": "endoservo", "svg.fonttype": "none", "figure.dpi": 100,
                     "font.size": 9, "axes.grid": True, "grid.color": "0.9",
                     "axes.axisbelow": True})

# the supervisor states shaded on the time plots, and their colours
SHADED = {"hold": ("#f4b183", "HOLD"), "fault": ("#e06666", "FAULT")}
LINE_COLOURS = ("#303030", "#1f77d0", "#2ca02c", "#c03c3c")
METADATA = {"png": {"Software": None}, "svg": {"Date": None, "Creator": None}}

Series = tuple[np.ndarray, np.ndarray]  # (time s, value): one curve


def with_gaps(t: np.ndarray, y: np.ndarray, gap_s: float) -> Series:
    """``(t, y)`` with a NaN put between samples more than ``gap_s`` apart, so the curve
    breaks there instead of joining them."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if t.size < 2:
        return t, y
    cut = np.flatnonzero(np.diff(t) > gap_s) + 1
    return np.insert(t, cut, np.nan), np.insert(y, cut, np.nan)


def decimated(t: np.ndarray, y: np.ndarray, most: int = MOST_POINTS) -> Series:
    """At most about ``most`` samples of ``(t, y)``: every k-th, and NaN for a stretch of k
    that holds a NaN, so that no gap is lost."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    k = -(-len(t) // most)
    if k <= 1:
        return t, y
    n = len(t) // k * k
    gaps = np.isnan(y[:n]).reshape(-1, k).any(axis=1)
    ty, yy = t[:n:k], np.where(gaps, np.nan, y[:n:k])
    if n < len(t):  # the last samples, as they are
        ty, yy = np.concatenate([ty, t[n:][-1:]]), np.concatenate([yy, y[n:][-1:]])
    return ty, yy


def shaded_intervals(t: np.ndarray, codes: np.ndarray, states: list[str]
                     ) -> list[tuple[float, float, str]]:
    """The ``(start, end, state)`` stretches of ``t`` (K,) where ``codes`` (K,) (indices
    into ``states``) is a `SHADED` state."""
    out: list[tuple[float, float, str]] = []
    if not len(t):
        return out
    change = np.flatnonzero(np.diff(codes)) + 1
    starts, ends = np.concatenate([[0], change]), np.concatenate([change, [len(t) - 1]])
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        code = int(codes[a])
        name = states[code] if 0 <= code < len(states) else ""
        if name in SHADED:
            out.append((float(t[a]), float(t[b]), name))
    return out


def sheet(title: str, panels: list[tuple[str, str, dict[str, Series]]],
          shaded: list[tuple[float, float, str]]):
    """A figure of stacked panels sharing the time axis: each ``(title, unit, {label:
    series})``, the ``shaded`` intervals behind every one, a legend per panel."""
    fig, axes = plt.subplots(len(panels), 1, sharex=True, squeeze=False,
                             figsize=(9.0, 2.3 * len(panels) + 0.4))
    for ax, (name, unit, series) in zip(axes[:, 0], panels, strict=True):
        seen = set()
        for start, end, state in shaded:
            colour, label = SHADED[state]
            ax.axvspan(start, end, color=colour, alpha=0.35, lw=0,
                       label=None if state in seen else label)
            seen.add(state)
        for k, (label, (x, y)) in enumerate(series.items()):
            x, y = decimated(x, y)
            ax.plot(x, y, color=LINE_COLOURS[k % len(LINE_COLOURS)], lw=1.0, label=label)
        ax.set_title(name, loc="left")
        ax.set_ylabel(unit)
        if ax is axes[0, 0] or list(series) != list(panels[0][2]):
            # one legend for the panels that share their curves' names (each costs a
            # redraw of its text twice a figure)
            ax.legend(loc="upper right", fontsize=8, ncols=5, frameon=False)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title, x=0.01, ha="left")
    # fixed margins, in inches: matplotlib's tight layout measured every label again and
    # took a third of the plotting time
    h = fig.get_figheight()
    fig.subplots_adjust(left=0.08, right=0.985, top=1 - 0.62 / h, bottom=0.45 / h,
                        hspace=0.42 * len(panels) / max(h, 1.0))
    return fig


def save(fig, png: Path) -> list[Path]:
    """``fig`` as ``png`` and as the SVG beside it; the figure is closed."""
    svg = png.with_suffix(".svg")
    fig.savefig(png, metadata=METADATA["png"])
    fig.savefig(svg, metadata=METADATA["svg"])
    plt.close(fig)
    return [png, svg]
