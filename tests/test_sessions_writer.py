"""SessionWriter: round trip through the raw mcap reader and ours, back-pressure, copies,
error reporting, file lifecycle, and the writer process: its lifetime, signals, a killed loop
process, a killed writer process."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from sessions import schemas
from sessions.reader import ImageMessage, JsonMessage, SessionReader
from sessions.writer import SessionWriteError, SessionWriter

REPO = Path(__file__).resolve().parents[1]

METADATA = {
    "config": {"preset": "compact", "modes": 209, "bench": {"slm": "sim-slm"}},
    "calibration_id": "cal-2024-05-01T10:00:00",
    "reconstructor": "linear",
    "gain": 0.4,
    "r0_m": 0.06,
    "close_frame": 2,
    "wavelength_m": 550e-9,
    "pupil_pixel_scale_m": 1.5 / 32,
    "versions": {"benchctl": "0.1.0", "numpy": np.__version__},
}
N_FRAMES = 5


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _frames(rng: np.random.Generator) -> list[dict]:
    """Per frame: one array of each encoding (32FC1 with NaN outside a mask) and JSON."""
    outside = np.add.outer(np.arange(16), np.arange(16)) > 20
    frames = []
    for frame in range(N_FRAMES):
        truth = rng.normal(0.0, 0.5, (16, 16)).astype(np.float32)
        truth[outside] = np.nan
        frames.append(
            {
                schemas.WFS_IMAGE: rng.integers(0, 65536, (24, 20), dtype=np.uint16),
                schemas.SCIENCE_IMAGE: rng.integers(0, 256, (12, 10), dtype=np.uint8),
                schemas.TRUTH_RESIDUAL: truth,
                schemas.LOOP_ESTIMATE: {"frame": frame, "modes_rad": rng.normal(0, 0.1, 9).tolist()},
                schemas.LOOP_TELEMETRY: {
                    "frame": frame,
                    "t_s": frame / 250,
                    "loop_closed": frame >= 2,
                    "state": "closed",
                    "strehl": None,
                    "residual_rms_nm": 40.5 + frame,
                    "timings_ms": {"grab": 0.5, "estimate": 1.25},
                    "latency_ms": 2.0 + frame,
                    "dropped_frames": 0,
                    "command_norm_rad": 0.1,
                },
            }
        )
    return frames


def _log_time(frame: int) -> int:
    return 1_700_000_000_000_000_000 + frame * 4_000_000


def _write_session(
    path: Path, frames: list[dict], attachments: dict[str, bytes], bundled: bool = False, **options
) -> SessionWriter:
    """Each frame's messages one call each, or (``bundled``) in one ``write_messages`` call."""
    writer = SessionWriter(path, METADATA, **options)
    with writer:
        for name, data in attachments.items():
            writer.attach(name, data, "application/octet-stream", _log_time(0))
        for frame, messages in enumerate(frames):
            images = [(topic, value, frame) for topic, value in messages.items() if topic in schemas.IMAGE_TOPICS]
            json_messages = [(topic, value) for topic, value in messages.items() if topic not in schemas.IMAGE_TOPICS]
            if bundled:
                assert writer.write_messages(_log_time(frame), images, json_messages)
                continue
            for topic, value, frame_id in images:
                assert writer.write_image(topic, value, _log_time(frame), frame_id)
            for topic, value in json_messages:
                assert writer.write_json(topic, value, _log_time(frame))
    return writer


@pytest.mark.parametrize("bundled", [False, True], ids=["one_call_per_message", "one_call_per_frame"])
def test_round_trip_through_raw_mcap_and_session_reader(tmp_path, bundled):
    rng = np.random.default_rng(1)
    frames = _frames(rng)
    attachments = {schemas.PSF_REFERENCE: _npy(rng.random((12, 10))), "calibration.npz": bytes(range(256)) * 3}
    path = tmp_path / "run.mcap"
    writer = _write_session(path, frames, attachments, bundled=bundled, chunk_size_bytes=2048)
    topics = list(frames[0])
    assert writer.stats.written == N_FRAMES * len(topics)
    assert writer.stats.dropped_droppable == writer.stats.dropped_essential == 0

    # Raw mcap, decoding images with the protobuf schema stored in the file (what Foxglove does).
    with open(path, "rb") as file:
        raw = make_reader(file, decoder_factories=[ProtobufDecoderFactory(), JsonDecoderFactory()])
        summary = raw.get_summary()
        assert sorted(s.name for s in summary.schemas.values()) == sorted(
            [schemas.IMAGE_SCHEMA_NAME, "benchctl.loop.Modes", "benchctl.loop.Telemetry"]
        )
        assert sorted(c.topic for c in summary.channels.values()) == sorted(topics)  # one channel per topic
        counts = summary.statistics.channel_message_counts
        assert {c.topic: counts[c.id] for c in summary.channels.values()} == dict.fromkeys(topics, N_FRAMES)
        assert len(summary.chunk_indexes) > 1
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            if channel.topic in schemas.IMAGE_TOPICS:
                assert (schema.name, schema.encoding, channel.message_encoding) == (
                    "foxglove.RawImage",
                    "protobuf",
                    "protobuf",
                )
            else:
                assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
                assert json.loads(schema.data)["title"] == schema.name
        seen = dict.fromkeys(topics, 0)
        for _schema, channel, message, decoded in raw.iter_decoded_messages(log_time_order=False):
            frame = seen[channel.topic]
            seen[channel.topic] += 1
            expected = frames[frame][channel.topic]
            assert message.log_time == _log_time(frame)
            if channel.topic in schemas.IMAGE_TOPICS:
                dtype = {"mono8": "<u1", "mono16": "<u2", "32FC1": "<f4"}[decoded.encoding]
                assert (
                    decoded.encoding
                    == {np.uint8: "mono8", np.uint16: "mono16", np.float32: "32FC1"}[expected.dtype.type]
                )
                assert (decoded.height, decoded.width) == expected.shape
                assert decoded.step == expected.shape[1] * expected.itemsize
                assert decoded.frame_id == str(frame)
                assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos == _log_time(frame)
                pixels = np.frombuffer(decoded.data, dtype).reshape(expected.shape)
                np.testing.assert_array_equal(pixels, expected)
            else:
                assert decoded == expected
        assert seen == dict.fromkeys(topics, N_FRAMES)
        assert {a.name: a.data for a in raw.iter_attachments()} == attachments

    with SessionReader(path) as reader:
        assert reader.truncated is False
        assert reader.metadata == METADATA
        assert reader.attachments == attachments
        expected_topics = {t: (schemas.IMAGE_SCHEMA_NAME, N_FRAMES) for t in topics if t in schemas.IMAGE_TOPICS}
        expected_topics[schemas.LOOP_ESTIMATE] = ("benchctl.loop.Modes", N_FRAMES)
        expected_topics[schemas.LOOP_TELEMETRY] = ("benchctl.loop.Telemetry", N_FRAMES)
        assert reader.topics() == expected_topics
        messages = list(reader.messages())
        assert len(messages) == N_FRAMES * len(topics)
        for message in messages:
            frame = (message.log_time_ns - _log_time(0)) // 4_000_000
            expected = frames[frame][message.topic]
            if isinstance(message, ImageMessage):
                assert message.frame_id == str(frame)
                assert message.array.dtype == expected.dtype
                np.testing.assert_array_equal(message.array, expected)  # NaN where NaN
            else:
                assert isinstance(message, JsonMessage)
                assert message.data == expected
        science = [m.frame_id for m in reader.messages([schemas.SCIENCE_IMAGE])]
        assert science == [str(f) for f in range(N_FRAMES)]


@pytest.mark.parametrize("compression, recorded", [("zstd", "zstd"), ("lz4", "lz4"), ("none", "")])
def test_each_compression_is_applied_to_chunks_and_reads_back(tmp_path, compression, recorded):
    frames = _frames(np.random.default_rng(2))
    path = tmp_path / f"{compression}.mcap"
    _write_session(path, frames, {}, compression=compression, chunk_size_bytes=1024)
    with open(path, "rb") as file:
        chunks = make_reader(file).get_summary().chunk_indexes
    assert len(chunks) > 1 and {c.compression for c in chunks} == {recorded}
    with SessionReader(path) as reader:
        wfs = [m.array for m in reader.messages([schemas.WFS_IMAGE])]
    np.testing.assert_array_equal(np.stack(wfs), np.stack([f[schemas.WFS_IMAGE] for f in frames]))


def test_chunks_are_zstd_at_the_writer_level(tmp_path):
    # zstd output is deterministic for a level: each recorded chunk must be its own content
    # compressed at ZSTD_LEVEL (and differ from mcap's default level 3 on chunks this size).
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from sessions.writer_process import ZSTD_LEVEL

    rng = np.random.default_rng(3)
    frames = [
        {
            schemas.WFS_IMAGE: (rng.poisson(40.0, (200, 200)) * np.hypot(*np.mgrid[-1:1:200j, -1:1:200j]) ** 2).astype(
                np.uint16
            )
        }
        for _ in range(6)
    ]
    path = tmp_path / "level.mcap"
    _write_session(path, frames, {}, chunk_size_bytes=200_000)
    with open(path, "rb") as file:
        chunks = [r for r in StreamReader(file, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) >= 2
    for chunk in chunks:
        content = zstandard.ZstdDecompressor().decompress(chunk.data)
        assert chunk.data == zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(content)
        assert chunk.data != zstandard.ZstdCompressor(level=3).compress(content)


@contextmanager
def _stopped(writer: SessionWriter):
    """Hold the writer process still (SIGSTOP, waiting until it has stopped) for the block,
    so nothing leaves the ring meanwhile; SIGCONT after it."""
    os.kill(writer.pid, signal.SIGSTOP)
    os.waitpid(writer.pid, os.WUNTRACED)  # reports the stop; the process is not reaped
    try:
        yield
    finally:
        os.kill(writer.pid, signal.SIGCONT)


def _until(condition, what: str) -> None:
    deadline = time.monotonic() + 30
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting until {what}"
        time.sleep(0.001)


def _telemetry(frame: int) -> dict:
    return {"frame": frame, "latency_ms": 1.0, "dropped_frames": 0}


def test_full_queue_drops_droppable_topics_first_and_never_blocks_the_producer(tmp_path):
    path = tmp_path / "overflow.mcap"
    writer = SessionWriter(path, METADATA, queue_size=10, soft_limit=0.5)  # soft limit: 5 queued
    slm = np.zeros((4, 4), np.uint8)
    with writer:
        assert writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(0), 0)
        _until(lambda: writer.stats.written == 1, "the writer process took the first message")
        results: dict[str, list[bool]] = {}

        def produce():  # the writer process is stopped, so nothing leaves the ring meanwhile
            frame = iter(range(1, 100))
            results["slm_below_soft"] = [writer.write_image(schemas.SLM_PHASE, slm, 0, 0) for _ in range(2)]
            results["essential_1"] = [
                writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(next(frame)), 0) for _ in range(3)
            ]
            results["slm_above_soft"] = [writer.write_image(schemas.SLM_PHASE, slm, 0, 0) for _ in range(4)]
            results["essential_2"] = [
                writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(next(frame)), 0) for _ in range(5)
            ]
            results["essential_full"] = [
                writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(next(frame)), 0) for _ in range(3)
            ]
            results["slm_full"] = [writer.write_image(schemas.SLM_PHASE, slm, 0, 0)]

        with _stopped(writer):
            producer = threading.Thread(target=produce)
            producer.start()
            producer.join(30)
            assert not producer.is_alive(), "a producer call blocked on the full queue"
            assert writer.stats.written == 1  # all of it while the writer process was stopped
            assert results == {
                "slm_below_soft": [True, True],
                "essential_1": [True] * 3,
                "slm_above_soft": [False] * 4,
                "essential_2": [True] * 5,
                "essential_full": [False] * 3,
                "slm_full": [False],
            }
            assert (writer.stats.dropped_droppable, writer.stats.dropped_essential) == (5, 3)
    assert writer.stats.written == 1 + 2 + 3 + 5
    with SessionReader(path) as reader:
        assert reader.topics() == {
            schemas.LOOP_TELEMETRY: ("benchctl.loop.Telemetry", 9),
            schemas.SLM_PHASE: (schemas.IMAGE_SCHEMA_NAME, 2),
        }
        frames = [m.data["frame"] for m in reader.messages([schemas.LOOP_TELEMETRY])]
    assert frames == list(range(9))  # the 9 accepted, in order; frames 9-11 were dropped


def test_inputs_are_copied_on_enqueue(tmp_path):
    path = tmp_path / "copies.mcap"
    writer = SessionWriter(path, METADATA)
    image = np.arange(12, dtype=np.uint16).reshape(3, 4)
    modes = np.array([0.1, 0.2, 0.3])
    telemetry = {"frame": 1, "timings_ms": {"grab": 0.5}, "latency_ms": 1.0, "dropped_frames": 0}
    with writer:
        writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(0), 0)
        with _stopped(writer):
            writer.write_image(schemas.WFS_IMAGE, image, 1, 1)
            writer.write_json(schemas.LOOP_COMMAND, {"frame": 1, "modes_rad": modes}, 1)
            writer.write_json(schemas.LOOP_TELEMETRY, telemetry, 1)
            image[:] = 0  # the loop reuses its buffers before the writer gets to them
            modes[:] = 0.0
            telemetry["frame"] = 2
            telemetry["timings_ms"]["grab"] = 99.0
    with SessionReader(path) as reader:
        messages = list(reader.messages())
    np.testing.assert_array_equal(messages[1].array, np.arange(12).reshape(3, 4))
    assert messages[2].data == {"frame": 1, "modes_rad": [0.1, 0.2, 0.3]}
    assert messages[3].data == {"frame": 1, "timings_ms": {"grab": 0.5}, "latency_ms": 1.0, "dropped_frames": 0}


def test_numpy_values_and_non_finite_floats_become_plain_json(tmp_path):
    path = tmp_path / "json.mcap"
    with SessionWriter(path, METADATA) as writer:
        writer.write_json(
            schemas.LOOP_TELEMETRY,
            {
                "frame": np.int64(3),
                "strehl": float("nan"),
                "command_norm_rad": np.float32(0.5),
                "latency_ms": np.inf,
                "dropped_frames": 0,
                "loop_closed": np.bool_(True),
            },
            0,
        )
    with SessionReader(path) as reader:
        (message,) = reader.messages()
    assert message.data == {
        "frame": 3,
        "strehl": None,
        "command_norm_rad": 0.5,
        "latency_ms": None,
        "dropped_frames": 0,
        "loop_closed": True,
    }


def test_writer_process_failure_is_raised_from_the_next_producer_call(tmp_path):
    path = tmp_path / "bad.mcap"
    writer = SessionWriter(path, METADATA)
    with writer:
        with _stopped(writer):
            writer.write_json(schemas.LOOP_TELEMETRY, {"frame": 0, "bad": object()}, 0)  # fails in the writer process
            writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(1), 1)  # queued behind it, before it failed
        with pytest.raises(SessionWriteError) as caught:
            for _ in range(10_000):  # until the writer process has failed (well under 10 s)
                writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(2), 2)
                time.sleep(0.001)
    message = str(caught.value)
    assert str(path) in message and "TypeError" in message and "\n" not in message
    assert isinstance(caught.value.__cause__, TypeError)
    with SessionReader(path) as reader:  # finished up to the failure: complete, without messages
        assert reader.truncated is False and reader.topics() == {}


def test_writer_process_failure_is_raised_from_close(tmp_path):
    path = tmp_path / "bad_close.mcap"
    writer = SessionWriter(path, METADATA).open()
    writer.write_json(schemas.LOOP_TELEMETRY, {"frame": 0, "bad": {1, 2}}, 0)
    with pytest.raises(SessionWriteError, match="bad_close.mcap.*TypeError"):
        writer.close()
    writer.close()  # idempotent: reported once


CHILD_DISK_FULL = r"""
import resource, sys
import numpy as np
from sessions import schemas
from sessions.writer import SessionWriteError, SessionWriter

path = sys.argv[1]
writer = SessionWriter(path, {"close_frame": 0}, compression="none", chunk_size_bytes=16 * 1024).open()
# The limit on the writer process only (it writes the file; the shared memory is a file too,
# and must stay larger). Python ignores SIGXFSZ, so past the limit writes fail with EFBIG.
resource.prlimit(writer.pid, resource.RLIMIT_FSIZE, (64 * 1024, resource.RLIM_INFINITY))
image = np.ones((64, 64), np.uint16)
try:
    for frame in range(10**6):
        writer.write_image(schemas.WFS_IMAGE, image, frame, frame)
except SessionWriteError as error:
    assert path in str(error) and "File too large" in str(error), str(error)
    writer.close()
    sys.exit(0)
sys.exit("no SessionWriteError")
"""


def test_disk_error_in_the_writer_process_is_raised_to_the_producer(tmp_path):
    # A real I/O error (file size limit, like a full disk) in a child process, so the
    # limit cannot touch pytest's own files.
    path = tmp_path / "full.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.run(
        [sys.executable, "-c", CHILD_DISK_FULL, str(path)], env=env, capture_output=True, text=True, timeout=60
    )
    assert child.returncode == 0, child.stderr


def test_open_refuses_a_missing_directory_and_an_existing_file(tmp_path):
    with pytest.raises(SessionWriteError, match="nowhere/run.mcap.*cannot create"):
        SessionWriter(tmp_path / "nowhere" / "run.mcap", METADATA).open()
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(SessionWriteError, match="old.mcap: file exists"):
        SessionWriter(existing, METADATA).open()
    assert existing.read_bytes() == b"keep me"


def test_constructor_does_no_io_and_starts_nothing(tmp_path):
    threads = threading.active_count()
    writer = SessionWriter(tmp_path / "later.mcap", METADATA)
    assert not (tmp_path / "later.mcap").exists() and threading.active_count() == threads
    assert writer.pid is None  # no writer process either
    with pytest.raises(SessionWriteError, match="not open"):
        writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(0), 0)


def test_with_block_finishes_the_file_when_the_loop_raises(tmp_path):
    path = tmp_path / "crash.mcap"
    with pytest.raises(KeyboardInterrupt), SessionWriter(path, METADATA) as writer:
        for frame in range(3):
            writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(frame), frame)
        raise KeyboardInterrupt
    writer.close()  # idempotent
    with SessionReader(path) as reader:
        assert reader.truncated is False
        assert [m.data["frame"] for m in reader.messages()] == [0, 1, 2]


def test_bad_producer_arguments_raise_at_the_call(tmp_path):
    with SessionWriter(tmp_path / "args.mcap", METADATA) as writer:
        with pytest.raises(ValueError, match="not an image topic"):
            writer.write_image(schemas.LOOP_TELEMETRY, np.zeros((2, 2), np.uint8), 0, 0)
        with pytest.raises(ValueError, match="not a JSON topic"):
            writer.write_json(schemas.WFS_IMAGE, {}, 0)
        with pytest.raises(ValueError, match="2-D"):
            writer.write_image(schemas.WFS_IMAGE, np.zeros((2, 2, 3), np.uint8), 0, 0)
        with pytest.raises(ValueError, match="float64"):
            writer.write_image(schemas.TRUTH_RESIDUAL, np.zeros((2, 2)), 0, 0)
        with pytest.raises(ValueError, match="cannot be written as mono8"):
            writer.write_image(schemas.WFS_IMAGE, np.zeros((2, 2), np.uint16), 0, 0, encoding="mono8")
        assert writer.write_image(schemas.TRUTH_RESIDUAL, np.full((2, 2), 0.25), 0, 0, encoding="32FC1")
    with SessionReader(tmp_path / "args.mcap") as reader:
        (truth,) = reader.messages()
    assert truth.array.dtype == np.float32 and np.all(truth.array == 0.25)
    with pytest.raises(ValueError, match="compression"):
        SessionWriter(tmp_path / "x.mcap", METADATA, compression="gzip")
    with pytest.raises(ValueError, match="'psf'.*JSON"):
        SessionWriter(tmp_path / "x.mcap", {"psf": object()})


def test_foxglove_raw_image_class_parses_what_the_writer_stores(tmp_path):
    # The compiled class and the schema in the file agree on field numbers.
    path = tmp_path / "fox.mcap"
    with SessionWriter(path, METADATA) as writer:
        writer.write_image(schemas.WFS_IMAGE, np.array([[1, 2], [3, 258]], np.uint16), 5, "7")
    with open(path, "rb") as file:
        ((_, _, message),) = make_reader(file).iter_messages()
    image = RawImage.FromString(message.data)
    assert (image.width, image.height, image.encoding, image.step, image.frame_id) == (2, 2, "mono16", 4, "7")
    assert image.data == bytes([1, 0, 2, 0, 3, 0, 2, 1])  # little-endian uint16


def test_a_full_ring_drops_at_once_and_droppable_topics_past_its_soft_limit(tmp_path):
    path = tmp_path / "ring.mcap"
    image = np.ones((64, 64), np.uint16)  # 8 KiB: fewer than 8 fit a 64 KiB ring
    slm = np.zeros((4, 4), np.uint8)
    with SessionWriter(path, METADATA, queue_size=1000, buffer_bytes=64 * 1024, soft_limit=0.5) as writer:
        with _stopped(writer):  # so the ring only fills
            wfs, slm_kept = [], []
            for frame in range(20):
                wfs.append(writer.write_image(schemas.WFS_IMAGE, image * frame, frame, frame))
                slm_kept.append(writer.write_image(schemas.SLM_PHASE, slm, frame, frame))
            accepted = wfs.index(False)
            assert 4 <= accepted < 8 and not any(wfs[accepted:])  # full: each call returned False at once
            # Past half the ring (4 images of 8 KiB and their heads) the small droppable ones go.
            assert slm_kept == [True] * 3 + [False] * 17
            assert (writer.stats.dropped_essential, writer.stats.dropped_droppable) == (20 - accepted, 17)
    with SessionReader(path) as reader:
        frames = [int(m.frame_id) for m in reader.messages([schemas.WFS_IMAGE])]
    assert frames == list(range(accepted))


def test_a_frame_of_messages_is_queued_or_dropped_whole_and_droppable_only_if_all_its_topics_are(tmp_path):
    path = tmp_path / "bundles.mcap"
    image = np.ones((64, 64), np.uint16)  # 8 KiB
    slm = np.zeros((4, 4), np.uint8)
    with SessionWriter(path, METADATA, queue_size=1000, buffer_bytes=64 * 1024, soft_limit=0.25) as writer:
        with _stopped(writer):
            # Past the soft limit (16 KiB): a bundle holding only droppable topics goes, one
            # holding an essential topic too is kept; when the ring is full a bundle is dropped
            # whole and every message in it counted.
            assert writer.write_messages(0, [(schemas.WFS_IMAGE, image, 0), (schemas.WFS_IMAGE, image, 1)])
            assert writer.write_messages(1, [(schemas.SLM_PHASE, slm, 1)], [(schemas.LOOP_TELEMETRY, _telemetry(1))])
            assert not writer.write_messages(2, [(schemas.SLM_PHASE, slm, 2), (schemas.SLM_PHASE, slm, 3)])
            assert writer.stats.dropped_droppable == 2
            kept = [
                writer.write_messages(
                    3 + k, [(schemas.WFS_IMAGE, image, 3 + k)], [(schemas.LOOP_TELEMETRY, _telemetry(3 + k))]
                )
                for k in range(8)
            ]
            accepted = kept.index(False)
            assert 1 <= accepted < 6 and not any(kept[accepted:])
            assert writer.stats.dropped_essential == 2 * (8 - accepted)
    with SessionReader(path) as reader:
        counts = {topic: count for topic, (_, count) in reader.topics().items()}
        telemetry = [m.data["frame"] for m in reader.messages([schemas.LOOP_TELEMETRY])]
    assert counts == {schemas.WFS_IMAGE: 2 + accepted, schemas.SLM_PHASE: 1, schemas.LOOP_TELEMETRY: 1 + accepted}
    assert telemetry == [1, *range(3, 3 + accepted)]  # nothing of a dropped frame was written


def test_a_bad_message_in_a_frame_queues_none_of_it(tmp_path):
    path = tmp_path / "bad-bundle.mcap"
    with SessionWriter(path, METADATA) as writer:
        with pytest.raises(ValueError, match="no images and no JSON"):
            writer.write_messages(0)
        with pytest.raises(ValueError, match="not a JSON topic"):
            writer.write_messages(
                0, [(schemas.SCIENCE_IMAGE, np.zeros((2, 2), np.uint16), 0)], [(schemas.WFS_IMAGE, {})]
            )
        with pytest.raises(ValueError, match="2-D"):
            writer.write_messages(
                0, [(schemas.SCIENCE_IMAGE, np.zeros(4, np.uint16), 0)], [(schemas.LOOP_TELEMETRY, {})]
            )
        with pytest.raises(ValueError, match="cannot be recorded"):
            writer.write_messages(0, json_messages=[(schemas.LOOP_TELEMETRY, {"f": lambda: 0})])
        assert writer.stats.dropped_essential == 0
    with SessionReader(path) as reader:
        assert list(reader.messages()) == []


def test_writer_process_runs_from_open_to_close(tmp_path):
    writer = SessionWriter(tmp_path / "life.mcap", METADATA)
    with writer:
        pid = writer.pid
        os.kill(pid, 0)  # running
    assert writer.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # exited, and reaped by close()


def test_sigint_does_not_stop_the_writer_process(tmp_path):
    path = tmp_path / "sigint.mcap"
    with SessionWriter(path, METADATA) as writer:
        writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(0), 0)
        os.kill(writer.pid, signal.SIGINT)  # delivered before it can exit: it exits only after close()
        for frame in range(1, 20):
            assert writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(frame), frame)
    with SessionReader(path) as reader:  # close() raised nothing: it finished the file and exited 0
        assert reader.truncated is False
        assert [m.data["frame"] for m in reader.messages()] == list(range(20))


CHILD_CTRL_C = r"""
import os, signal, sys, time
from sessions import schemas
from sessions.writer import SessionWriter

with SessionWriter(sys.argv[1], {"close_frame": 0}) as writer:
    for frame in range(40):
        if frame == 20:
            try:  # Ctrl-C at a terminal: SIGINT to each process of its foreground process group
                os.killpg(0, signal.SIGINT)
                time.sleep(30)
                sys.exit("no KeyboardInterrupt")
            except KeyboardInterrupt:
                pass  # what the closed loop does: stop, then close the recording
        writer.write_json(schemas.LOOP_TELEMETRY, {"frame": frame}, frame)
assert writer.stats.written == 40, writer.stats
"""


def test_ctrl_c_to_the_process_group_leaves_the_recording_to_the_loop(tmp_path):
    path = tmp_path / "ctrl_c.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.run(
        [sys.executable, "-c", CHILD_CTRL_C, str(path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        start_new_session=True,
    )  # its own process group, so pytest gets no SIGINT
    assert child.returncode == 0, child.stderr
    with SessionReader(path) as reader:
        assert reader.truncated is False
        assert [m.data["frame"] for m in reader.messages()] == list(range(40))


CHILD_KILLED_WITH_AN_OPEN_CHUNK = r"""
import os, signal, sys
import numpy as np
from sessions import schemas
from sessions.writer import SessionWriter

writer = SessionWriter(sys.argv[1], {"close_frame": 0}, chunk_size_bytes=64 * 2**20).open()  # no chunk completes
for frame in range(50):
    writer.write_image(schemas.WFS_IMAGE, np.full((64, 64), frame, np.uint16), frame, frame)
    writer.write_json(schemas.LOOP_TELEMETRY, {"frame": frame}, frame)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_the_loop_process_killed_loses_nothing_it_handed_over(tmp_path):
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # run() returns once the writer process, which shares the script's stdout and stderr, has exited.
    child = subprocess.run(
        [sys.executable, "-c", CHILD_KILLED_WITH_AN_OPEN_CHUNK, str(path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert child.returncode == -signal.SIGKILL, child.stderr
    with SessionReader(path) as reader:
        assert reader.truncated is True  # no summary: the file says the session was cut short
        images = [(int(m.frame_id), m.array) for m in reader.messages([schemas.WFS_IMAGE])]
        telemetry = [m.data["frame"] for m in reader.messages([schemas.LOOP_TELEMETRY])]
    assert [frame for frame, _ in images] == telemetry == list(range(50))
    assert all(np.all(array == frame) for frame, array in images)


def test_a_killed_writer_process_is_reported_by_the_next_producer_call(tmp_path):
    writer = SessionWriter(tmp_path / "dead.mcap", METADATA).open()
    os.kill(writer.pid, signal.SIGKILL)
    with pytest.raises(SessionWriteError, match=r"dead.mcap: the session writer process died \(exit code -9\)"):
        for frame in range(10_000):  # until it has exited (well under 10 s)
            writer.write_json(schemas.LOOP_TELEMETRY, _telemetry(frame), frame)
            time.sleep(0.001)
    writer.close()  # reported once
