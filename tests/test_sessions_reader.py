"""SessionReader on files cut short (SIGKILL, truncation at any byte), damaged or not MCAP."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap.writer import Writer

from sessions import schemas
from sessions.reader import SessionReader, SessionReadError
from sessions.writer import SessionWriter

REPO = Path(__file__).resolve().parents[1]
IMAGE_SHAPE = (64, 64)  # uint16: 8192 bytes a frame
CHUNK_BYTES = 32 * 1024

CHILD_KILLED_MID_RUN = r"""
import os, signal, sys, time
import numpy as np
from sessions import schemas
from sessions.writer import SessionWriter

writer = SessionWriter(sys.argv[1], {"close_frame": 0}, chunk_size_bytes=32 * 1024, queue_size=1024).open()
image = np.zeros((64, 64), np.uint16)
for frame in range(200):
    image[:] = frame
    writer.write_image(schemas.WFS_IMAGE, image, frame, frame)
    writer.write_json(schemas.LOOP_TELEMETRY, {"frame": frame}, frame)
    if frame == 150:  # let the writer catch up once, so frames 0..150 have reached mcap
        deadline = time.monotonic() + 30
        while writer.stats.written < 2 * 151 and time.monotonic() < deadline:
            time.sleep(0.001)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_session_of_a_process_killed_mid_run_reads_up_to_its_last_complete_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.run(
        [sys.executable, "-c", CHILD_KILLED_MID_RUN, str(path)], env=env, capture_output=True, text=True, timeout=60
    )
    assert child.returncode == -signal.SIGKILL, child.stderr
    with SessionReader(path) as reader:
        assert reader.truncated is True
        assert reader.metadata == {"close_frame": 0}
        images = [(int(m.frame_id), m.array) for m in reader.messages([schemas.WFS_IMAGE])]
        telemetry = [m.data["frame"] for m in reader.messages([schemas.LOOP_TELEMETRY])]
        counts = reader.topics()
    frames = [frame for frame, _ in images]
    # Frames 0..150 reached mcap before the kill; only the chunk being filled can be lost,
    # and a 32 KiB chunk holds at most 4 of these frames (8 KiB images plus telemetry).
    assert 151 - (CHUNK_BYTES // 8192 + 1) <= len(frames) <= 200
    assert frames == list(range(len(frames)))  # strictly increasing from 0, nothing skipped
    assert all(np.all(array == frame) for frame, array in images)
    assert telemetry == list(range(len(telemetry))) and abs(len(telemetry) - len(frames)) <= 1
    assert counts == {
        schemas.WFS_IMAGE: (schemas.IMAGE_SCHEMA_NAME, len(frames)),
        schemas.LOOP_TELEMETRY: ("benchctl.loop.Telemetry", len(telemetry)),
    }


def _write_images(path: Path, n_frames: int, compression: str = "zstd") -> None:
    with SessionWriter(path, {"close_frame": 0}, compression=compression, chunk_size_bytes=CHUNK_BYTES) as writer:
        writer.attach("calibration.npz", b"cal", "application/octet-stream", 0)
        for frame in range(n_frames):
            writer.write_image(schemas.WFS_IMAGE, np.full(IMAGE_SHAPE, frame, np.uint16), frame, frame)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_file_cut_at_any_point_yields_exactly_the_messages_of_its_complete_chunks(tmp_path, compression):
    full = tmp_path / "full.mcap"
    _write_images(full, 40, compression)
    data = full.read_bytes()
    with open(full, "rb") as file:
        summary = make_reader(file).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4
    data_end = chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    cuts = [
        chunks[0].chunk_start_offset + 100,  # inside the first chunk
        chunks[1].chunk_start_offset + chunks[1].chunk_length,  # just after a chunk
        chunks[2].chunk_start_offset + chunks[2].chunk_length // 2,  # half a chunk
        data_end + 20,  # inside the summary section
        len(data) - 1,
    ]  # the last byte of the magic missing
    for cut in cuts:
        path = tmp_path / f"cut_{cut}.mcap"
        path.write_bytes(data[:cut])
        # Frames are log times, so a complete chunk holds frames up to its message_end_time.
        complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        expected = list(range(complete[-1].message_end_time + 1)) if complete else []
        with SessionReader(path) as reader:
            assert reader.truncated is True
            assert reader.attachments == {"calibration.npz": b"cal"}
            messages = list(reader.messages())
        assert [int(m.frame_id) for m in messages] == expected, f"cut at byte {cut}"
        assert all(np.all(m.array == int(m.frame_id)) for m in messages)
    assert expected == list(range(40))


def _assert_one_line_error(path: Path, match: str) -> None:
    with pytest.raises(SessionReadError) as caught, SessionReader(path) as reader:
        list(reader.messages())
    message = str(caught.value)
    assert str(path) in message and match in message and "\n" not in message, message


def test_empty_non_mcap_missing_and_foreign_files_are_refused_with_the_file_name(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    _assert_one_line_error(empty, "empty file")
    text = tmp_path / "notes.mcap"
    text.write_text("frame,strehl\n0,0.5\n")
    _assert_one_line_error(text, "not an MCAP file")
    npz = tmp_path / "calibration.mcap"
    np.save(npz.open("wb"), np.zeros(3))
    _assert_one_line_error(npz, "not an MCAP file")
    _assert_one_line_error(tmp_path / "absent.mcap", "no such file")

    magic_only = tmp_path / "magic.mcap"
    magic_only.write_bytes(b"\x89MCAP0\r\n")
    _assert_one_line_error(magic_only, "cut short inside its MCAP header")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + bytes(range(7, 200)))
    _assert_one_line_error(garbage, "no header record")

    foreign = tmp_path / "foreign.mcap"  # valid MCAP, but not a benchctl session
    with open(foreign, "wb") as file:
        writer = Writer(file)
        writer.start()
        writer.finish()
    _assert_one_line_error(foreign, "no 'benchctl.session' metadata")


def _chunks(path: Path) -> list:
    with open(path, "rb") as file:
        return sorted(make_reader(file).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _frames_by_chunk(chunks) -> list[list[int]]:
    # _write_images stamps frame f at log time f, so a chunk holds its time range's frames.
    return [list(range(c.message_start_time, c.message_end_time + 1)) for c in chunks]


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_damaged_chunk_is_skipped_and_every_other_chunk_read(tmp_path, compression):
    path = tmp_path / "damaged.mcap"
    _write_images(path, 40, compression)
    chunks = _chunks(path)
    data = bytearray(path.read_bytes())
    middle = chunks[1].chunk_start_offset + chunks[1].chunk_length // 2
    data[middle : middle + 64] = bytes(64)  # the chunk CRC (or the decompressor) catches it
    path.write_bytes(bytes(data))
    lost = _frames_by_chunk(chunks)[1]
    with SessionReader(path) as reader:
        frames = [int(m.frame_id) for m in reader.messages()]
        report = reader.damage_report()
    assert frames == [f for f in range(40) if f not in lost] and lost
    assert list(reader.damaged) == [chunks[1].chunk_start_offset]
    assert report.startswith("1 damaged part(s) skipped (at byte ") and "\n" not in report


def test_a_damaged_summary_section_is_not_used_and_every_frame_is_read(tmp_path):
    path = tmp_path / "summary.mcap"
    _write_images(path, 40)
    data = bytearray(path.read_bytes())
    data_end = max(c.chunk_start_offset + c.chunk_length for c in _chunks(path))
    rng = np.random.default_rng(3)
    for offset in rng.choice(np.arange(data_end + 40, len(data) - 60), 10, replace=False):  # ten flipped bytes
        data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
    with SessionReader(path) as reader:
        frames = [int(m.frame_id) for m in reader.messages()]
        assert reader.summary_damaged and not reader.truncated
        assert reader.attachments == {"calibration.npz": b"cal"}
        counts = reader.topics()
    assert frames == list(range(40)) and counts == {schemas.WFS_IMAGE: (schemas.IMAGE_SCHEMA_NAME, 40)}
    assert "summary section is damaged" in reader.damage_report()


def test_a_damaged_record_length_without_a_summary_resumes_at_the_next_chunk(tmp_path):
    path = tmp_path / "length.mcap"
    _write_images(path, 40)
    chunks = _chunks(path)
    data = bytearray(path.read_bytes())
    cut = len(data) - 30  # the footer gone: no summary to find the chunks with
    start = chunks[2].chunk_start_offset
    data[start + 1 : start + 9] = (2**40).to_bytes(8, "little")  # the chunk's length, nonsense now
    path.write_bytes(bytes(data[:cut]))
    lost = _frames_by_chunk(chunks)[2]
    with SessionReader(path) as reader:
        frames = [int(m.frame_id) for m in reader.messages()]
        assert reader.truncated
    assert frames == [f for f in range(40) if f not in lost]
    assert start in reader.damaged


def test_images_with_padded_rows_from_other_writers_are_unpadded(tmp_path):
    path = tmp_path / "padded.mcap"
    pixels = np.arange(6, dtype=np.uint16).reshape(2, 3)
    padded = np.zeros((2, 4), np.uint16)
    padded[:, :3] = pixels
    with open(path, "wb") as file:
        writer = Writer(file)
        writer.start()
        writer.add_metadata(schemas.SESSION_METADATA, {"close_frame": "null"})
        spec = schemas.channel_schema(schemas.WFS_IMAGE)
        schema_id = writer.register_schema(spec.name, spec.encoding, spec.data)
        channel_id = writer.register_channel(schemas.WFS_IMAGE, spec.message_encoding, schema_id)
        image = RawImage(width=3, height=2, encoding="mono16", step=8, frame_id="0", data=padded.tobytes())
        writer.add_message(channel_id, 0, image.SerializeToString(), 0)
        writer.finish()
    with SessionReader(path) as reader:
        assert reader.metadata == {"close_frame": None}
        (message,) = reader.messages()
    np.testing.assert_array_equal(message.array, pixels)
