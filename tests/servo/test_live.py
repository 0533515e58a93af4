"""``--live``: a WebSocket client speaking Foxglove's protocol sees the recording's channels
advertised and receives their messages while ``sim --realtime`` runs.

The client offers both names of the protocol: ``foxglove.websocket.v1`` and
``foxglove.sdk.v1``, its current name, the one the SDK's server (0.30) accepts; the messages
are the same (the advertise, subscribe and message-data ops read here)."""

import asyncio
import json
import re
import struct
import subprocess
import sys
import time

import pytest
import websockets

from servo.record.cdr import decode


async def _watch(url: str, topics: set[str], seconds: float) -> tuple[dict, dict]:
    """The channels advertised by topic, and the messages received on ``topics``."""
    advertised: dict[str, dict] = {}
    got: dict[str, list] = {t: [] for t in topics}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None) as ws:
        assert ws.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
        ids: dict[int, str] = {}
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        advertised[ch["topic"]] = ch
                        if ch["topic"] in topics:
                            ids[len(ids) + 1] = ch["topic"]
                            subs.append({"id": len(ids), "channelId": ch["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif frame[0] == 0x01:  # a message: op, subscription id, log time, payload
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                got[ids[sub]].append((log_time, bytes(frame[13:])))
    return advertised, got


def test_the_live_view_serves_the_recordings_channels(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "servo.app.cli", "sim", "--realtime", "--camera", "points",
         "--duration-s", "12", "--no-baseline", "--live", "0", "--out", str(tmp_path / "o")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = None
    for line in proc.stdout:
        if found := re.search(r"live: Foxglove on (ws://127\.0\.0\.1:\d+)", line):
            url = found.group(1)
            break
    assert url, proc.stderr.read()[-1500:]
    topics = {"/joints/actual", "/left/estimate/tip", "/left/supervisor"}
    advertised, got = asyncio.run(_watch(url, topics, 6.0))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-1500:]
    # every channel of the recording, with its ROS 2 schema
    assert {"/joints/demand", "/joints/actual", "/left/teleop_target", "/left/tip_true",
            "/left/estimate/tip", "/left/estimate", "/rosout",
            "/right/supervisor"} <= set(advertised)
    joints = advertised["/joints/actual"]
    assert (joints["encoding"], joints["schemaName"], joints["schemaEncoding"]) == (
        "cdr", "sensor_msgs/msg/JointState", "ros2msg")
    # messages as they come: the joints at the control rate, the estimates at the camera's
    stamps = [t for t, _ in got["/joints/actual"]]
    assert len(stamps) > 250 * 4 and (stamps[-1] - stamps[0]) / 1e9 > 4
    assert decode("sensor_msgs/msg/JointState", got["/joints/actual"][-1][1]).name[0] == \
        "left/insertion"
    assert len(got["/left/estimate/tip"]) > 30 * 3
    pose = decode("geometry_msgs/msg/PoseWithCovarianceStamped", got["/left/estimate/tip"][-1][1])
    assert pose.header.frame_id == "endoscope_optical"  # metres, in the optical frame


def test_live_needs_real_time_and_the_recording(tmp_path, capsys):
    from servo.app.cli import main

    assert main(["sim", "--camera", "points", "--live", "0", "--out", str(tmp_path)]) == 2
    assert "--live needs --realtime" in capsys.readouterr().err
    assert main(["sim", "--realtime", "--no-record", "--camera", "points", "--live", "0",
                 "--out", str(tmp_path)]) == 2
    assert "not with --no-record" in capsys.readouterr().err


@pytest.fixture
def busy_port():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def test_a_live_port_in_use_is_said(tmp_path, busy_port):
    done = subprocess.run(
        [sys.executable, "-m", "servo.app.cli", "sim", "--realtime", "--camera", "points",
         "--duration-s", "2", "--no-baseline", "--live", str(busy_port),
         "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2  # bad input: said before anything starts
    assert f"port {busy_port} on 127.0.0.1 is in use" in done.stderr, done.stderr[-1500:]
