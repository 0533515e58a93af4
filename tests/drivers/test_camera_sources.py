"""Camera sources: the loopback frame stream (and what it refuses), image folders, specs."""

import socket
import struct
import threading
import time

import cv2
import numpy as np
import pytest

from drivers.camera import CameraError, open_camera
from drivers.camera.stream import HEADER, MAGIC, encode_frame
from drivers.sim.camera_stream import FrameServer


def jpeg(value=128, shape=(48, 64, 3)):
    return cv2.imencode(".jpg", np.full(shape, value, np.uint8))[1].tobytes()


def test_frames_cross_the_stream_with_index_and_capture_time():
    server = FrameServer()
    host, port = server.address
    with open_camera(f"stream://{host}:{port}") as cam:
        deadline = time.monotonic() + 5
        while not server.connected and time.monotonic() < deadline:
            time.sleep(0.01)
        for k in range(3):
            assert server.send(k, 100.0 + k, jpeg(50 * k))
        frames = [cam.read(2.0) for _ in range(3)]
        assert [f.index for f in frames] == [0, 1, 2]
        assert [f.capture_s for f in frames] == [100.0, 101.0, 102.0]
        assert [abs(int(f.image.mean()) - 50 * k) <= 1 for k, f in enumerate(frames)] == [True] * 3
        assert cam.read(0.05) is None  # nothing more: None, not an error
        for k in range(5):
            server.send(10 + k, 200.0 + k, jpeg())
        time.sleep(0.2)
        newest = cam.latest(1.0)
        assert newest.index == 14 and cam.dropped == 4
    server.close()


def raw_server(payload: bytes):
    """A listening socket that sends ``payload`` to its first client, then closes."""
    listener = socket.create_server(("127.0.0.1", 0))

    def serve():
        conn, _ = listener.accept()
        conn.sendall(payload)
        time.sleep(0.3)
        conn.close()
        listener.close()

    threading.Thread(target=serve, daemon=True).start()
    return listener.getsockname()[1]


@pytest.mark.parametrize("payload, message", [
    (b"HTTP/1.1 200 OK\r\n" + bytes(32), "not an endoservo frame stream"),
    (HEADER.pack(MAGIC, 1, 0, 1.0, 0, 0), "length 0"),
    (HEADER.pack(MAGIC, 1, 0, 1.0, 1 << 30, 0), "out of range"),
    (HEADER.pack(MAGIC, 1, 0, float("nan"), 10, 0) + bytes(10), "out of range"),
    (encode_frame(3, 1.0, b"\x00" * 100), "frame 3 is not a readable JPEG"),
    (encode_frame(4, 1.0, jpeg())[:-10], "cut short"),
    (b"", "closed the stream"),
])
def test_a_malformed_stream_is_refused_with_the_reason(payload, message):
    port = raw_server(payload)
    with open_camera(f"stream://127.0.0.1:{port}") as cam, \
            pytest.raises(CameraError, match=message):
        for _ in range(3):
            cam.read(2.0)


def test_specs_and_addresses_are_checked(tmp_path):
    with pytest.raises(CameraError, match="not a loopback address"):
        open_camera("stream://192.0.2.1:5000")
    with pytest.raises(CameraError, match="expected stream://HOST:PORT"):
        open_camera("stream://nowhere")
    with pytest.raises(CameraError, match="cannot connect"):
        open_camera("stream://127.0.0.1:1")
    with pytest.raises(CameraError, match="expected device:N"):
        open_camera("device:front")
    with pytest.raises(CameraError, match="no such file or folder"):
        open_camera(str(tmp_path / "missing.mp4"))
    with pytest.raises(ValueError, match="loopback only"):
        FrameServer("192.0.2.1", 0)


def test_an_image_folder_is_read_in_order_then_ends(tmp_path):
    for k in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), np.full((8, 8, 3), 40 * k, np.uint8))
    with open_camera(str(tmp_path), latency_s=0.05) as cam:
        t0 = time.monotonic()
        frames = [cam.read() for _ in range(3)]
        assert [int(f.image.mean()) for f in frames] == [0, 40, 80]
        assert all(f.capture_s <= t0 + 1 and f.capture_s < time.monotonic() - 0.04
                   for f in frames)
        with pytest.raises(CameraError, match="no more images"):
            cam.read()


def test_a_slow_receiver_loses_frames_instead_of_stalling_the_sender():
    server = FrameServer()
    host, port = server.address
    cam = open_camera(f"stream://{host}:{port}")
    deadline = time.monotonic() + 5
    while not server.connected and time.monotonic() < deadline:
        time.sleep(0.01)
    big = jpeg(shape=(1024, 1024, 3)) + bytes(1 << 20)  # never read by the receiver
    t0 = time.monotonic()
    sent = sum(server.send(k, float(k), big) for k in range(40))
    assert time.monotonic() - t0 < 15  # the sender never blocks on the receiver for long
    assert sent < 40 and server.dropped >= 40 - sent
    cam.close()
    server.close()
    assert struct.calcsize("<4sIQdII") == HEADER.size == 32
