"""``endoservo bench teleop``: the same master, over UDP and over ROS 2, moves the tip alike.

A master device in this process streams one path to ``sim --realtime --camera points``
at `RATE_HZ`: each instrument's tip from its start around a circle of `RADIUS_MM` in the
camera's x-y plane, one turn every `TURN_S`, with the deadman held. Over UDP it sends the
JSON datagrams of ``--teleop udp``; over ROS 2 it is a Cyclone DDS participant writing
``/NAME/tip_command`` (geometry_msgs/PointStamped, metres) and ``/NAME/enable`` to
``--teleop ros2``. The path starts when the run says it listens (and, over ROS 2, once the
run's readers are matched), so both transports drive the same path from the same point of
the run. `RUNS` runs each, taken in turn, print each instrument's tracking RMS (3d, the
run's own figure) and the medians side by side; the ratio ROS 2 / UDP is the figure (the
target: within the runs' own spread of 1).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from servo.app.sim import start_homes
from servo.config import Config, format_config

__all__ = ["main", "run"]

RATE_HZ = 100.0
RADIUS_MM = 2.0
TURN_S = 4.0
DURATION_S = 12.0  # of each run
RUNS = 3  # per transport
DOMAIN = 41  # the DDS domain the runs use
START_TIMEOUT_S = 60.0


def _path(home: np.ndarray, t: float) -> np.ndarray:
    """The target at ``t`` s into the path: from ``home`` around the circle (mm)."""
    w = 2 * math.pi * t / TURN_S
    return home + RADIUS_MM * np.array([1 - math.cos(w), math.sin(w), 0.0])


class _Master:
    """The path streamed until `stop`, from `begin` on."""

    def __init__(self, homes: dict[str, np.ndarray]) -> None:
        self.homes, self.sent = homes, 0
        self.stop = threading.Event()

    def stream(self, send) -> None:
        t0 = time.monotonic()
        k = 0
        while not self.stop.is_set():
            t = k / RATE_HZ
            for name, home in self.homes.items():
                send(name, k, _path(home, t))
                self.sent += 1
            k += 1
            time.sleep(max(0.0, t0 + k / RATE_HZ - time.monotonic()))


def _udp_sender(port: int):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(name: str, k: int, tip: np.ndarray) -> None:
        sock.sendto(json.dumps({"seq": k + 1, "time": k / RATE_HZ, "instrument": name,
                                "tip_mm": tip.tolist(), "enable": True}).encode(),
                    ("127.0.0.1", port))
    return send, sock.close


@functools.cache
def _ros2_sender(names: tuple[str, ...]):
    """The ROS 2 master: a participant of this process's, made once (a domain's
    configuration is the process's to set once)."""
    from cyclonedds.domain import Domain, DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.qos import Policy, Qos
    from cyclonedds.topic import Topic

    from servo.ros2 import messages as m
    from servo.ros2.peer import CAMERA_FRAME, cyclone_config

    domain = Domain(DOMAIN, cyclone_config(False))
    dp = DomainParticipant(DOMAIN)
    qos = Qos(Policy.Reliability.Reliable(max_blocking_time=100_000_000),
              Policy.History.KeepLast(10), Policy.Durability.Volatile,
              Policy.DataRepresentation(use_cdrv0_representation=True))
    writers = {n: (DataWriter(dp, Topic(dp, f"rt/{n}/tip_command", m.PointStamped, qos=qos),
                              qos=qos),
                   DataWriter(dp, Topic(dp, f"rt/{n}/enable", m.Bool, qos=qos), qos=qos))
               for n in names}

    def matched() -> bool:
        return all(len(w.get_matched_subscriptions()) > 0 for pair in writers.values()
                   for w in pair)

    def send(name: str, k: int, tip: np.ndarray) -> None:
        command, enable = writers[name]
        enable.write(m.Bool(True))
        command.write(m.PointStamped(m.Header(m.time_of(time.time_ns()), CAMERA_FRAME),
                                     m.Point(*(float(v) * 1e-3 for v in tip))))

    send.keep = (domain, dp)  # type: ignore[attr-defined]  # (alive with the sender)
    return send, matched


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def one(config: Config, transport: str, tmp: Path) -> dict:
    """One run over ``transport`` ("udp" or "ros2"): the run's report."""
    path = tmp / "teleop.toml"
    path.write_text(format_config(dataclasses.replace(
        config, ros2=dataclasses.replace(config.ros2, domain_id=DOMAIN))))
    out = tmp / transport
    port = _free_port()
    master = _Master(start_homes(config))
    close = None
    matched = None
    if transport == "udp":
        send, close = _udp_sender(port)
    else:
        send, matched = _ros2_sender(tuple(master.homes))
    cmd = [sys.executable, "-m", "servo.app.cli", "sim", "--realtime", "--teleop", transport,
           "--camera", "points", "--no-baseline", "--quiet", "--duration-s", str(DURATION_S),
           "--config", str(path), "--out", str(out)] \
        + (["--udp-port", str(port)] if transport == "udp" else [])
    sim = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    streamer = threading.Thread(target=master.stream, args=(send,), daemon=True)
    try:
        assert sim.stdout is not None
        end = time.monotonic() + START_TIMEOUT_S
        for line in sim.stdout:  # the run listens from this line on
            if line.startswith("sim: teleop on"):
                break
        while matched is not None and not matched() and time.monotonic() < end:
            time.sleep(0.01)
        streamer.start()
        _, err = sim.communicate(timeout=DURATION_S + START_TIMEOUT_S)
        if sim.returncode != 0:
            raise RuntimeError(f"sim over {transport} failed: {err.strip()[-800:]}")
    finally:
        master.stop.set()
        if streamer.is_alive():
            streamer.join()
        if sim.poll() is None:
            sim.kill()
        if close is not None:
            close()
    rep = json.loads((out / "report.json").read_text())
    rep["master_sent"] = master.sent
    return rep


def run(config: Config, runs: int = RUNS) -> dict:
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(runs):
            for transport in (("udp", "ros2") if k % 2 == 0 else ("ros2", "udp")):
                rep = one(config, transport, Path(tmp))
                rows.append({"transport": transport, "run": k,
                             "tracking_rms_mm": {e["name"]: e["tracking_rms_mm"]["3d"]
                                                 for e in rep["instruments"]},
                             "accepted": rep["teleop"].get("accepted"),
                             "sent": rep["master_sent"],
                             "overruns": rep["loop"]["overruns"]})
    names = list(rows[0]["tracking_rms_mm"])
    med = {t: {n: float(np.median([r["tracking_rms_mm"][n] for r in rows
                                   if r["transport"] == t])) for n in names}
           for t in ("udp", "ros2")}
    spread = {t: {n: [float(f(r["tracking_rms_mm"][n] for r in rows if r["transport"] == t))
                      for f in (min, max)] for n in names} for t in ("udp", "ros2")}
    return {"rate_hz": RATE_HZ, "radius_mm": RADIUS_MM, "turn_s": TURN_S, "runs": rows,
            "median_tracking_rms_mm": med, "range_tracking_rms_mm": spread,
            "ratio_ros2_over_udp": {n: med["ros2"][n] / med["udp"][n] for n in names}}


def main(config: Config, as_json: bool) -> int:
    r = run(config)
    if as_json:
        print(json.dumps(r, indent=2))
        return 0
    names = list(r["ratio_ros2_over_udp"])
    print(f"\na master at {r['rate_hz']:.0f} Hz: each tip around a {r['radius_mm']:g} mm "
          f"circle every {r['turn_s']:g} s, sim --realtime --camera points")
    print(f"{'transport':<10}{'run':>4}" + "".join(f"{n + ' RMS 3d':>18}" for n in names)
          + f"{'accepted':>10}{'overruns':>10}")
    for row in r["runs"]:
        print(f"{row['transport']:<10}{row['run']:>4}"
              + "".join(f"{row['tracking_rms_mm'][n]:>16.3f}mm" for n in names)
              + f"{row['accepted']:>10}{row['overruns']:>10}")
    for t in ("udp", "ros2"):
        print(f"{'median ' + t:<14}" + "".join(
            f"{r['median_tracking_rms_mm'][t][n]:>16.3f}mm" for n in names)
            + "   range " + ", ".join(f"{lo:.3f}-{hi:.3f}" for lo, hi in (
                r["range_tracking_rms_mm"][t][n] for n in names)))
    print("ROS 2 / UDP, median tracking: " + ", ".join(
        f"{n} {r['ratio_ros2_over_udp'][n]:.3f}" for n in names))
    return 0
