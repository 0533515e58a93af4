"""Hardware-in-the-loop across processes: python-can-remote on 127.0.0.1, the simulated
drives in `endoservo drives-sim`, the drive client here, paced by the wall clock."""

import math
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.can import FaultKind
from drivers.can.bus import RemoteServer, connect_network, open_bus
from drivers.can.drive import DriveGroup
from servo.config import load_config
from tests.conftest import ROOT


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hil_config(tmp_path, heartbeat_timeout_ms: float | None = None,
               transport: str = "remote", realtime_priority: int = 0):
    """configs/hil.toml on a free loopback port of ``transport`` ("remote": a
    python-can-remote server's channel; "udp_multicast": hil.toml's own group), written to
    ``tmp_path``: (path, config); with ``heartbeat_timeout_ms`` the heartbeat timeout
    replaced. ``realtime_priority``: 0 here unless a test asks (the tests are about the
    path, and a test calling ``run`` in its own process would keep the policy's threads)."""
    text = (ROOT / "configs" / "hil.toml").read_text()
    if heartbeat_timeout_ms is not None:
        text = text.replace("heartbeat_timeout_ms = 125.0",
                            f"heartbeat_timeout_ms = {heartbeat_timeout_ms}")
    eds = (ROOT / "configs" / "drives" / "endoservo_csp_drive.eds").as_posix()
    text = text.replace('eds = "drives/endoservo_csp_drive.eds"', f'eds = "{eds}"')
    text, n = re.subn(r"(?m)^realtime_priority = \d+", f"realtime_priority = {realtime_priority}",
                      text)
    assert n == 1
    port = _free_port()
    if transport == "remote":
        text, n = re.subn(r'(?m)^interface = "udp_multicast"(.*)\nchannel = "[^"]*"',
                          f'interface = "remote"\\1\nchannel = "ws://127.0.0.1:{port}/"', text)
        text = re.sub(r"(?m)^\[can\.options\].*\nport = \d+.*\n", "", text)
    else:
        text, n = re.subn(r"(?m)^port = 43113", f"port = {port}", text)
    assert n == 1, "configs/hil.toml's [can] is not as this fixture expects"
    path = tmp_path / "hil.toml"
    path.write_text(text)
    return path, load_config(path)


@pytest.fixture
def hil(tmp_path, no_gc_pauses):
    """The HIL config on a free loopback port, the server, and drives-sim running.

    Over python-can-remote, three processes on this machine's two cores, heartbeats have
    been seen up to ~190 ms apart when the test process had run other suites before (125 ms
    is the configured timeout). These tests are about the cross-process path; the heartbeat
    supervision itself is tested in process (test_can_drives), so here it allows 500 ms."""
    path, config = hil_config(tmp_path, heartbeat_timeout_ms=500.0)
    with RemoteServer(config.bus):
        proc = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "drives-sim",
                                 "--config", str(path)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            line = proc.stdout.readline()
            assert line.startswith("drives-sim: 6 drives"), (line, proc.stderr.read())
            network = connect_network(open_bus(config.bus))
            group = DriveGroup(network, list(config.drives), config.can, clock=time.monotonic)
            yield config, group, proc
            group.close()
            network.disconnect()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _paced(group, targets_at, cycles, period_s, on_cycle=None):
    """Fixed rate on absolute deadlines, without a catch-up burst after a stall (deadlines
    more than a period past are dropped, as `FixedRateLoop` does: a burst of SYNCs would
    only queue up behind the stall in the other processes); returns (feedbacks, start
    times, durations)."""
    feedbacks, starts, durations = [], [], []
    deadline = time.monotonic()
    for k in range(cycles):
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period_s:
            deadline = time.monotonic()
        deadline += period_s
        start = time.monotonic()
        fb = group.cycle(targets_at(k))
        durations.append(time.monotonic() - start)
        starts.append(start)
        feedbacks.append(fb)
        if on_cycle is not None and on_cycle(k, fb):
            break
    return feedbacks, np.array(starts), np.array(durations)


def late_cycles_not_explained(missed_by_cycle, starts, durations, stalls) -> list[int]:
    """The cycles whose feedback was late (their missed count rose) without the machine
    stalling during them or in the 20 ms before."""
    rises = np.nonzero(np.diff(np.concatenate([[0], missed_by_cycle])))[0]
    return [int(k) for k in rises
            if not stalls.during(starts[k] - 0.02, starts[k] + durations[k])]


def test_enable_2000_csp_cycles_at_250_hz_disable(hil, host_stalls):
    config, group, proc = hil
    fb = group.start()
    q0 = fb.positions.copy()
    period = config.period_s
    amplitude = np.array([2.0, 0.3, 0.2, 2.0, 0.3, 0.2])
    missed = []

    def targets(k):
        return q0 + amplitude * math.sin(2 * math.pi * 0.5 * k * period)

    feedbacks, starts, durations = _paced(
        group, targets, 2000, period, lambda k, fb: missed.append(group.missed_feedback))
    stalls = host_stalls.stop()
    assert not any(f.faults for f in feedbacks), [f.faults for f in feedbacks if f.faults]
    # a cycle whose TPDOs cross three processes later than the 20 ms timeout is counted and
    # tolerated (five in a row would be a fault, and there is none). Nearly every late one
    # seen here came with the whole machine stalling (tens of ms, `HostStalls`); a few in
    # 2000 (0.25 %) are allowed without, for the three processes contending for two cores
    # while the watcher, asleep, sees nothing
    unexplained = late_cycles_not_explained(missed, np.array(starts), np.array(durations),
                                            host_stalls)
    assert len(unexplained) <= 5, (unexplained, group.missed_feedback, stalls)
    # positions: each TPDO reports the motor after it followed the previous target. Near a
    # stall the feedback is the last received, which may answer an earlier SYNC (TPDOs
    # carry no SYNC count: a late one is the drive's newest state, as in any process
    # image), so the check takes the cycles with no stall and no late cycle in 100 ms
    rises = np.nonzero(np.diff(np.concatenate([[0], missed])))[0]
    # (after the first second, the drives' start-up; at least 250 such cycles are needed:
    # 350 of 1000 were once seen with a package install loading both cores)
    fresh = [k for k in range(250, 2000)
             if not host_stalls.during(starts[k] - 0.1, starts[k] + durations[k])
             and not np.any((rises <= k) & (rises > k - 25))]
    assert len(fresh) >= 250, len(fresh)
    errors = np.array([np.abs(feedbacks[k].positions - targets(k)) for k in fresh])
    assert errors[:, [0, 3]].max() < 0.02  # mm
    assert errors[:, [1, 2, 4, 5]].max() < 0.005  # rad
    # timing: the rate held, and the round trip over two processes fits in the period
    # (1.6 ms of the 4 here, median; 3.3 ms with two other processes loading both cores,
    # where half the period would fail a sound loop)
    periods = np.diff(starts)
    assert abs(np.median(periods) - period) < 0.05 * period
    assert np.median(durations) < period
    print(f"HIL: cycle round trip median {np.median(durations) * 1e6:.0f} us, "
          f"p99 {np.percentile(durations, 99) * 1e6:.0f} us; period median "
          f"{np.median(periods) * 1e3:.3f} ms")
    group.close()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0
    out = proc.stdout.read()
    syncs = int(out.split("stopped after ")[1].split()[0])
    assert syncs >= 2000


def test_drives_sim_killed_mid_run_faults_without_hanging(hil):
    config, group, proc = hil
    fb = group.start()
    q0 = fb.positions.copy()
    killed_at = []

    def on_cycle(k, fb):
        if k == 50:
            proc.kill()
            killed_at.append(k)
        return bool(fb.faults)

    feedbacks, _, _ = _paced(group, lambda k: q0, 200, config.period_s, on_cycle)
    faults = feedbacks[-1].faults
    assert killed_at and faults, "no fault after the drives died"
    assert len(feedbacks) - 1 - killed_at[0] <= config.can.max_missed_feedback + 2
    assert {f.kind for f in faults} <= {FaultKind.FEEDBACK_MISSING, FaultKind.HEARTBEAT_LOST}
    # The drives die in the middle of a cycle: some may have sent that cycle's TPDO and so
    # reach the run of misses one cycle later than the others. Each fault names its own node.
    missing = [f for f in faults if f.kind is FaultKind.FEEDBACK_MISSING]
    assert missing, faults
    for f in missing:
        runs = config.can.max_missed_feedback
        assert (f"node {f.node_id}: feedback TPDOs missing: {runs} cycles in a row "
                f"without TPDO {0x180 + f.node_id:#x}") in str(f)
    t0 = time.monotonic()
    group.close()  # must not hang on drives that are gone
    assert time.monotonic() - t0 < 2.0
