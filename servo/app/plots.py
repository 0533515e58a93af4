"""PNG plots of a run, drawn with OpenCV (no plotting library among the dependencies)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

COLOURS = [(40, 40, 40), (30, 120, 230), (40, 170, 40), (200, 60, 60), (160, 60, 160)]


def line_plot(path: Path, title: str, x: np.ndarray, series: dict[str, tuple[np.ndarray,
              np.ndarray]], ylabel: str, size: tuple[int, int] = (900, 320)) -> None:
    """``series``: label -> (x, y); drawn in one panel with axes, ticks and a legend."""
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
    for k in range(6):
        xv = x0 + (x1 - x0) * k / 5
        u = int(px(np.array([xv]), np.array([y0]))[0, 0])
        cv2.putText(img, f"{xv:.0f}", (u - 8, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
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
    cv2.imwrite(str(path), img)


def run_plots(out_dir: Path, closed: dict) -> list[Path]:
    """Per instrument: the tip per axis (target, actual, estimate) and the 3D error."""
    log = closed["log"]
    t = log["t"]
    written = []
    for i, name in enumerate(closed["names"]):
        est = [(c, e) for c, k, valid, e, _ in closed["estimates"] if k == i and valid]
        et = np.array([c for c, _ in est])
        ev = np.array([e for _, e in est]).reshape(-1, 3)
        panels = []
        for axis, label in enumerate("xyz"):
            path = out_dir / f"_{name}_{label}.png"
            line_plot(path, f"{name} tip {label}", t, {
                "target": (t, log["target"][:, i, axis]),
                "actual": (t, log["true"][:, i, axis]),
                "estimate": (et, ev[:, axis] if ev.size else et)}, "mm")
            panels.append(cv2.imread(str(path)))
            path.unlink()
        error = np.linalg.norm(log["true"][:, i] - log["target"][:, i], axis=1)
        path = out_dir / f"_{name}_e.png"
        line_plot(path, f"{name} tracking error |actual - target|", t,
                  {"error 3d": (t, error)}, "mm")
        panels.append(cv2.imread(str(path)))
        path.unlink()
        sheet = out_dir / f"tip_{name}.png"
        cv2.imwrite(str(sheet), np.vstack(panels))
        written.append(sheet)
    return written
