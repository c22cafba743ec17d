"""Typed reader of a session ``.mcap`` file, including one cut short by a crash.

A finished file is read through its summary (chunk indexes, so topic filters skip chunks).
A file without footer (SIGKILL, power loss) is read with the non-seeking stream reader over
its complete records only: every message of every complete chunk is yielded, the partial
last record is ignored and ``truncated`` is set. Messages come in file order, streamed one
chunk at a time.
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import IO, Any, cast

import numpy as np
import zstandard
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC

from sessions import schemas

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
# What the mcap library and the decompressors raise on damaged data.
_CORRUPT = (McapError, ValueError, LookupError, struct.error, DecodeError, zstandard.ZstdError, RuntimeError)


class SessionReadError(ValueError):
    """A session file cannot be read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class ImageMessage:
    """An image: ``array`` (height, width) in its encoding's dtype (mono8 uint8, mono16
    uint16, 32FC1 float32; read-only), ``frame_id`` the loop frame number as a string."""

    topic: str
    log_time_ns: int
    frame_id: str
    array: np.ndarray


@dataclass(frozen=True)
class JsonMessage:
    """A JSON message (telemetry, estimate, command) decoded to Python values."""

    topic: str
    log_time_ns: int
    data: Any


class SessionReader:
    """Reads ``path``; use as a context manager (or ``open()`` / ``close()``).

    After ``open()``: ``metadata`` (the ``benchctl.session`` record, values JSON-decoded),
    ``attachments`` (name -> bytes), ``truncated`` (True when the file has no footer).
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        self.metadata: dict[str, Any] = {}
        self.attachments: dict[str, bytes] = {}
        self.truncated = False
        self._summary: Summary | None = None
        self._data_end = 0
        self._topics: dict[str, tuple[str, int]] | None = None
        self._is_open = False

    def open(self) -> SessionReader:
        """Check the file, read its metadata and attachments and find where its data ends."""
        try:
            size = os.path.getsize(self.path)
            file = open(self.path, "rb")
        except FileNotFoundError:
            raise SessionReadError(f"{self.path}: no such file") from None
        except OSError as exc:
            raise SessionReadError(f"{self.path}: cannot open ({exc.strerror})") from exc
        with file, _corruption_as_read_error(self.path):
            if size == 0:
                raise SessionReadError(f"{self.path}: empty file (0 bytes); the recording never started")
            if file.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise SessionReadError(f"{self.path}: not an MCAP file (bad magic bytes)")
            self._data_end, complete, records = self._scan(file, size)
            self.truncated = not complete
            if complete:
                file.seek(0)
                self._summary = make_reader(file).get_summary()
        sessions = [r for r in records if isinstance(r, Metadata) and r.name == schemas.SESSION_METADATA]
        if not sessions:
            raise SessionReadError(
                f"{self.path}: no {schemas.SESSION_METADATA!r} metadata record; not a benchctl session"
            )
        self.metadata = self._decode_metadata(sessions[0])
        self.attachments = {r.name: r.data for r in records if isinstance(r, Attachment)}
        self._is_open = True
        return self

    def close(self) -> None:
        self._is_open = False

    def __enter__(self) -> SessionReader:
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def topics(self) -> dict[str, tuple[str, int]]:
        """topic -> (schema name, message count)."""
        if self._topics is None:
            summary = self._summary
            statistics = summary.statistics if summary is not None else None
            if summary is not None and statistics is not None:
                self._topics = {
                    channel.topic: (
                        _schema_name(summary.schemas.get(channel.schema_id)),
                        statistics.channel_message_counts.get(channel.id, 0),
                    )
                    for channel in summary.channels.values()
                }
            else:
                counts: Counter[str] = Counter()
                names: dict[str, str] = {}
                for schema, channel, _ in self._raw_messages(None):
                    counts[channel.topic] += 1
                    names[channel.topic] = _schema_name(schema)
                self._topics = {topic: (names[topic], counts[topic]) for topic in counts}
        return self._topics

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[ImageMessage | JsonMessage]:
        """Messages of ``topics`` (all when None) in file order, decoded."""
        wanted = None if topics is None else set(topics)
        for schema, channel, message in self._raw_messages(wanted):
            with _corruption_as_read_error(self.path):
                decoded = self._decode(schema, channel, message)
            yield decoded

    # -- internals --------------------------------------------------------------------------

    def _raw_messages(self, topics: set[str] | None) -> Iterator[tuple[Schema | None, Channel, Message]]:
        if not self._is_open:
            raise SessionReadError(f"{self.path}: reader is not open; call open() or use it in a with block")
        with open(self.path, "rb") as file, _corruption_as_read_error(self.path):
            if not self.truncated:
                yield from make_reader(file, validate_crcs=True).iter_messages(topics, log_time_order=False)
                return
            schemas_by_id: dict[int, Schema] = {}
            channels: dict[int, Channel] = {}
            records = StreamReader(_Prefix(file, self._data_end), validate_crcs=True).records
            try:
                for record in records:
                    if isinstance(record, Schema):
                        schemas_by_id[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Message):
                        channel = channels[record.channel_id]
                        if topics is None or channel.topic in topics:
                            yield schemas_by_id.get(channel.schema_id), channel, record
            except EndOfFile:
                return  # the end of the last complete record: where the file was cut

    def _scan(self, file: IO[bytes], size: int) -> tuple[int, bool, list[Metadata | Attachment]]:
        """Walk the top-level records: (end of the last complete one, footer found, the
        metadata and attachment records). Reads record heads only, seeking past bodies."""
        offset = len(MCAP0_MAGIC)
        records: list[Metadata | Attachment] = []
        complete = False
        while offset + _RECORD_HEAD.size <= size:
            file.seek(offset)
            opcode, length = _RECORD_HEAD.unpack(file.read(_RECORD_HEAD.size))
            end = offset + _RECORD_HEAD.size + length
            if offset == len(MCAP0_MAGIC) and opcode != Opcode.HEADER:
                raise SessionReadError(f"{self.path}: not an MCAP file (no header record after the magic)")
            if end > size:
                break
            if opcode in (Opcode.METADATA, Opcode.ATTACHMENT):
                file.seek(offset)
                records.append(cast("Metadata | Attachment", next(StreamReader(file, skip_magic=True).records)))
            offset = end
            if opcode == Opcode.FOOTER:
                file.seek(end)
                complete = file.read(len(MCAP0_MAGIC)) == MCAP0_MAGIC
                break
        if offset == len(MCAP0_MAGIC):
            raise SessionReadError(f"{self.path}: cut short inside its MCAP header ({size} bytes)")
        return offset, complete, records

    def _decode_metadata(self, record: Metadata) -> dict[str, Any]:
        try:
            return {key: json.loads(value) for key, value in record.metadata.items()}
        except json.JSONDecodeError as exc:
            raise SessionReadError(f"{self.path}: session metadata is not JSON-encoded ({exc})") from exc

    def _decode(self, schema: Schema | None, channel: Channel, message: Message) -> ImageMessage | JsonMessage:
        if channel.message_encoding == schemas.JSON_MESSAGE_ENCODING:
            return JsonMessage(channel.topic, message.log_time, json.loads(message.data))
        if (
            channel.message_encoding == schemas.IMAGE_MESSAGE_ENCODING
            and _schema_name(schema) == schemas.IMAGE_SCHEMA_NAME
        ):
            image = RawImage.FromString(message.data)
            return ImageMessage(channel.topic, message.log_time, image.frame_id, self._pixels(channel.topic, image))
        raise SessionReadError(
            f"{self.path}: topic {channel.topic} has {channel.message_encoding!r} messages of schema "
            f"{_schema_name(schema)!r}; only JSON and foxglove.RawImage are read"
        )

    def _pixels(self, topic: str, image: RawImage) -> np.ndarray:
        dtype = schemas.ENCODING_DTYPES.get(image.encoding)
        if dtype is None:
            raise SessionReadError(
                f"{self.path}: {topic} image encoding {image.encoding!r} is not one of "
                f"{sorted(schemas.ENCODING_DTYPES)}"
            )
        row_bytes = image.width * dtype.itemsize
        step = image.step or row_bytes
        if step < row_bytes or len(image.data) < step * image.height:
            raise SessionReadError(
                f"{self.path}: {topic} image of {len(image.data)} bytes does not hold "
                f"{image.height} rows of {image.width} {image.encoding} pixels (step {step})"
            )
        rows = np.frombuffer(image.data, np.uint8, count=step * image.height).reshape(image.height, step)
        return rows[:, :row_bytes].view(dtype)  # drops any row padding (step > row bytes)


@contextmanager
def _corruption_as_read_error(path: str) -> Iterator[None]:
    """Turn what the mcap library, protobuf and the decompressors raise on damaged data into
    a ``SessionReadError`` naming the file."""
    try:
        yield
    except SessionReadError:
        raise
    except _CORRUPT as exc:
        raise SessionReadError(f"{path}: corrupt MCAP data ({type(exc).__name__}: {exc})") from exc


class _Prefix(io.RawIOBase):
    """The first ``end`` bytes of ``file``: of a cut-short file, the records it holds whole."""

    def __init__(self, file: io.BufferedIOBase, end: int):
        file.seek(0)
        self._file = file
        self._end = end

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        count = max(0, min(len(buffer), self._end - self._file.tell()))
        return self._file.readinto(memoryview(buffer)[:count]) if count else 0


def _schema_name(schema: Schema | None) -> str:
    return schema.name if schema is not None else ""
