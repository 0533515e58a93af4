"""``endoservo bench hil``: the real-time path soaked, ``run`` against ``drives-sim`` across
processes for `SOAK_S` of wall time per case, as the platform's targets are stated.

Cases: each cross-process transport (python-can-remote, python-can's udp_multicast, both on
127.0.0.1) with the simulated endoscope streamed to ``run`` at 250 Hz, and without the
camera at 500 Hz (the stretch figure); the udp_multicast camera case once more with the ROS 2
peer and the Foxglove live view on (``run --ros2 --live 0``), paired with the one without.
The heartbeat timeout is the config's own. Each
row: faults, overruns (share of the cycles), cycle compute median and p99, start jitter p99,
the camera's frames and valid fraction, the drives' round trip (SYNC to the last TPDO,
outside the cycle's compute); against the targets of the real-time path (0 faults, overruns
<= 0.5 %, compute median <= 1 ms, jitter p99 <= 1 ms). Without ``--config`` the shipped
``configs/hil.toml`` (its ``realtime_priority`` included), the bus replaced by each case's.
"""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from servo.config import Config
from servo.errors import EXIT_FAULT, EXIT_OK

from .pair import drives_sim
from .tracking import hil_tracking, lockstep_tracking

__all__ = ["CASES", "Soak", "main", "soak"]

SOAK_S = 60.0
TRACKING_RATIO = 1.2  # over HIL within 20 % of the lockstep simulation's tracking
TARGETS = {"overruns_percent": 0.5, "compute_median_us": 1000.0, "jitter_p99_us": 1000.0}


@dataclass(frozen=True)
class Soak:
    transport: str  # "remote" or "udp_multicast"
    camera: bool
    rate_hz: float
    beside: bool = False  # the ROS 2 peer and the live view on too (--ros2 --live 0)


CASES = (Soak("remote", True, 250.0), Soak("udp_multicast", True, 250.0),
         Soak("udp_multicast", True, 250.0, beside=True),
         Soak("remote", False, 500.0), Soak("udp_multicast", False, 500.0))


def soak(config: Config, case: Soak, duration_s: float = SOAK_S) -> dict:
    """One case: the pair started, ``run`` for ``duration_s``, its report read."""
    config = dataclasses.replace(config, servo=dataclasses.replace(config.servo,
                                                                   rate_hz=case.rate_hz))
    with tempfile.TemporaryDirectory() as tmp:
        truth = Path(tmp) / "truth.csv"
        with drives_sim(config, case.transport, camera=case.camera, truth=truth) as pair:
            ran, rep = _run(pair, Path(tmp) / "run", duration_s,
                            ["--ros2", "--live", "0"] if case.beside else [])
        tracking = hil_tracking(Path(tmp) / "run", truth, config) \
            if case.camera and ran.returncode == 0 and truth.is_file() else {}
    return _row(case, ran, rep, tracking)


def _run(pair, out: Path, duration_s: float, extra: list[str]
         ) -> tuple[subprocess.CompletedProcess, dict]:
    """``run`` against the pair (on its camera when it streams one), with ``extra``
    options: its exit, its report."""
    found = re.search(r"camera on (stream://127\.0\.0\.1:\d+)", pair.first_line)
    camera = ["--camera", found.group(1)] if found else []
    ran = subprocess.run([sys.executable, "-m", "servo.app.cli", "run", "--config",
                          str(pair.path), "--duration-s", str(duration_s), "--out", str(out),
                          *camera, *extra], capture_output=True, text=True,
                         timeout=duration_s * 4 + 60)
    report = out / "report.json"
    return ran, json.loads(report.read_text()) if report.is_file() else {}


def _row(case: Soak, ran: subprocess.CompletedProcess, rep: dict,
         tracking: dict[str, float]) -> dict:
    loop = rep.get("loop", {})
    cycles = loop.get("cycles", 0)
    cam = rep.get("camera") or {}
    return {"transport": case.transport, "camera": case.camera, "rate_hz": case.rate_hz,
            "beside": case.beside,
            "exit": ran.returncode, "faults": len(rep.get("faults", [])), "cycles": cycles,
            "overruns_percent": 100.0 * loop.get("overruns", 0) / max(cycles, 1),
            "compute_median_us": loop.get("cycle_compute_us", {}).get("median", float("nan")),
            "compute_p99_us": loop.get("cycle_compute_us", {}).get("p99", float("nan")),
            "jitter_p99_us": loop.get("jitter_us", {}).get("p99", float("nan")),
            "round_trip_median_us": _or_nan(loop.get("feedback_round_trip_us", {})
                                            .get("median")),
            "round_trip_p99_us": _or_nan(loop.get("feedback_round_trip_us", {}).get("p99")),
            "missed_feedback": rep.get("missed_feedback"),
            "scheduling": loop.get("scheduling", "-"),
            "camera_frames": cam.get("frames"),
            "camera_valid": cam.get("estimates_valid_fraction"),
            "camera_latency_ms": (cam.get("latency_ms") or {}).get("median"),
            "first_fault": (rep.get("faults") or [""])[0],
            "tracking_rms_mm": tracking}


def _or_nan(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def _meets(row: dict) -> bool:
    return row["exit"] == 0 and row["faults"] == 0 and all(
        row[k] <= v for k, v in TARGETS.items())


def print_table(rows: list[dict], duration_s: float) -> None:
    print(f"\n{duration_s:g} s per case, run against drives-sim on 127.0.0.1; scheduling: "
          f"{rows[0]['scheduling'] if rows else '-'}")
    print(f"{'transport':<15}{'camera':>8}{'Hz':>6}{'faults':>8}{'overruns':>10}"
          f"{'compute med':>13}{'p99':>9}{'jitter p99':>12}{'round trip':>12}{'p99':>9}"
          f"{'frames':>8}{'cam lat':>9}  targets")
    for r in rows:
        frames = "-" if r["camera_frames"] is None else str(r["camera_frames"])
        lat = "-" if r.get("camera_latency_ms") is None else f"{r['camera_latency_ms']:.0f}ms"
        transport = r["transport"] + (" +ros2+live" if r.get("beside") else "")
        print(f"{transport:<15}{'yes' if r['camera'] else 'no':>8}{r['rate_hz']:>6.0f}"
              f"{r['faults']:>8}{r['overruns_percent']:>9.2f}%{r['compute_median_us']:>11.0f}us"
              f"{r['compute_p99_us']:>7.0f}us{r['jitter_p99_us']:>10.0f}us"
              f"{r['round_trip_median_us']:>10.0f}us{r['round_trip_p99_us']:>7.0f}us"
              f"{frames:>8}{lat:>9}  {'met' if _meets(r) else 'MISSED'}")
        if r["first_fault"]:
            print(f"  first fault: {r['first_fault']}")
    print("(+ros2+live: the same case with run's --ros2 --live 0, the ROS 2 peer and the "
          "Foxglove server beside the loop)")
    print(f"\ntargets: 0 faults, overruns <= {TARGETS['overruns_percent']:g} %, compute median "
          f"<= {TARGETS['compute_median_us']:g} us, start jitter p99 <= "
          f"{TARGETS['jitter_p99_us']:g} us")


def print_tracking(rows: list[dict], lockstep: dict[str, float], duration_s: float) -> None:
    names = list(lockstep)
    print(f"\ntip tracking RMS 3d [mm], script eight, {duration_s:g} s, the camera closing the "
          f"loop ({', '.join(names)}):")
    print(f"  lockstep simulation: {' / '.join(f'{lockstep[n]:.3f}' for n in names)}")
    for r in rows:
        if not r["camera"]:
            continue
        got = r["tracking_rms_mm"]
        if not got:
            print(f"  over HIL, {r['transport']}: no figure (the run failed)")
            continue
        ratio = max(got[n] / lockstep[n] for n in names)
        print(f"  over HIL, {r['transport']}: "
              f"{' / '.join(f'{got[n]:.3f}' for n in names)}  (worst {ratio:.2f}x the "
              f"lockstep's; target <= {TRACKING_RATIO:g}x)  "
              f"{'met' if ratio <= TRACKING_RATIO else 'MISSED'}")


def main(config: Config, as_json: bool, duration_s: float = SOAK_S) -> int:
    log = (lambda *a: print(*a, file=sys.stderr)) if as_json else print
    log(f"endoservo bench hil: {len(CASES)} cases of {duration_s:g} s, config {config.source}")
    rows = []
    for case in CASES:
        log(f"  {case.transport}, camera {'on' if case.camera else 'off'}, "
            f"{case.rate_hz:g} Hz ...")
        rows.append(soak(config, case, duration_s))
    log(f"  the lockstep simulation of the same config and script, {duration_s:g} s ...")
    lockstep = lockstep_tracking(config, duration_s)
    if as_json:
        print(json.dumps({"cases": rows, "lockstep_tracking_rms_mm": lockstep}, indent=2))
    else:
        print_table(rows, duration_s)
        print_tracking(rows, lockstep, duration_s)
    return EXIT_OK if all(r["exit"] in (0, 3) for r in rows) else EXIT_FAULT
