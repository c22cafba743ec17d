"""The live view: a closed loop run with ``live`` serves every recorded topic over Foxglove's
WebSocket protocol. A ``websockets`` client on loopback subscribes to every channel the server
advertises and must receive each topic's schema and messages that decode to what the
recording holds; the shipped Foxglove layout must be the one the code builds and name only
recorded topics."""

from __future__ import annotations

import base64
import json
import time

import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from foxglove_schemas_protobuf.RawImage_pb2 import RawImage  # noqa: E402

from benchctl.closed_loop_session import LoopRequest, run_session  # noqa: E402
from sessions import schemas  # noqa: E402
from sessions.foxglove_layout import LAYOUT_FILE, layout_json  # noqa: E402
from sessions.live import parse_address  # noqa: E402
from sessions.live_client import LiveClient  # noqa: E402
from sessions.reader import SessionReader  # noqa: E402

SIM_TOPICS = {schemas.WFS_IMAGE, schemas.SCIENCE_IMAGE, schemas.SLM_PHASE, schemas.LOOP_ESTIMATE,
              schemas.LOOP_COMMAND, schemas.LOOP_TELEMETRY, schemas.TRUTH_TURBULENCE, schemas.TRUTH_RESIDUAL,
              schemas.TRUTH_WEIGHT}
CLIENT_TIMEOUT_S = 120.0


def test_every_recorded_channel_is_served_live_with_its_schema(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    clients: list[LiveClient] = []

    def log(line: str):
        if line.startswith("live view: ws://127.0.0.1:"):
            port = int(line.split("ws://127.0.0.1:", 1)[1].split()[0])
            clients.append(LiveClient("127.0.0.1", port, until_topics=SIM_TOPICS, timeout_s=CLIENT_TIMEOUT_S))
            clients[0].start()

    deadline = []

    def each_frame(k, telemetry):
        # From frame 30 (every channel advertised: each is with its first message), hold the
        # loop until the client has a message of each, for 60 s at most in all.
        if k < 30 or not clients:
            return
        if not deadline:
            deadline.append(time.monotonic() + 60)
        while clients[0].is_alive() and time.monotonic() < deadline[0]:
            time.sleep(0.05)

    request = LoopRequest(r0_550_m=0.1, frames=60, close_at=10, live=("127.0.0.1", 0), out=tmp_path / "live.mcap")
    outcome = run_session(request, log=log, on_frame=each_frame)
    assert outcome.result.state == "completed"
    client = clients[0]
    client.join(CLIENT_TIMEOUT_S)
    assert client.error is None, repr(client.error)

    assert set(client.advertised) == SIM_TOPICS
    for topic in SIM_TOPICS:
        channel = client.advertised[topic]
        expected = schemas.channel_schema(topic)
        assert (channel["schemaName"], channel["encoding"]) == (expected.name, expected.message_encoding), topic
        if expected.encoding == "protobuf":  # binary schemas are advertised base64-encoded
            assert channel["schemaEncoding"] == "protobuf"
            assert base64.b64decode(channel["schema"]) == expected.data, topic
        else:
            assert json.loads(channel["schema"]) == json.loads(expected.data), topic
        assert client.payloads[topic], topic

    with SessionReader(outcome.path) as reader:
        recorded = {m.data["frame"]: m.data for m in reader.messages([schemas.LOOP_TELEMETRY])}
        wfs_shape = next(iter(reader.messages([schemas.WFS_IMAGE]))).array.shape
    for payload in client.payloads[schemas.LOOP_TELEMETRY]:
        served = json.loads(payload)
        assert served == recorded[served["frame"]]  # the very message recorded
    image = RawImage.FromString(client.payloads[schemas.WFS_IMAGE][0])
    assert (image.height, image.width, image.encoding) == (*wfs_shape, "mono16")


def test_live_addresses_parse():
    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address(":0") == ("127.0.0.1", 0)
    with pytest.raises(ValueError, match="port must be a number"):
        parse_address("localhost:http")


def test_the_shipped_layout_is_current_and_names_recorded_topics():
    assert LAYOUT_FILE.read_text() == layout_json(), "run python -m sessions.foxglove_layout"
    text = LAYOUT_FILE.read_text()
    topics = {schemas.WFS_IMAGE, schemas.SCIENCE_IMAGE, f"{schemas.LOOP_TELEMETRY}.strehl",
              f"{schemas.LOOP_TELEMETRY}.residual_rms_nm", f"{schemas.LOOP_COMMAND}.modes_rad[:]"}
    for topic in topics:
        assert f'"{topic}"' in text, topic
    assert {"strehl", "residual_rms_nm"} <= set(schemas.TELEMETRY_SCHEMA["properties"])
