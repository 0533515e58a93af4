"""PNG plots of a run, drawn with OpenCV (no plotting library among the dependencies)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

COLOURS = [(40, 40, 40), (30, 120, 230), (40, 170, 40), (200, 60, 60), (160, 60, 160)]


def line_plot(path: Path | None, title: str, x: np.ndarray, series: dict[str, tuple[
              np.ndarray, np.ndarray]], ylabel: str, size: tuple[int, int] = (900, 320)
              ) -> np.ndarray:
    """``series``: label -> (x, y); drawn in one panel with axes, ticks and a legend.
    Returns the image (H, W, 3), and writes it to ``path`` when one is given."""
    w, h = size
    left, right, top, bottom = 70, 20, 30, 40
    img = np.full((h, w, 3), 255, np.uint8)
    xs = np.concatenate([s[0] for s in series.values()] + [x])
    ys = np.concatenate([s[1][np.isfinite(s[1])] for s in series.values()])
    if ys.size == 0:
        ys = np.array([0.0, 1.0])
    x0, x1 = float(np.nanmin(xs)), float(np.nanmax(xs))
    y0, y1 = float(ys.min()), float(ys.max())
    pad = 0.05 * (y1 - y0 or 1.0)
    y0, y1 = y0 - pad, y1 + pad

    def px(xv, yv):
        u = left + (xv - x0) / max(x1 - x0, 1e-9) * (w - left - right)
        v = top + (y1 - yv) / max(y1 - y0, 1e-9) * (h - top - bottom)
        return np.stack([u, v], axis=-1)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (180, 180, 180), 1)
    for k in range(5):
        yv = y0 + (y1 - y0) * k / 4
        v = int(px(np.array([x0]), np.array([yv]))[0, 1])
        cv2.line(img, (left, v), (w - right, v), (230, 230, 230), 1)
        cv2.putText(img, f"{yv:.2f}", (5, v + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (90, 90, 90), 1)
    for xv in time_ticks(x0, x1):
        u = int(px(np.array([xv]), np.array([y0]))[0, 0])
        cv2.putText(img, f"{xv:g}", (u - 8, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                    (90, 90, 90), 1)
    for i, (label, (sx, sy)) in enumerate(series.items()):
        ok = np.isfinite(sy)
        pts = np.round(px(sx[ok], sy[ok])).astype(np.int32)
        colour = COLOURS[i % len(COLOURS)]
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA)
        cv2.putText(img, label, (left + 10 + 150 * i, top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    colour, 1, cv2.LINE_AA)
    cv2.putText(img, f"{title}   [{ylabel}]   time [s]", (left, h - 8),
                cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    if path is not None:
        cv2.imwrite(str(path), img)
    return img


def time_ticks(x0: float, x1: float, most: int = 8) -> np.ndarray:
    """Round tick values (1, 2 or 5 times a power of ten apart) across [x0, x1]."""
    span = max(x1 - x0, 1e-9)
    step = 10.0 ** math.floor(math.log10(span / most))
    for m in (1, 2, 5, 10):
        if span / (m * step) <= most:
            step *= m
            break
    return np.arange(math.ceil(x0 / step) * step, x1 + 1e-9, step)


STATE_COLOURS = {"disabled": (170, 170, 170), "enabling": (60, 200, 230),
                 "hold": (40, 150, 240), "servoing": (70, 170, 70), "fault": (50, 50, 220)}


def state_timeline(t: np.ndarray, codes: np.ndarray, names: list[str], states: list[str],
                   width: int = 900) -> np.ndarray:
    """One band per instrument, coloured by its state over time ``t`` (K,); ``codes`` (K, I)
    index ``states``; a legend below."""
    left, right, band = 90, 20, 28
    h = 40 + band * len(names) + 50
    img = np.full((h, width, 3), 255, np.uint8)
    x0, x1 = float(t[0]), float(t[-1]) if len(t) > 1 else float(t[0]) + 1.0
    scale = (width - left - right) / max(x1 - x0, 1e-9)
    for i, name in enumerate(names):
        y = 30 + band * i
        cv2.putText(img, name, (8, y + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        change = np.flatnonzero(np.diff(codes[:, i])) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(t) - 1]])
        for a, b in zip(starts, ends, strict=True):
            code = int(codes[a, i])
            colour = STATE_COLOURS.get(states[code] if 0 <= code < len(states) else "",
                                       (0, 0, 0))
            u0 = int(left + (t[a] - x0) * scale)
            u1 = max(int(left + (t[b] - x0) * scale), u0 + 1)
            cv2.rectangle(img, (u0, y), (u1, y + band - 6), colour, -1)
    for xv in time_ticks(x0, x1):
        u = int(left + (xv - x0) * scale)
        cv2.putText(img, f"{xv:g}", (u - 8, 30 + band * len(names) + 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, (90, 90, 90), 1)
    x = left
    for name in states:
        y = h - 14
        cv2.rectangle(img, (x, y - 10), (x + 14, y), STATE_COLOURS.get(name, (0, 0, 0)), -1)
        cv2.putText(img, name, (x + 18, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
        x += 30 + 9 * len(name)
    cv2.putText(img, "supervisor state   time [s]", (left, 18), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img
