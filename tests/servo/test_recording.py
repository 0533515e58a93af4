from types import SimpleNamespace

import can
import cv2
import numpy as np
import pytest

from servo.errors import WorkerError
from servo.record import recording
from servo.record.recording import RunRecording, _floats
from servo.record.telemetry import read_messages
from servo.supervisor import ServoState


def _jpeg(value: int) -> bytes:
    return cv2.imencode(".jpg", np.full((48, 64, 3), value, np.uint8))[1].tobytes()


def test_what_the_run_records_reaches_the_files_in_order(tmp_path):
    ns0 = 1_700_000_000_000_000_000
    rec = RunRecording(tmp_path, ["left", "right"], "x = 1\n", {"seed": 1}, 30.0, ns0)
    sent = []
    for k in range(400):  # more than a batch: records and frames interleave across batches
        rec.time_s = k * 0.004
        demand = np.array([[10.0 + k, 0.1, 0.2], [11.0, -0.1, 0.3]])
        rec.mcap.cycle(rec.time_s, demand, demand + 0.5, [np.array([1.0, 2.0, 30.0]), None])
        for msg in (can.Message(arbitration_id=0x201, data=bytes([k % 256, 1, 2, 3, 4, 5]),
                                is_extended_id=False, channel="bus0"),
                    can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True,
                                is_remote_frame=True, dlc=2, channel="bus0"),
                    can.Message(is_error_frame=True, arbitration_id=0x20000004, dlc=8,
                                data=bytes(8), channel="bus0")):
            rec.can.on_message_received(msg)
            sent.append((rec.time_s, msg))
    sups = [SimpleNamespace(state=ServoState.HOLD, transitions=[]),
            SimpleNamespace(state=ServoState.FAULT, transitions=[(0, 0, 0, "drive 3: EMCY")])]
    rec.mcap.supervisors(1.6, sups)
    rec.mcap.supervisors(1.604, sups)  # no change: nothing new
    rec.mcap.event(1.7, "warn", "teleop", "dropped 2 datagrams")
    rec.mcap.image_jpeg(1.7, _jpeg(100))
    rec.annotated_jpeg(1.71, _jpeg(200))
    rec.annotated_jpeg(1.75, _jpeg(50))
    with pytest.raises(ValueError, match="level"):
        rec.mcap.event(1.8, "loud", "x", "y")
    rec.close()
    assert rec.video_frames == 2

    demand, complete = read_messages(tmp_path / "telemetry.mcap", {"/joints/demand"})
    assert complete and len(demand) == 400
    assert [t for _, t, _, _ in demand] == [ns0 + round(k * 0.004 * 1e9) for k in range(400)]
    topics = [m[0] for m in read_messages(tmp_path / "telemetry.mcap")[0]]
    assert topics.count("/left/supervisor") == topics.count("/right/supervisor") == 1
    assert topics.count("/camera/image") == 1 and topics.count("/camera/annotated") == 2
    assert topics.count("/left/teleop_target") == 400
    assert "/right/teleop_target" not in topics
    frames = list(can.LogReader(str(tmp_path / "can.log")))
    assert len(frames) == len(sent)
    for got, (t, msg) in zip(frames, sent, strict=True):
        assert got.timestamp == pytest.approx(ns0 / 1e9 + t, abs=2e-6)
        assert (got.is_remote_frame, got.is_error_frame) == (msg.is_remote_frame,
                                                             msg.is_error_frame)
        if not msg.is_error_frame:  # candump writes an error frame as its class, not its id
            assert (got.arbitration_id, got.is_extended_id) == (msg.arbitration_id,
                                                                msg.is_extended_id)
        if not (msg.is_remote_frame or msg.is_error_frame):
            assert bytes(got.data) == bytes(msg.data)
    video = cv2.VideoCapture(str(tmp_path / "annotated.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 2


def test_a_writer_that_cannot_write_says_why(tmp_path):
    (tmp_path / "telemetry.mcap").mkdir()  # where the file should go
    rec = RunRecording(tmp_path, ["left"], "", {}, 30.0)
    with pytest.raises(WorkerError, match="recording failed: IsADirectoryError"):
        for k in range(100000):  # the failure comes back with a later batch, or at close
            rec.mcap.cycle(k * 0.004, np.zeros((1, 3)), np.zeros((1, 3)), [None])
        rec.close()


def test_a_writer_that_died_is_reported_with_its_exit_code(tmp_path):
    rec = RunRecording(tmp_path, ["left"], "", {}, 30.0)
    rec._process.kill()
    rec._process.join()
    with pytest.raises(WorkerError, match=r"writer process (is gone|died) \(exit code -9\)"):
        for k in range(100000):
            rec.mcap.cycle(k * 0.004, np.zeros((1, 3)), np.zeros((1, 3)), [None])
        rec.close()


def test_the_cycles_values_are_taken_as_numpy_takes_them():
    rows = np.array([[20.0, 0.1, -0.2], [21.0, 0.2, 0.3]])
    for values in (rows, list(rows), rows[0], rows.tolist(), [rows[0], None][:1],
                   np.array([1, 2, 3]), [np.array([1, 2, 3]), np.array([4.0, 5.0, 6.0])],
                   (1.5, 2, 3)):
        got = _floats(values)
        assert got == np.asarray(values, float).tolist()
        assert all(type(v) is float for v in np.ravel(got).tolist())


def test_a_run_waits_while_the_writer_is_behind_and_hears_when_it_is_gone(tmp_path,
                                                                            monkeypatch):
    monkeypatch.setattr(recording, "OUTBOX_BATCHES", 1)  # each batch waits for the last
    rec = RunRecording(tmp_path / "a", ["left"], "", {}, 30.0)
    for k in range(3 * recording.BATCH_ITEMS):
        rec.mcap.cycle(k * 0.004, np.zeros((1, 3)), np.zeros((1, 3)), [None])
    rec.close()
    messages, complete = read_messages(tmp_path / "a" / "telemetry.mcap", {"/joints/demand"})
    assert complete and len(messages) == 3 * recording.BATCH_ITEMS
    monkeypatch.setattr(recording, "OUTBOX_BATCHES", 0)  # never room: the run waits
    rec = RunRecording(tmp_path / "b", ["left"], "", {}, 30.0)
    rec._process.kill()
    rec._process.join()
    with pytest.raises(WorkerError, match=r"writer process is gone \(exit code -9\)"):
        for k in range(recording.BATCH_ITEMS):
            rec.mcap.cycle(k * 0.004, np.zeros((1, 3)), np.zeros((1, 3)), [None])


def test_frames_from_a_notifier_thread_are_all_logged_with_their_channel(tmp_path):
    import threading

    rec = RunRecording(tmp_path, ["left"], "", {}, 30.0)
    count = 6000

    def notifier():  # a bus's receive thread, as python-can's Notifier calls the listener
        for k in range(count):
            rec.can.on_message_received(can.Message(
                arbitration_id=0x181 + (k % 6), data=k.to_bytes(4, "little"),
                is_extended_id=False, channel="vcan0" if k < count // 2 else "vcan1"))

    thread = threading.Thread(target=notifier)
    thread.start()
    k = 0
    while thread.is_alive():  # the run's own records meanwhile, batches going out
        rec.mcap.cycle(k * 0.004, np.zeros((1, 3)), np.zeros((1, 3)), [None])
        k += 1
    thread.join()
    rec.close()
    frames = list(can.LogReader(str(tmp_path / "can.log")))
    assert [int.from_bytes(bytes(f.data), "little") for f in frames] == list(range(count))
    assert [f.channel for f in frames] == ["vcan0"] * (count // 2) + ["vcan1"] * (count // 2)


def test_the_can_log_is_what_python_can_writes_for_the_same_frames(tmp_path):
    """Written from the packed frames, byte for byte what python-can's candump writer makes of
    the messages themselves:
    standard, extended, remote and error frames, sent and received, an empty one, a stamp
    earlier than the first, and channels named, numbered and absent."""
    from servo.record.candump import FRAME, FrameLog, frame_flags

    frames = [
        (can.Message(timestamp=10.5, arbitration_id=0x181, data=bytes([1, 2, 0xAB]),
                     is_extended_id=False, is_rx=True), "bus0"),
        (can.Message(timestamp=10.25, arbitration_id=0x1ABCDE, data=b"", is_extended_id=True,
                     is_rx=False), "bus0"),  # earlier than the first: written as the first
        (can.Message(timestamp=11.0, arbitration_id=0x601, is_remote_frame=True, dlc=4,
                     is_extended_id=False, is_rx=False), "2"),
        (can.Message(timestamp=11.5, is_error_frame=True, arbitration_id=0x20000004, dlc=8,
                     data=bytes(range(8)), is_rx=True), None),
        (can.Message(timestamp=12.0, arbitration_id=0x80, data=b"", is_extended_id=False,
                     is_rx=True), 3)]
    reference = can.Logger(str(tmp_path / "reference.log"))
    ours = FrameLog(tmp_path / "ours.log")
    for msg, channel in frames:
        reference.on_message_received(can.Message(
            timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=msg.data,
            channel=channel, is_rx=msg.is_rx))
        ours.write(FRAME.pack(msg.timestamp, msg.arbitration_id, frame_flags(msg),
                               msg.dlc, bytes(msg.data)), channel)
    reference.stop()
    ours.close()
    expected = (tmp_path / "reference.log").read_bytes()
    assert (tmp_path / "ours.log").read_bytes() == expected
    assert expected.count(b"\n") == len(frames) and b"can2 601#R T" in expected


def test_each_frame_is_packed_with_its_kind_its_stamp_and_its_channel(tmp_path):
    """The bus's listener packs what `frame_flags` says of each kind of frame (the 16 of
    extended, remote, error and received), stamped with the run's clock, in runs of one
    channel."""
    from itertools import product

    from servo.record.candump import FRAME, frame_flags
    from servo.record.records import CanFrames, Channel

    rec = RunRecording(tmp_path, ["left"], "", {}, 30.0)
    sent = []
    for k, (ext, remote, error, rx) in enumerate(product((False, True), repeat=4)):
        msg = can.Message(arbitration_id=0x1ABCDE if ext else 0x181, is_extended_id=ext,
                          is_remote_frame=remote, is_error_frame=error, is_rx=rx,
                          data=b"" if remote else bytes([k, 1, 2]), dlc=3)
        rec.time_s = 0.004 * k
        channel = "vcan0" if k < 10 else "vcan1"
        rec.can.frame(msg, channel)
        sent.append((rec.start_ns / 1e9 + rec.time_s, msg.arbitration_id, frame_flags(msg),
                     msg.dlc, bytes(msg.data).ljust(8, b"\0"), channel))
    rec._take_frames()  # into the batch, as a batch is sent
    records = [r for r in rec._batch if isinstance(r, Channel | CanFrames)]
    assert all(isinstance(c, Channel) and isinstance(d, CanFrames)
               for c, d in zip(records[::2], records[1::2], strict=True))
    runs = [(channel.name, list(FRAME.iter_unpack(data.data)))
            for channel, data in zip(records[::2], records[1::2], strict=True)]
    rec.close()
    assert [channel for channel, _ in runs] == ["vcan0", "vcan1"]
    assert [f + (channel,) for channel, frames in runs for f in frames] == sent
    assert {f[2] for f in sent} == set(range(16))


def _record_cycles(rec, cycles: int, start: int = 0) -> None:
    for k in range(start, start + cycles):
        rec.time_s = k * 0.004
        rec.mcap.cycle(rec.time_s, np.full((1, 3), float(k)), np.zeros((1, 3)), [None])
        rec.can.on_message_received(can.Message(arbitration_id=0x181,
                                                data=k.to_bytes(4, "little"),
                                                is_extended_id=False))


def _wait_for(path, timeout_s: float = 20.0) -> bool:
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists():
            return True
        time.sleep(0.05)
    return False


def test_a_holding_writer_writes_nothing_until_released_then_everything_in_order(tmp_path):
    import time

    live = RunRecording(tmp_path / "live", ["left"], "", {}, 30.0)
    held = RunRecording(tmp_path / "held", ["left"], "", {}, 30.0, hold=True)
    for rec in (live, held):
        _record_cycles(rec, 300)  # several batches
        rec.mcap.event(1.2, "info", "x", "y")  # a batch goes out (it is older than 0.1 s)
    # the live writer writes as the batches come: the held one has written nothing by then
    assert _wait_for(tmp_path / "live" / "can.log")
    time.sleep(0.5)
    assert not (tmp_path / "held" / "can.log").exists()
    held.release()
    assert not held.holding
    _record_cycles(held, 100, start=300)  # after the release: written as they come
    for rec in (live, held):
        rec.close()
    frames = list(can.LogReader(str(tmp_path / "held" / "can.log")))
    assert [int.from_bytes(bytes(f.data), "little") for f in frames] == list(range(400))
    demand, complete = read_messages(tmp_path / "held" / "telemetry.mcap", {"/joints/demand"})
    assert complete and len(demand) == 400
    assert [t for _, t, _, _ in demand] == sorted(t for _, t, _, _ in demand)
    assert len(list(can.LogReader(str(tmp_path / "live" / "can.log")))) == 300


def test_a_holding_writer_past_its_limit_writes_as_it_goes(tmp_path):
    rec = RunRecording(tmp_path, ["left"], "", {}, 30.0, hold=True, hold_max_bytes=2000)
    _record_cycles(rec, 300)
    rec.mcap.event(1.2, "info", "x", "y")
    assert _wait_for(tmp_path / "can.log"), "the writer still holds past its limit"
    rec.close()
    frames = list(can.LogReader(str(tmp_path / "can.log")))
    assert [int.from_bytes(bytes(f.data), "little") for f in frames] == list(range(300))


def test_a_run_that_dies_while_its_writer_holds_still_gets_its_files(tmp_path):
    rec = RunRecording(tmp_path, ["left"], "", {}, 30.0, hold=True)
    _record_cycles(rec, 300)
    rec._send()
    rec._outbox.put(None)  # the sender sends what it has, then stops
    rec._sender.join(10.0)
    rec._data.close()  # as when the run's process is gone: the writer sees the pipe end
    rec._process.join(30.0)
    assert rec._process.exitcode == 0
    frames = list(can.LogReader(str(tmp_path / "can.log")))
    assert [int.from_bytes(bytes(f.data), "little") for f in frames] == list(range(300))
    demand, complete = read_messages(tmp_path / "telemetry.mcap", {"/joints/demand"})
    assert complete and len(demand) == 300


def test_an_estimate_reaches_the_file_as_the_recorder_itself_writes_it(tmp_path):
    """The run's process sends an estimate's fields as plain values: the messages in the
    file are those `Recorder.estimate` writes from the `PoseEstimate`, byte for byte."""
    from estimator.track import EstimateReason, PointStatus, PoseEstimate
    from servo.record.telemetry import Recorder

    rng = np.random.default_rng(3)
    cov = rng.normal(size=(3, 3))
    # not symmetric, so that a transposed matrix shows
    e = PoseEstimate(np.array([12.0, 0.3, -0.4]), cov, np.array([1.0, -2.0, 35.0]),
                     cov + np.diag([1.0, 2.0, 3.0]) + np.triu(cov), 0.41,
                     (PointStatus.USED,) * 3, False, EstimateReason.OK, 4, 2.345)
    args = (2.4, 0, e, np.array([12.1, 0.31, -0.38]),
            np.array([[100.0, 200.0], [np.nan, np.nan], [300.5, 400.25]]), np.full(3, 0.5), 7)
    ns0 = 1_700_000_000_000_000_000
    rec = RunRecording(tmp_path / "run", ["left"], "", {}, 30.0, ns0)
    rec.mcap.estimate(*args)
    rec.close()
    with Recorder(tmp_path / "direct.mcap", ["left"], start_ns=ns0) as direct:
        direct.estimate(*args)
    topics = {"/left/estimate", "/left/estimate/tip"}
    sent, _ = read_messages(tmp_path / "run" / "telemetry.mcap", topics)
    expected, _ = read_messages(tmp_path / "direct.mcap", topics)
    assert len(sent) == 2 and sent == expected


def test_waiting_for_the_writer_to_start_returns_once_it_has_or_says_why_it_cannot(tmp_path):
    rec = RunRecording(tmp_path / "ok", ["left"], "", {}, 30.0)
    rec.wait_ready()
    assert rec.ready
    rec.close()  # its start-up's word taken, the last one still comes
    assert rec.closed and rec.writer_cpu_s >= 0
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "telemetry.mcap").mkdir()
    bad = RunRecording(tmp_path / "bad", ["left"], "", {}, 30.0)
    with pytest.raises(WorkerError, match="recording failed: IsADirectoryError"):
        bad.wait_ready()
    with pytest.raises(WorkerError):
        bad.close()
