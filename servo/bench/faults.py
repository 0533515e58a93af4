"""``endoservo bench faults``: the fault matrix of ``run`` against ``drives-sim`` across
processes (python-can-remote on 127.0.0.1, the server and both programs started here).

Each case starts the pair, lets ``run`` enable the drives, waits `SETTLE_S`, injects its
fault and measures, from outside as an operator would: the exit code, the time from the
injection to the exit, each instrument's last state (``report.json``), and that
``telemetry.mcap`` is complete and its last cycle no earlier than `MCAP_WITHIN_S` before the
injection. The cases: the drives' process killed, the bus server killed, TPDOs dropped by
the drives at 5, 20 and 50 %, a camera that connects and says nothing, a camera whose stamps
are 1e6 s ahead, SIGINT and SIGTERM. What each case should give is in `CASES`; a case that
does not is flagged in the table and makes the exit code 3.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.camera.stream import encode_frame
from servo.config import Config
from servo.errors import EXIT_BAD_INPUT, EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK

from .pair import drives_sim

__all__ = ["CASES", "Case", "main", "run_case"]

SETTLE_S = 1.0  # after the drives are enabled, before the fault
RUN_S = 6.0  # what ``run`` is asked for; a case's fault comes well before its end
MCAP_WITHIN_S = 0.2
HEARTBEAT_TIMEOUT_MS = 500.0  # as the HIL tests: a stall of this machine is not a fault


@dataclass(frozen=True)
class Case:
    """``inject``: what is done after `SETTLE_S` (kill drives-sim or the server, a signal to
    run, nothing); ``drop``: the drives' TPDO drop probability; ``camera``: none, "silent"
    or "future"; ``exit``: the exit codes a correct reaction gives; ``within_s``: the
    longest time from the injection to the exit it may take (None: the run's own end)."""

    name: str
    inject: str = "none"
    drop: float = 0.0
    camera: str = "none"
    exit: tuple[int, ...] = (EXIT_OK,)
    within_s: float | None = 2.0


CASES = (
    Case("drives killed", inject="kill drives", exit=(EXIT_FAULT,)),
    Case("bus server killed", inject="kill server", exit=(EXIT_FAULT,)),
    Case("TPDOs dropped 5 %", drop=0.05, exit=(EXIT_OK, EXIT_FAULT), within_s=None),
    Case("TPDOs dropped 20 %", drop=0.20, exit=(EXIT_OK, EXIT_FAULT), within_s=None),
    # half the TPDOs lost: the enable sequence finds the feedback missing and enables nothing
    Case("TPDOs dropped 50 %", drop=0.50, exit=(EXIT_BAD_INPUT, EXIT_FAULT), within_s=None),
    Case("camera silent", camera="silent", exit=(EXIT_OK,), within_s=None),
    Case("camera stamps 1e6 s ahead", camera="future", exit=(EXIT_OK,), within_s=None),
    Case("SIGINT", inject="SIGINT", exit=(EXIT_INTERRUPTED,)),
    Case("SIGTERM", inject="SIGTERM", exit=(EXIT_INTERRUPTED,)),
)


class _Camera:
    """A stream camera on 127.0.0.1 that ``run`` connects to: "silent" accepts and sends
    nothing, "future" sends frames stamped 1e6 s ahead. Each connection in turn (``run``
    tries the camera once before it starts)."""

    def __init__(self, kind: str, size: tuple[int, int]) -> None:
        self.kind = kind
        self._jpeg = cv2.imencode(".jpg", np.zeros((size[1], size[0], 3), np.uint8))[1]
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._done.is_set():
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            with conn:
                k = 0
                try:
                    while not self._done.wait(1 / 30):
                        if self.kind == "future":
                            conn.sendall(encode_frame(k, time.monotonic() + 1e6,
                                                      self._jpeg.tobytes()))
                            k += 1
                except OSError:
                    continue

    def close(self) -> None:
        self._done.set()
        self._listener.close()
        self._thread.join(5)


def _config_for(config: Config, case: Case) -> Config:
    can = dataclasses.replace(config.can, heartbeat_timeout_ms=max(
        config.can.heartbeat_timeout_ms, HEARTBEAT_TIMEOUT_MS))
    sim = dataclasses.replace(config.sim, drop_tpdo_probability=case.drop)
    return dataclasses.replace(config, can=can, sim=sim)


def run_case(config: Config, case: Case) -> dict:
    """One row of the matrix (see the module's note)."""
    config = _config_for(config, case)
    size = (config.camera.width_px, config.camera.height_px)
    camera = _Camera(case.camera, size) if case.camera != "none" else None
    runner = None
    try:
        with drives_sim(config, "remote") as pair, tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run"
            cam = ["--camera", f"stream://127.0.0.1:{camera.port}"] if camera else []
            runner = subprocess.Popen(
                [sys.executable, "-m", "servo.app.cli", "run", "--config", str(pair.path),
                 "--duration-s", str(RUN_S), "--out", str(out), *cam],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            assert runner.stdout is not None
            started = runner.stdout.readline().startswith("run: ")  # else it ended at start
            if started:
                time.sleep(SETTLE_S)
            injected, injected_wall = time.monotonic(), time.time()
            if not started:
                pass
            elif case.inject == "kill drives":
                pair.drives.kill()
            elif case.inject == "kill server" and pair.server is not None \
                    and pair.server.process is not None:
                pair.server.process.kill()
            elif case.inject in ("SIGINT", "SIGTERM"):
                runner.send_signal(getattr(signal, case.inject))
            _, err = runner.communicate(timeout=60)
            after_s = time.monotonic() - injected
            return _row(case, runner.returncode, after_s, out, injected_wall, err, started)
    finally:
        if runner is not None and runner.poll() is None:
            runner.kill()
            runner.wait()
        if camera is not None:
            camera.close()


def _row(case: Case, code: int, after_s: float, out: Path, injected_wall: float,
         err: str, started: bool) -> dict:
    from servo.record.telemetry import read_messages

    rep = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() \
        else {}
    demand, complete = read_messages(out / "telemetry.mcap", {"/joints/demand"}) \
        if (out / "telemetry.mcap").is_file() else ([], False)
    last_s = demand[-1][1] / 1e9 - injected_wall if demand else float("nan")
    mcap_ok = not started or (complete and last_s >= -MCAP_WITHIN_S)
    ok = code in case.exit and mcap_ok and (case.within_s is None or after_s <= case.within_s)
    return {"case": case.name, "started": started, "exit": code, "expected": list(case.exit),
            "seconds_to_exit": after_s, "states": rep.get("states", {}),
            "hold_reasons": rep.get("hold_reasons", {}), "faults": len(rep.get("faults", [])),
            "missed_feedback": rep.get("missed_feedback"),
            "mcap_complete": complete, "mcap_last_cycle_s": last_s,
            "stderr_lines": len(err.splitlines()),
            "stderr_first": err.strip().splitlines()[0] if err.strip() else "", "ok": ok}


def print_table(rows: list[dict]) -> None:
    print(f"\n{'case':<28}{'exit':>6}{'s to exit':>11}{'last cycle in MCAP':>20}"
          f"{'stderr':>8}  final states")
    for r in rows:
        states = ", ".join(f"{k} {v}" for k, v in r["states"].items()) or \
            ("did not start: " + r["stderr_first"] if not r["started"] else "-")
        flag = "" if r["ok"] else "   << NOT AS EXPECTED"
        print(f"{r['case']:<28}{r['exit']:>6}{r['seconds_to_exit']:>10.2f}s"
              f"{r['mcap_last_cycle_s']:>+18.2f} s{r['stderr_lines']:>8}  {states}{flag}")
    print(f"\n'last cycle in MCAP': its time after the injection (>= -{MCAP_WITHIN_S:g} s "
          f"expected, the recording complete); cases without an injection: after {SETTLE_S:g} "
          f"s of the run")


def main(config: Config, as_json: bool, cases: tuple[Case, ...] = CASES) -> int:
    log = (lambda *a: print(*a, file=sys.stderr)) if as_json else print
    log(f"endoservo bench faults: {len(cases)} cases of run against drives-sim over "
        f"python-can-remote on 127.0.0.1, config {config.source}")
    rows = []
    for case in cases:
        rows.append(run_case(config, case))
        log(f"  {case.name}: exit {rows[-1]['exit']} after {rows[-1]['seconds_to_exit']:.2f} s")
    if as_json:
        print(json.dumps(rows, indent=2))
    else:
        print_table(rows)
    return EXIT_OK if all(r["ok"] for r in rows) else EXIT_FAULT
