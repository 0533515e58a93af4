"""``endoservo report DIR``: the plots and the one-page HTML summary of a run, from its files.

A run's folder holds ``report.json`` (the figures), ``telemetry.csv`` (per cycle and
instrument: supervisor state, teleop target, true tip, motor and demanded joints, true
joints), ``estimates.csv`` (per frame and instrument) and, when the camera was rendered,
``annotated.mp4``. From those alone this writes, per instrument, ``tip_NAME.png`` (the tip
per axis: target, actual, estimate; and the tracking error), ``joints_NAME.png`` (each
joint's demand, motor and true value; both with the supervisor's HOLD and FAULT shaded),
each also as SVG,
``view.png`` (a frame of the annotated video) and ``report.html``. ``sim`` calls it on its
own output, so what ``report`` regenerates is exactly what ``sim`` wrote.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from servo.errors import InputError
from servo.record.candump import CAN_LOG_FORMATS
from servo.report.plots import save, shaded_intervals, sheet, with_gaps
from servo.supervisor import ServoState

__all__ = ["ReportError", "RunData", "draw_logs", "load_run", "write_report"]

JOINT_LABELS = (("insertion", "mm"), ("roll", "rad"), ("bending", "rad"))


class ReportError(InputError):
    """A run folder the report cannot be made from (one line, exit code 2)."""


@dataclass
class RunData:
    names: list[str]
    t: np.ndarray  # (K,)
    state: np.ndarray  # (K, I) codes into STATES
    target: np.ndarray  # (K, I, 3)
    tip: np.ndarray
    motor: np.ndarray
    setpoint: np.ndarray
    true_q: np.ndarray
    estimates: dict = field(default_factory=dict)  # name -> (times (N,), valid (N,), xyz (N, 3))


STATES = [s.value for s in ServoState]


def load_run(folder: Path) -> tuple[RunData, dict]:
    """The run's data and figures; `ReportError` naming what is missing or broken. A
    ``sim`` folder is read from its CSVs; a ``run`` folder (real time, no truth) from its
    ``telemetry.mcap``."""
    folder = Path(folder)
    if not (folder / "report.json").is_file():
        if (folder / "telemetry.mcap").is_file():  # a run that did not finish: its recording
            data, complete = _load_mcap(folder / "telemetry.mcap")
            return data, {"incomplete": True, "recording_complete": complete}
        raise ReportError(f"{folder}: no report.json (is this a folder written by "
                          "'endoservo sim' or 'endoservo run'?)")
    rep = _figures(folder)
    if not (folder / "telemetry.csv").is_file() and (folder / "telemetry.mcap").is_file():
        return _load_mcap(folder / "telemetry.mcap")[0], rep
    for name in ("telemetry.csv", "estimates.csv"):
        if not (folder / name).is_file():
            raise ReportError(f"{folder}: no {name} and no telemetry.mcap")
    return _load_csvs(folder), rep


def _figures(folder: Path) -> dict:
    try:
        return json.loads((folder / "report.json").read_text())
    except json.JSONDecodeError as exc:
        raise ReportError(f"{folder / 'report.json'}: not JSON ({exc})") from None


def _load_csvs(folder: Path) -> RunData:
    """A ``sim`` folder's per-cycle log and estimates, from its CSVs."""
    rows: dict[str, list] = {}
    try:
        with open(folder / "telemetry.csv", newline="") as f:
            for r in csv.DictReader(f):
                rows.setdefault(r["instrument"], []).append(r)
    except (KeyError, csv.Error) as exc:
        raise ReportError(f"{folder / 'telemetry.csv'}: unreadable ({exc})") from None
    if not rows:
        raise ReportError(f"{folder / 'telemetry.csv'}: no rows")
    names = list(rows)
    k = min(len(v) for v in rows.values())

    def col(keys, conv=float):
        try:
            return np.array([[[conv(rows[n][i][key]) for key in keys] for n in names]
                             for i in range(k)])
        except (KeyError, ValueError) as exc:
            raise ReportError(f"{folder / 'telemetry.csv'}: bad column ({exc})") from None

    t = col(["t_s"])[:, 0, 0]
    state = col(["state"], lambda s: STATES.index(s) if s in STATES else -1)[..., 0]
    xyz = ["x_mm", "y_mm", "z_mm"]
    q = ["q1_mm", "q2_rad", "q3_rad"]
    data = RunData(names, t, state.astype(int), col([f"target_{a}" for a in xyz]),
                   col([f"tip_{a}" for a in xyz]), col([f"motor_{a}" for a in q]),
                   col([f"setpoint_{a}" for a in q]), col([f"true_{a}" for a in q]))
    est: dict[str, list] = {n: [] for n in names}
    try:
        with open(folder / "estimates.csv", newline="") as f:
            for r in csv.DictReader(f):
                if r["instrument"] in est:
                    est[r["instrument"]].append((float(r["capture_time_s"]), int(r["valid"]),
                                                 float(r["est_x_mm"]), float(r["est_y_mm"]),
                                                 float(r["est_z_mm"])))
    except (KeyError, ValueError, csv.Error) as exc:
        raise ReportError(f"{folder / 'estimates.csv'}: unreadable ({exc})") from None
    for n, v in est.items():
        a = np.array(v, float).reshape(-1, 5)
        data.estimates[n] = (a[:, 0], a[:, 1].astype(bool), a[:, 2:])
    return data


def _program_joints(si) -> np.ndarray:
    """A recording's joints (m, rad, rad each instrument, as ROS has them) in the
    program's units (mm, rad, rad)."""
    q = np.array(si, float)
    q[0::3] *= 1e3
    return q


def _load_mcap(path: Path) -> tuple[RunData, bool]:
    """A recording's per-cycle joints, targets and states and its estimates. What only a
    simulation knows (the true tip, the true joints) is NaN unless it was recorded."""
    from servo.record.cdr import decode
    from servo.record.telemetry import metadata, read_messages

    meta = metadata(path) or {}
    messages, complete = read_messages(path)
    if "start_ns" not in meta or not messages:
        raise ReportError(f"{path}: not a recording of this program, or empty")
    start = int(meta["start_ns"])
    demand: list[tuple[int, np.ndarray]] = []  # (stamp ns, every joint)
    actual: list[tuple[int, np.ndarray]] = []
    names = None
    points: dict[str, dict[int, np.ndarray]] = {}
    states: dict[str, list[tuple[int, str]]] = {}
    estimates: dict[str, list] = {}
    for topic, ns, data, _ in messages:
        if topic in ("/joints/demand", "/joints/actual"):
            joints = decode("sensor_msgs/msg/JointState", data)
            joint_names = joints.name
            (demand if topic.endswith("demand") else actual).append(
                (ns, _program_joints(joints.position)))
            names = names or list(dict.fromkeys(n.split("/")[0] for n in joint_names))
        elif topic.endswith(("/teleop_target", "/tip_true")):
            p = decode("geometry_msgs/msg/PointStamped", data).point
            points.setdefault(topic, {})[ns] = np.array([p.x, p.y, p.z]) * 1e3  # m -> mm
        elif topic.endswith("/supervisor"):
            state = decode("std_msgs/msg/String", data).data
            states.setdefault(topic.split("/")[1], []).append((ns, state))
        elif topic.endswith("/estimate"):
            e = json.loads(data)
            estimates.setdefault(topic.split("/")[1], []).append(
                (e["capture_time_s"], e["valid"], [np.nan if v is None else v
                                                    for v in e["tip_mm"]]))
    if not demand or names is None:
        raise ReportError(f"{path}: no joint messages")
    k = min(len(demand), len(actual))
    stamps = np.array([ns for ns, _ in demand[:k]])
    n = len(names)
    d = RunData(names, (stamps - start) / 1e9, np.zeros((k, n), int),
                np.full((k, n, 3), np.nan), np.full((k, n, 3), np.nan),
                np.array([q for _, q in actual[:k]]).reshape(k, n, 3),
                np.array([q for _, q in demand[:k]]).reshape(k, n, 3),
                np.full((k, n, 3), np.nan))
    for i, name in enumerate(names):
        for key, out in (("teleop_target", d.target), ("tip_true", d.tip)):
            got = points.get(f"/{name}/{key}", {})
            for j, ns in enumerate(stamps):
                if ns in got:
                    out[j, i] = got[ns]
        code, changes = 0, sorted(states.get(name, []))
        m = 0
        for j, ns in enumerate(stamps):
            while m < len(changes) and changes[m][0] <= ns:
                code = STATES.index(changes[m][1]) if changes[m][1] in STATES else -1
                m += 1
            d.state[j, i] = code
        a = np.array([(t, v, *tip) for t, v, tip in estimates.get(name, [])],
                     float).reshape(-1, 5)
        d.estimates[name] = (a[:, 0], a[:, 1].astype(bool), a[:, 2:])
    return d, complete


ESTIMATE_GAP_S = 0.1  # estimates further apart than this (3 frames at 30 fps) are not joined


def plots(folder: Path, d: RunData) -> list[Path]:
    """The run's plots (PNG and SVG each, `servo.report.plots`); the PNGs returned."""
    written = []
    for i, name in enumerate(d.names):
        et, ev, exyz = d.estimates.get(name, (np.zeros(0), np.zeros(0, bool), np.zeros((0, 3))))
        shaded = shaded_intervals(d.t, d.state[:, i], STATES)
        panels = []
        for axis, label in enumerate("xyz"):
            panels.append((f"tip {label}", "mm", {
                "target": (d.t, d.target[:, i, axis]),
                "actual": (d.t, d.tip[:, i, axis]),
                "estimate": with_gaps(et[ev], exyz[ev, axis], ESTIMATE_GAP_S)}))
        if np.isfinite(d.tip[:, i]).any():
            error = np.linalg.norm(d.tip[:, i] - d.target[:, i], axis=1)
            panels.append(("tracking error |actual - target|", "mm",
                           {"error 3d": (d.t, error)}))
        else:  # no truth (a real-time run): the camera's view of the error
            target = np.stack([np.interp(et[ev], d.t, d.target[:, i, a]) for a in range(3)],
                              axis=1) if ev.any() else np.zeros((0, 3))
            error = np.linalg.norm(exyz[ev] - target, axis=1)
            panels.append(("tracking error |estimate - target| (no truth on this path)", "mm",
                           {"error 3d": with_gaps(et[ev], error, ESTIMATE_GAP_S)}))
        written.append(save(sheet(f"{name}: the tip", panels, shaded),
                            folder / f"tip_{name}.png")[0])
        panels = [(joint, unit, {
            "demand": (d.t, d.setpoint[:, i, j]), "motor": (d.t, d.motor[:, i, j]),
            "true (after backlash)": (d.t, d.true_q[:, i, j])})
            for j, (joint, unit) in enumerate(JOINT_LABELS)]
        written.append(save(sheet(f"{name}: the joints", panels, shaded),
                            folder / f"joints_{name}.png")[0])
    return written


def _data_uri(png: Path) -> str:
    """The picture inside the page (``data:image/png;base64,...``): the page is one file that
    can be mailed as it is."""
    return "data:image/png;base64," + base64.b64encode(png.read_bytes()).decode("ascii")


def view_still(folder: Path) -> Path | None:
    """A frame from the middle of ``annotated.mp4`` as ``view.png``, when there is a video."""
    video = folder / "annotated.mp4"
    if not video.is_file():
        return None
    cap = cv2.VideoCapture(str(video))
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.set(cv2.CAP_PROP_POS_FRAMES, max(count // 2, 0))
    ok, frame = cap.read()
    cap.release()
    if not ok:
        return None
    path = folder / "view.png"
    cv2.imwrite(str(path), frame)
    return path


def draw_logs(folder: Path) -> list[Path]:
    """`plots` of a ``sim`` folder's ``telemetry.csv`` and ``estimates.csv`` (``sim`` draws
    them while its recording's writer finishes, then `write_report` with them)."""
    return plots(Path(folder), _load_csvs(Path(folder)))


def write_report(folder: Path, images: list[Path] | None = None) -> Path:
    """Plots, the still and ``report.html`` in ``folder``; returns the HTML's path.
    ``images``: the plots, drawn already (`draw_logs`)."""
    folder = Path(folder)
    if images is None:
        data, rep = load_run(folder)
        images = plots(folder, data)
    else:
        rep = _figures(folder)
    still = view_still(folder)
    path = folder / "report.html"
    path.write_text(_html(folder, rep, images, still))
    return path


def _fmt(v, digits=3, unit=""):
    """A figure with its unit; "-" when there is none (NaN: no step in the run, say), and
    "never" for a time that is infinite (a step that never settled)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return f"{v:.{digits}f}{(' ' + unit) if unit else ''}"


def _incomplete(rep: dict) -> str:
    if not rep.get("incomplete"):
        return ""
    cut = "" if rep.get("recording_complete") else ", read up to where it ends (cut short)"
    return ('<p class="fault"><b>Incomplete run</b>: no report.json (the run did not finish); '
            f"the plots are from telemetry.mcap{cut}.</p>")


def _summary(rep: dict) -> str:
    if rep.get("incomplete"):
        return "Figures of a finished run are not available."
    e = html.escape
    if "sim_time_s" in rep:
        return (f'{_fmt(rep.get("sim_time_s"), 1)} s simulated in '
                f'{_fmt(rep.get("wall_time_s"), 1)} s ({_fmt(rep.get("realtime_factor"), 1)}x '
                f'real time); camera {e(str(rep.get("camera")))}, script '
                f'{e(str(rep.get("script")))}.')
    cam = rep.get("camera") or {}
    camera = (f'camera {e(str(cam.get("source")))}: {cam.get("frames")} frames, '
              f'{_fmt(100 * (cam.get("estimates_valid_fraction") or math.nan), 1)} % valid, '
              f'latency {_fmt((cam.get("latency_ms") or {}).get("median"), 1)} ms median'
              if cam else "no camera (encoders only)")
    return (f'Real time on {e(str(rep.get("bus")))}; {camera}; final states '
            f'{e(", ".join(f"{k} {v}" for k, v in (rep.get("states") or {}).items()))}.')


def _html(folder: Path, rep: dict, images: list[Path], still: Path | None) -> str:
    e = html.escape
    rows = []
    for x in rep.get("instruments", []):
        ol = x.get("open_loop_rms_mm", {}).get("3d")
        rows.append(
            "<tr>" + "".join(f"<td>{c}</td>" for c in (
                e(x["name"]), _fmt(x["tracking_rms_mm"]["3d"]), _fmt(ol),
                _fmt(x["estimation_rms_mm"]["3d"]), _fmt(x["max_tracking_error_mm"], 2),
                _fmt(100 * x["estimate_valid_fraction"], 1, "%"),
                _fmt(x["settling_time_s"], 2, "s"), _fmt(x["overshoot_percent"], 1, "%")))
            + "</tr>")
    lp, can = rep.get("loop", {}), rep.get("can", {})
    table = ("<table><tr><th>instrument</th><th>tracking RMS 3d [mm]</th><th>open loop 3d "
             "[mm]</th><th>estimation RMS 3d [mm]</th><th>max error [mm]</th><th>estimates "
             "valid</th><th>step settling</th><th>overshoot</th></tr>" + "".join(rows)
             + "</table>") if rows else ""
    can_text = (f'; CAN {_fmt(can.get("bus_load_percent"), 1)} % load, '
                f'{can.get("errors", "-")} error frames') if can else ""
    faults = rep.get("faults", [])
    logs = sorted(p.name for p in folder.glob("can.*") if p.suffix in CAN_LOG_FORMATS)
    links = [n for n in ("telemetry.mcap", *logs, "annotated.mp4", "report.json",
                         "telemetry.csv", "estimates.csv") if (folder / n).is_file()]
    figs = ([still] if still else []) + images
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>endoservo run</title>
<style>body{{font-family:sans-serif;max-width:960px;margin:1em auto;color:#222}}
table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}
th{{background:#f3f3f3}}img{{max-width:100%;border:1px solid #ddd;margin:4px 0}}
.fault{{color:#b00}}</style></head><body>
<h1>endoservo run</h1>
{_incomplete(rep)}<p>{_summary(rep)}</p>
{table}
<p>Loop {_fmt(lp.get("rate_hz"), 0)} Hz, {lp.get("cycles", "-")} cycles,
{lp.get("overruns", "-")} overruns, compute median
{_fmt(lp.get("cycle_compute_us", {}).get("median"), 0)} us{can_text}.</p>
<p class="{"fault" if faults else ""}">Faults: {e("; ".join(faults)) if faults else "none"}.</p>
<p>Files: {", ".join(f'<a href="{e(n)}">{e(n)}</a>' for n in links)}.
Open <code>telemetry.mcap</code> in Foxglove or PlotJuggler.</p>
{"".join(f'<img src="{_data_uri(p)}" alt="{e(p.stem)}" title="{e(p.name)}">' for p in figs)}
</body></html>
"""
