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
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from benchctl.closed_loop_session import LoopRequest, run_session
from sessions import schemas
from sessions.foxglove_layout import LAYOUT_FILE, layout_json
from sessions.live import parse_address
from sessions.live_client import LiveClient
from sessions.reader import SessionReader

# The [test] extra installs both; without them (a bare install) this file says why it is skipped.
pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk: pip install -e '.[test]'")
pytest.importorskip("websockets", reason="the live-view client needs websockets: pip install -e '.[test]'")

SIM_TOPICS = {
    schemas.WFS_IMAGE,
    schemas.SCIENCE_IMAGE,
    schemas.SLM_PHASE,
    schemas.LOOP_ESTIMATE,
    schemas.LOOP_COMMAND,
    schemas.LOOP_TELEMETRY,
    schemas.TRUTH_TURBULENCE,
    schemas.TRUTH_RESIDUAL,
    schemas.TRUTH_WEIGHT,
}
CLIENT_TIMEOUT_S = 120.0


def test_every_recorded_channel_is_served_live_with_its_schema(calibrated_workdir):
    tmp_path = calibrated_workdir
    clients: list[LiveClient] = []

    def log(line: str):
        if line.startswith("live view: ws://127.0.0.1:"):
            port = int(line.split("ws://127.0.0.1:", 1)[1].split()[0])
            clients.append(LiveClient("127.0.0.1", port, until_topics=SIM_TOPICS, timeout_s=CLIENT_TIMEOUT_S))
            clients[0].start()

    def each_frame(k, telemetry):
        # Pace the loop (0.05 s a frame, 400 frames at most) while the client subscribes to each
        # channel as it is advertised (with its first message) and waits for the next message:
        # images go out every 0.1 s of the loop's 250 Hz clock, one every 25 frames.
        if clients and clients[0].is_alive():
            time.sleep(0.05)

    # D/r0 = 3: weak enough that the non-modulated loop stays closed over the 400 frames.
    request = LoopRequest(r0_550_m=0.5, frames=400, close_at=10, live=("127.0.0.1", 0), out=tmp_path / "live.mcap")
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
    topics = {
        schemas.WFS_IMAGE,
        schemas.SCIENCE_IMAGE,
        f"{schemas.LOOP_TELEMETRY}.strehl",
        f"{schemas.LOOP_TELEMETRY}.residual_rms_nm",
        f"{schemas.LOOP_COMMAND}.modes_rad[:]",
    }
    for topic in topics:
        assert f'"{topic}"' in text, topic
    assert {"strehl", "residual_rms_nm"} <= set(schemas.TELEMETRY_SCHEMA["properties"])
