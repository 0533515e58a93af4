"""``--live``: the recording's channels served while the run goes on, by a Foxglove WebSocket
server (``foxglove-sdk``, the ``foxglove.websocket.v1`` protocol) on 127.0.0.1, so the
Foxglove app shows the endoscope view, the estimates and the joints live.

It lives in the recording's writer process (`writer`): every message the `Recorder` writes
to ``telemetry.mcap`` is logged on the server's channel of the same topic, schema and
encoding, as written; nothing is encoded twice, and nothing of it runs in the loop's
process. What a viewer sees lags the run by a batch (`recording.SHARED_BATCH_PERIOD_S`, 20 ms).
"""

from __future__ import annotations

import errno
import socket

__all__ = ["LIVE_PORT", "LiveView", "Tap", "live_port_problem"]

LIVE_PORT = 8765  # Foxglove's default


def live_port_problem(port: int, host: str = "127.0.0.1") -> str | None:
    """Why the live view cannot serve on ``port`` (in use, say), or None; asked before a
    run starts, so that it is bad input and not a failure of the recording."""
    if port == 0:
        return None
    probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        probe.bind((host, port))
    except OSError as exc:
        return (f"--live {port}: port {port} on {host} is in use"
                if exc.errno == errno.EADDRINUSE else f"--live {port}: {exc.strerror or exc}")
    finally:
        probe.close()
    return None


class LiveView:
    """The server, and a channel of it for each of the recording's."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="endoservo", host=host, port=port,
                                                context=self.context)
        except Exception as exc:  # noqa: BLE001 - the SDK's own error types vary by release
            raise OSError(f"--live: cannot serve on {host}:{port} ({exc})") from None
        self.url = f"ws://{host}:{self.server.port}"
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._channels: dict[int, object] = {}

    def schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        self._schemas[schema_id] = (name, encoding, data)

    def channel(self, channel_id: int, topic: str, message_encoding: str,
                schema_id: int) -> None:
        name, encoding, data = self._schemas[schema_id]
        self._channels[channel_id] = self._foxglove.Channel(
            topic, message_encoding=message_encoding, context=self.context,
            schema=self._foxglove.Schema(name=name, encoding=encoding, data=data))

    def log(self, channel_id: int, data: bytes, log_time: int) -> None:
        self._channels[channel_id].log(data, log_time=log_time)  # type: ignore[attr-defined]

    def close(self) -> None:
        self.server.stop()


class Tap:
    """An MCAP writer whose schemas, channels and messages also go to a `LiveView`."""

    def __init__(self, writer, live: LiveView) -> None:
        self._writer, self.live = writer, live

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = self._writer.register_schema(name, encoding, data)
        self.live.schema(schema_id, name, encoding, data)
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel_id = self._writer.register_channel(topic, message_encoding, schema_id)
        self.live.channel(channel_id, topic, message_encoding, schema_id)
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        self._writer.add_message(channel_id, log_time, data, publish_time, sequence)
        self.live.log(channel_id, data, log_time)

    def __getattr__(self, name: str):
        return getattr(self._writer, name)
