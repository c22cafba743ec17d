"""A minimal Foxglove WebSocket subscriber, for checking a live view without the app: it
subscribes to every channel the server advertises and keeps what it receives.

Used by the live-view test and the live-cost benchmark; needs the ``websockets`` package.
It runs its own asyncio loop on a thread, so the caller's code (a loop, a test) is unchanged.
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
_MESSAGE_DATA = 0x01  # server binary opcode: subscription id (u32), log time (u64 ns), payload


class LiveClient(threading.Thread):
    """Connects to ``ws://host:port`` and subscribes to each channel as it is advertised.

    ``advertised``: topic -> the channel's advertisement (id, topic, encoding, schemaName,
    schema, schemaEncoding); ``payloads``: topic -> received payloads (kept only when
    ``keep_payloads``); ``counts`` and ``bytes``: per topic. The thread ends once every topic
    of ``until_topics`` has a message (if given), at ``stop()``, when the server closes, or
    after ``timeout_s``; ``error`` holds what ended it abnormally.
    """

    def __init__(
        self,
        host: str,
        port: int,
        until_topics: set[str] | None = None,
        timeout_s: float = 60.0,
        keep_payloads: bool = True,
    ):
        super().__init__(daemon=True, name="foxglove-live-client")
        self.url = f"ws://{host}:{port}"
        self.until_topics, self.timeout_s, self.keep_payloads = until_topics, timeout_s, keep_payloads
        self.advertised: dict[str, dict] = {}
        self.payloads: dict[str, list[bytes]] = {}
        self.counts: dict[str, int] = {}
        self.bytes: dict[str, int] = {}
        self.error: BaseException | None = None
        self._stopping = threading.Event()

    def stop(self) -> None:
        self._stopping.set()

    def run(self) -> None:
        try:
            asyncio.run(asyncio.wait_for(self._listen(), self.timeout_s))
        except asyncio.TimeoutError as exc:
            if self.until_topics is not None:
                self.error = exc
        except Exception as exc:  # reported to whoever reads ``error``
            if not self._stopping.is_set():
                self.error = exc

    def _done(self) -> bool:
        if self._stopping.is_set():
            return True
        return self.until_topics is not None and self.until_topics <= {t for t, n in self.counts.items() if n}

    async def _listen(self) -> None:
        import websockets

        async with websockets.connect(self.url, open_timeout=30, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
            topics: dict[int, str] = {}
            while not self._done():
                try:
                    message = await asyncio.wait_for(ws.recv(), 0.2)
                except asyncio.TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    return
                if isinstance(message, str):
                    decoded = json.loads(message)
                    if decoded.get("op") != "advertise":
                        continue
                    for channel in decoded["channels"]:
                        self.advertised[channel["topic"]] = channel
                        subscription = len(topics) + 1
                        topics[subscription] = channel["topic"]
                        await ws.send(
                            json.dumps(
                                {"op": "subscribe", "subscriptions": [{"id": subscription, "channelId": channel["id"]}]}
                            )
                        )
                elif message[0] == _MESSAGE_DATA:
                    (subscription,) = struct.unpack_from("<I", message, 1)
                    topic = topics[subscription]
                    payload = bytes(message[13:])
                    self.counts[topic] = self.counts.get(topic, 0) + 1
                    self.bytes[topic] = self.bytes.get(topic, 0) + len(payload)
                    if self.keep_payloads:
                        self.payloads.setdefault(topic, []).append(payload)
