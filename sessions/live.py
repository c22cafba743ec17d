"""Live view: the recorded topics served over Foxglove's WebSocket protocol while they are
recorded (``benchctl close-loop --live [HOST:PORT]``), with the ``foxglove-sdk`` package
(``pip install 'benchctl[live]'``).

The publisher runs inside the session writer process (``sessions.writer_process``): each
message is served as the very bytes it is recorded with (same schema, same encoding), so the
loop pays nothing for it beyond what recording costs already. The SDK's server runs on its
own threads and never blocks the caller: a slow client loses its oldest messages
(``BACKLOG_MESSAGES`` per client), it does not hold up the recording. Images are served at
most ``image_interval_s`` apart per topic (10 a second by default: enough to watch a loop, and
a 250 Hz loop's 0.77 MB WFS frames would be 190 MB/s; on a 2-core bench computer every image
served is CPU the loop shares), JSON topics every frame.
"""

from __future__ import annotations

from sessions import schemas

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
DEFAULT_IMAGE_INTERVAL_S = 0.1
BACKLOG_MESSAGES = 256


class LiveServerError(RuntimeError):
    """The live server cannot start (SDK missing, address in use); the message says what to do."""


def parse_address(text: str | None) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``HOST`` or None (127.0.0.1:8765) as (host, port)."""
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.rpartition(":")
    if not sep:
        return text, DEFAULT_PORT
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--live {text!r}: the port must be a number 0-65535 (0: any free port), e.g. 127.0.0.1:8765")
    return host or DEFAULT_HOST, int(port)


class LivePublisher:
    """A Foxglove WebSocket server on (host, port); ``start()`` binds it and returns the port
    bound (port 0: any free one), ``publish`` serves one recorded message, ``stop()`` closes."""

    def __init__(self, host: str, port: int, image_interval_s: float = DEFAULT_IMAGE_INTERVAL_S):
        self.host, self.port, self.image_interval_s = host, port, image_interval_s
        self._server = None
        self._channels: dict[str, object] = {}
        self._last_image_ns: dict[str, int] = {}

    def start(self) -> int:
        try:
            import foxglove
        except ImportError:
            raise LiveServerError(
                "the live view needs the foxglove-sdk package: pip install 'benchctl[live]'"
            ) from None
        try:
            self._server = foxglove.start_server(
                name="benchctl", host=self.host, port=self.port, message_backlog_size=BACKLOG_MESSAGES
            )
        except Exception as exc:  # the SDK raises its own error type for a bind failure
            raise LiveServerError(
                f"cannot serve the live view on {self.host}:{self.port} ({exc}); give another --live HOST:PORT"
            ) from exc
        self.port = self._server.port
        return self.port

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        if topic in schemas.IMAGE_TOPICS:
            last = self._last_image_ns.get(topic)
            if last is not None and log_time_ns - last < self.image_interval_s * 1e9:
                return
            self._last_image_ns[topic] = log_time_ns
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._channel(topic)
        channel.log(data, log_time=log_time_ns)

    def stop(self) -> None:
        for channel in self._channels.values():
            channel.close()
        if self._server is not None:
            self._server.stop()
            self._server = None

    @staticmethod
    def _channel(topic: str):
        import foxglove

        spec = schemas.channel_schema(topic)
        return foxglove.Channel(
            topic,
            schema=foxglove.Schema(name=spec.name, encoding=spec.encoding, data=spec.data),
            message_encoding=spec.message_encoding,
        )
