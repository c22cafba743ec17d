"""The session writer process: records from the shared ring in, an MCAP file out.

``SessionWriter.open()`` starts it (``python -c`` calling ``main``) with four inherited
descriptors: the shared memory (``STATS_BYTES`` of counters, then a ``sessions.ring``
ring), the read end of the wake-up pipe (one ``RECORD`` byte per record committed to the
ring, then one ``FINISH`` byte from ``close()``), the write end of the result pipe and the new
session file. A record is its head's length (``_HEAD_LENGTH``), the head pickled, padding to
8 bytes and the payload. Heads: ``(metadata, compression, chunk_size, live)`` for the first record (``live``: None or
(host, port, image interval s) of the live view, ``sessions.live``, served from here),
then ``("messages", log_time_ns, items)``, items being ``("image", topic, frame_id, encoding,
height, width)`` (its pixels in the payload, each image 8-aligned after the one before) and
``("json", topic, value)``, ``("metadata", name, {key: JSON text})`` (no payload) or
``("attachment", name, media_type, log_time_ns)`` (payload: its bytes).

Here run the protobuf/JSON serialisation, chunk compression and file I/O. The first failure
is sent back as ``("error", type name, message, pickled exception or None)``, then flagged
in the shared counters; later records are only released. At the pipe's end, the file is
finished (summary, footer) if ``FINISH`` came, even after a failure, so that it is complete
up to it. Without ``FINISH`` the loop process died: every record it handed over is written
and the open chunk flushed, but no summary, so the file reads as cut short. SIGINT is
ignored: the loop process decides when the session ends.
"""

from __future__ import annotations

import json
import math
import mmap
import os
import pickle
import select
import signal
import struct
import sys
import time
from collections.abc import Mapping
from multiprocessing.connection import Connection
from typing import IO, Any

import mcap.writer
import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from sessions import schemas
from sessions.ring import RingReader, padded

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
# zstd level of the chunks. mcap's Writer calls ``zstandard.compress`` (level 3) and takes no
# level; level 1 compresses a recorded closed-loop chunk (WFS and science images) about twice
# as fast for a ratio a few per cent lower, which takes about a third off this process's CPU
# per frame (``writer_cpu_ms_per_frame`` in benchmarks/results/closed_loop.json, ``timings``).
ZSTD_LEVEL = 1
RECORD, FINISH = b"\0", b"\1"
BATCH_S = 0.005  # pause between batches of records (see _batches)
# Shared counters in front of the ring, native uint64, written here only: messages handed to
# mcap, their payload bytes, and 1 once a failure has been sent.
WRITTEN, PAYLOAD_BYTES, FAILED = range(3)
STATS_BYTES = 3 * 8
_HEAD_LENGTH = struct.Struct("<I")
# Bytes a Message record adds to its payload inside a chunk: opcode, length, channel id,
# sequence, log and publish times.
_MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8


def record_bytes(head: bytes, payload_bytes: int) -> int:
    """Size of a ring record holding the pickled ``head`` and a payload."""
    return _payload_offset(len(head)) + payload_bytes


def pack_head(record: memoryview, head: bytes) -> memoryview:
    """Write the pickled ``head`` into ``record``; returns the view of the payload after it."""
    _HEAD_LENGTH.pack_into(record, 0, len(head))
    record[_HEAD_LENGTH.size : _HEAD_LENGTH.size + len(head)] = head
    return record[_payload_offset(len(head)) :]


def unpack_record(record: memoryview) -> tuple[tuple, memoryview]:
    """(head tuple, payload view) of a record written by ``pack_head``."""
    (length,) = _HEAD_LENGTH.unpack_from(record)
    head = pickle.loads(record[_HEAD_LENGTH.size : _HEAD_LENGTH.size + length])
    return head, record[_payload_offset(length) :]


def _payload_offset(head_length: int) -> int:
    return padded(_HEAD_LENGTH.size + head_length)  # 8-aligned, so pixels are aligned


def _varint(value: int) -> bytes:
    """Protobuf base-128 varint."""
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


# RawImage.data is appended to the other fields as its own length-delimited field (protobuf
# parsers take fields in any order): the pixels are copied once, from the ring into the message.
_DATA_TAG = _varint(RawImage.DESCRIPTOR.fields_by_name["data"].number << 3 | 2)


class LevelledZstd:
    """Stands in for the ``zstandard`` module inside ``mcap.writer`` (see ZSTD_LEVEL): its one
    call there, ``compress(data)``, at ``level``."""

    def __init__(self, level: int):
        import zstandard

        self._compressor = zstandard.ZstdCompressor(level=level)

    def compress(self, data: bytes) -> bytes:
        return self._compressor.compress(data)


def use_zstd_level(level: int) -> None:
    """Have mcap's Writer compress chunks at ``level`` in this process (nothing to do where
    zstandard is not installed: mcap then refuses zstd itself)."""
    if mcap.writer.zstandard is not None:
        mcap.writer.zstandard = LevelledZstd(level)


def main(argv: list[str]) -> None:
    """Entry point: ``argv`` holds the four descriptors (shared memory, wake-up, result, file)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    use_zstd_level(ZSTD_LEVEL)
    shared_fd, wake_fd, result_fd, file_fd = (int(arg) for arg in argv)
    results = Connection(result_fd, readable=False)
    shared = memoryview(mmap.mmap(shared_fd, 0))  # unmapped when the process exits
    os.close(shared_fd)
    with open(file_fd, "wb") as file:
        _Session(file, RingReader(shared[STATS_BYTES:]), shared[:STATS_BYTES].cast("Q"), results).run(wake_fd)


class _Session:
    def __init__(self, file: IO[bytes], ring: RingReader, stats: memoryview, results: Connection):
        self._file, self._ring, self._stats, self._results = file, ring, stats, results
        self._mcap: Writer | None = None
        self._live = None  # sessions.live.LivePublisher when the session is served live
        self._channels: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._chunk_size = 0
        self._chunk_bytes = 0
        self._failed = False

    def run(self, wake_fd: int) -> None:
        try:
            self._run(wake_fd)
        finally:
            if self._live is not None:
                self._live.stop()

    def _run(self, wake_fd: int) -> None:
        finish = False
        for wakes in _batches(wake_fd):
            for wake in wakes:
                if wake == FINISH[0]:
                    finish = True
                    continue
                try:
                    self._take(self._ring.read())
                except Exception as exc:
                    self._fail(exc)
                self._ring.release()
                if self._mcap is None:
                    return  # the header could not be written; the error is sent
        if self._mcap is None:
            return
        try:
            try:
                if finish:
                    self._mcap.finish()
                elif not self._failed:
                    self._mcap.flush()  # the loop process died: keep what it handed over, no summary
            finally:
                self._file.close()
        except Exception as exc:
            self._fail(exc)

    def _take(self, record: memoryview) -> None:
        head, payload = unpack_record(record)
        kind = head[0]
        if self._mcap is None:
            self._start(*head)
        elif self._failed:
            return  # only released, so the producer never waits on a failed writer
        elif kind == "messages":
            _, log_time_ns, items = head
            offset = 0
            for item in items:
                if item[0] == "image":
                    _, topic, frame_id, encoding, height, width = item
                    size = height * width * schemas.ENCODING_DTYPES[encoding].itemsize
                    pixels = payload[offset : offset + size]
                    offset += padded(size)
                    self._write_message(
                        topic, log_time_ns, _serialise_image(log_time_ns, frame_id, encoding, height, width, pixels)
                    )
                else:
                    _, topic, value = item
                    data = json.dumps(jsonable(value), allow_nan=False, separators=(",", ":")).encode()
                    self._write_message(topic, log_time_ns, data)
        elif kind == "metadata":
            _, name, metadata = head
            self._mcap.add_metadata(name, metadata)
            self._file.flush()
        else:
            _, name, media_type, log_time_ns = head
            self._mcap.add_attachment(log_time_ns, log_time_ns, name, media_type, bytes(payload))
            self._file.flush()

    def _start(
        self, metadata: dict[str, str], compression: str, chunk_size: int, live: tuple[str, int, float] | None = None
    ) -> None:
        port = None
        if live is not None:
            from sessions.live import LivePublisher

            self._live = LivePublisher(*live)
            try:
                port = self._live.start()
            except Exception as exc:
                self._live = None
                self._send(("header_error", type(exc).__name__, str(exc), _pickled(exc)))
                return
        try:
            # Chunks are finished by _write_message (and flushed), never by mcap itself.
            writer = Writer(self._file, chunk_size=sys.maxsize, compression=COMPRESSION[compression])
            writer.start(profile="", library=f"benchctl.sessions {LIBRARY_IDENTIFIER}")
            writer.add_metadata(schemas.SESSION_METADATA, metadata)
            self._file.flush()
        except Exception as exc:
            self._send(("header_error", type(exc).__name__, str(exc), _pickled(exc)))
            return
        self._mcap, self._chunk_size = writer, chunk_size
        self._send(("ready", port))

    def _write_message(self, topic: str, log_time_ns: int, data: bytes) -> None:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            channel_id = self._register(topic)
        self._mcap.add_message(channel_id, log_time_ns, data, log_time_ns)
        if self._live is not None:
            self._live.publish(topic, log_time_ns, data)
        self._stats[WRITTEN] += 1
        self._stats[PAYLOAD_BYTES] += len(data)
        self._chunk_bytes += len(data) + _MESSAGE_RECORD_OVERHEAD
        if self._chunk_bytes >= self._chunk_size:
            self._mcap.flush()  # finishes the chunk and flushes the file
            self._chunk_bytes = 0

    def _register(self, topic: str) -> int:
        spec = schemas.channel_schema(topic)
        schema_id = self._schema_ids.get(spec.name)
        if schema_id is None:  # one schema record per schema, shared by its topics
            schema_id = self._schema_ids[spec.name] = self._mcap.register_schema(spec.name, spec.encoding, spec.data)
        channel_id = self._channels[topic] = self._mcap.register_channel(topic, spec.message_encoding, schema_id)
        return channel_id

    def _fail(self, exc: Exception) -> None:
        if self._failed:
            return
        self._failed = True
        self._send(("error", type(exc).__name__, str(exc), _pickled(exc)))
        self._stats[FAILED] = 1  # after the send, so the loop process finds the message when it sees the flag

    def _send(self, message: tuple) -> None:
        try:
            self._results.send(message)
        except OSError:
            pass  # the loop process is gone; nobody is left to tell


def _batches(wake_fd: int):
    """The wake-up bytes, a batch at a time, until the pipe's end.

    Blocks on the pipe only when it is empty; after each batch it sleeps ``BATCH_S`` to let
    the next gather. While the loop is recording, this process is then not blocked on the
    pipe, and the loop's writes to it wake nobody: a write that wakes its reader has the
    scheduler run the reader on the writer's core at once, which in the closed loop on 2
    cores made the producer calls several times slower.
    """
    while True:
        wakes = os.read(wake_fd, 65536)  # b"" once the loop process closed its end or died
        while wakes:
            yield wakes
            time.sleep(BATCH_S)
            readable, _, _ = select.select([wake_fd], [], [], 0)
            wakes = os.read(wake_fd, 65536) if readable else None
        if wakes == b"":
            return


def _pickled(exc: Exception) -> bytes | None:
    """The exception for the loop process to raise from, if it survives pickling both ways."""
    try:
        data = pickle.dumps(exc)
        pickle.loads(data)
    except Exception:
        return None
    return data


def _serialise_image(
    log_time_ns: int, frame_id: str, encoding: str, height: int, width: int, pixels: memoryview
) -> bytes:
    seconds, nanos = divmod(log_time_ns, 1_000_000_000)
    fields = RawImage(
        timestamp=Timestamp(seconds=seconds, nanos=nanos),
        frame_id=frame_id,
        width=width,
        height=height,
        encoding=encoding,
        step=width * schemas.ENCODING_DTYPES[encoding].itemsize,
    ).SerializeToString()
    return b"".join((fields, _DATA_TAG, _varint(len(pixels)), pixels))


def jsonable(value: Any) -> Any:
    """Plain JSON values: numpy to Python, non-finite floats to None."""
    if isinstance(value, Mapping):
        return {key: jsonable(item) for key, item in value.items()}
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "iub" or (value.dtype.kind == "f" and np.isfinite(value).all()):
            return value.tolist()  # already plain JSON values: skip the per-element walk
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [jsonable(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
