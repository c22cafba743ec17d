"""Typed reader of a session ``.mcap`` file, including one cut short by a crash or damaged.

Messages come in file order, streamed one chunk at a time, from every intact chunk: each
chunk is parsed on its own and checked against its CRC, so a damaged chunk is skipped (and
named in ``damaged``) while the others are read. A file without footer (SIGKILL, power loss)
is read over its complete records (``truncated``); a file whose summary section is damaged
(its CRC, or records that do not parse) is read as if it had none (``summary_damaged``).
Where a damaged record's length sends the walk astray, it resumes at the next plausible
record (a known opcode whose length ends on another known opcode). The chunk indexes of an
intact summary give each chunk's place directly.
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import IO, Any, cast

import numpy as np
import zstandard
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC

from sessions import schemas

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_FOOTER_BYTES = _RECORD_HEAD.size + 8 + 8 + 4  # summary start, summary offset start, summary CRC
# Top-level records of a data section, and what may follow one.
_DATA_OPCODES = frozenset(
    {
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    }
)
_RESYNC_OPCODES = re.compile(
    bytes([b"["[0], Opcode.CHUNK, Opcode.ATTACHMENT, Opcode.METADATA, Opcode.DATA_END, b"]"[0]])
)
_RESYNC_BLOCK = 4 << 20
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
    ``end_state`` (the ``benchctl.end`` record, decoded likewise; None when the run did not
    get to write it: a file cut short), ``attachments`` (name -> bytes), ``truncated`` (True
    when the file has no footer), ``summary_damaged``, ``damaged`` (offset -> problem of each
    damaged part skipped so far; complete once the messages have been read;
    ``damage_report()`` says it in one line).
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        self.metadata: dict[str, Any] = {}
        self.end_state: dict[str, Any] | None = None
        self.attachments: dict[str, bytes] = {}
        self.truncated = False
        self.summary_damaged = False
        self.damaged: dict[int, str] = {}  # byte offset -> what was damaged there (skipped)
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
            footer = _footer(file, size)
            self.truncated = footer is None
            data_limit = size if footer is None else (footer[0] or size - len(MCAP0_MAGIC) - _FOOTER_BYTES)
            self._data_end, records = self._scan(file, data_limit)
            if footer is not None and footer[0]:
                self._summary = self._read_summary(file, size, *footer)
        sessions = [r for r in records if isinstance(r, Metadata) and r.name == schemas.SESSION_METADATA]
        if not sessions:
            raise SessionReadError(
                f"{self.path}: no {schemas.SESSION_METADATA!r} metadata record; not a benchctl session"
            )
        self.metadata = self._decode_metadata(sessions[0])
        ends = [r for r in records if isinstance(r, Metadata) and r.name == schemas.END_STATE]
        self.end_state = self._decode_metadata(ends[-1]) if ends else None
        self.attachments = {r.name: r.data for r in records if isinstance(r, Attachment)}
        self._is_open = True
        return self

    def damage_report(self) -> str | None:
        """One line on what was damaged and skipped, or None for an intact file."""
        parts = []
        if self.damaged:
            where = ", ".join(str(offset) for offset in sorted(self.damaged)[:5])
            more = ", ..." if len(self.damaged) > 5 else ""
            parts.append(
                f"{len(self.damaged)} damaged part(s) skipped (at byte {where}{more}: "
                f"{self.damaged[min(self.damaged)]})"
            )
        if self.summary_damaged:
            parts.append("its summary section is damaged and was not used")
        return "; ".join(parts) or None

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
        schemas_by_id: dict[int, Schema] = dict(self._summary.schemas) if self._summary else {}
        channels: dict[int, Channel] = dict(self._summary.channels) if self._summary else {}
        with open(self.path, "rb") as file:
            for offset, end in self._data_records(file):
                file.seek(offset)
                data = file.read(end - offset)
                try:
                    records = _parse(data)
                except (*_CORRUPT, zlib.error, EOFError) as exc:
                    self.damaged[offset] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:120]}"
                    continue
                for record in records:
                    if isinstance(record, Schema):
                        schemas_by_id[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Message):
                        channel = channels.get(record.channel_id)
                        if channel is None:  # its channel record was in a damaged chunk
                            self.damaged.setdefault(offset, "messages of a channel whose record was lost")
                            continue
                        if topics is None or channel.topic in topics:
                            yield schemas_by_id.get(channel.schema_id), channel, record

    def _data_records(self, file: IO[bytes]) -> Iterator[tuple[int, int]]:
        """(start, end) of the records that carry messages, in file order."""
        indexes = self._summary.chunk_indexes if self._summary is not None else []
        if indexes:
            for index in sorted(indexes, key=lambda c: c.chunk_start_offset):
                yield index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
            return
        for offset, opcode, end in self._records(file, len(MCAP0_MAGIC), self._data_end):
            if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK):
                yield offset, end

    def _records(self, file: IO[bytes], start: int, limit: int) -> Iterator[tuple[int, int, int]]:
        """(offset, opcode, end) of the top-level records in [start, limit) up to the data
        end record; where a record's head makes no sense, from the next plausible one on."""
        offset = start
        while offset + _RECORD_HEAD.size <= limit:
            file.seek(offset)
            opcode, length = _RECORD_HEAD.unpack(file.read(_RECORD_HEAD.size))
            end = offset + _RECORD_HEAD.size + length
            if (opcode not in _DATA_OPCODES and opcode != Opcode.HEADER) or end > limit:
                resumed = _resync(file, offset + 1, limit)
                if resumed is None:
                    return  # the end of the last complete record: where the file was cut
                self.damaged.setdefault(offset, f"a record head that makes no sense (opcode {opcode})")
                offset = resumed
                continue
            yield offset, opcode, end
            if opcode == Opcode.DATA_END:
                return
            offset = end

    def _scan(self, file: IO[bytes], limit: int) -> tuple[int, list[Metadata | Attachment]]:
        """Walk the top-level records of the data section: (end of the last complete one, the
        metadata and attachment records). Reads record heads only, seeking past bodies."""
        file.seek(len(MCAP0_MAGIC))
        head = file.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            raise SessionReadError(f"{self.path}: cut short inside its MCAP header ({limit} bytes)")
        opcode, length = _RECORD_HEAD.unpack(head)
        if opcode != Opcode.HEADER:
            raise SessionReadError(f"{self.path}: not an MCAP file (no header record after the magic)")
        if len(MCAP0_MAGIC) + _RECORD_HEAD.size + length > limit:
            raise SessionReadError(f"{self.path}: cut short inside its MCAP header ({limit} bytes)")
        records: list[Metadata | Attachment] = []
        data_end = len(MCAP0_MAGIC)
        for offset, opcode, end in self._records(file, len(MCAP0_MAGIC), limit):
            if opcode in (Opcode.METADATA, Opcode.ATTACHMENT):
                file.seek(offset)
                try:
                    record = next(StreamReader(io.BytesIO(file.read(end - offset)), skip_magic=True).records)
                    records.append(cast("Metadata | Attachment", record))
                except _CORRUPT as exc:
                    self.damaged[offset] = f"a metadata or attachment record ({type(exc).__name__})"
            data_end = end
        return data_end, records

    def _read_summary(self, file: IO[bytes], size: int, summary_start: int, summary_crc: int) -> Summary | None:
        """The summary section if its CRC holds and it parses; else None and ``summary_damaged``."""
        footer_start = size - len(MCAP0_MAGIC) - _FOOTER_BYTES
        file.seek(summary_start)
        # The CRC covers the summary section and the footer up to the CRC field itself.
        section = file.read(footer_start - summary_start + _FOOTER_BYTES - 4)
        if summary_crc and zlib.crc32(section) != summary_crc:
            self.summary_damaged = True
            return None
        try:
            file.seek(0)
            return make_reader(file).get_summary()
        except _CORRUPT:
            self.summary_damaged = True
            return None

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


def _footer(file: IO[bytes], size: int) -> tuple[int, int] | None:
    """(summary start, summary CRC) from the footer of a finished file, None without one."""
    if size < 2 * len(MCAP0_MAGIC) + _FOOTER_BYTES:
        return None
    file.seek(size - len(MCAP0_MAGIC) - _FOOTER_BYTES)
    tail = file.read(_FOOTER_BYTES + len(MCAP0_MAGIC))
    opcode, length = _RECORD_HEAD.unpack_from(tail)
    if (
        opcode != Opcode.FOOTER
        or length != _FOOTER_BYTES - _RECORD_HEAD.size
        or tail[-len(MCAP0_MAGIC) :] != MCAP0_MAGIC
    ):
        return None
    summary_start, _, summary_crc = struct.unpack_from("<QQI", tail, _RECORD_HEAD.size)
    return (summary_start if summary_start < size else 0), summary_crc


def _parse(data: bytes) -> list:
    """The records of one top-level record's bytes: a chunk's inner records, CRC checked."""
    record = next(StreamReader(io.BytesIO(data), skip_magic=True, emit_chunks=True).records)
    if isinstance(record, Chunk):
        return breakup_chunk(record, validate_crc=True)
    return [record]


def _resync(file: IO[bytes], start: int, limit: int) -> int | None:
    """The offset of the next plausible top-level record in [start, limit): a chunk,
    attachment, metadata or data-end opcode whose length ends exactly at ``limit`` or on
    another known opcode. A random match needs the length's high bytes to be zero too."""
    position = start
    while position < limit:
        file.seek(position)
        block = file.read(min(_RESYNC_BLOCK, limit - position))
        for match in _RESYNC_OPCODES.finditer(block):
            offset = position + match.start()
            if offset + _RECORD_HEAD.size > limit:
                return None
            if match.start() + _RECORD_HEAD.size <= len(block):
                _, length = _RECORD_HEAD.unpack_from(block, match.start())
            else:
                file.seek(offset)
                _, length = _RECORD_HEAD.unpack(file.read(_RECORD_HEAD.size))
            end = offset + _RECORD_HEAD.size + length
            if end == limit:
                return offset
            if end < limit:
                file.seek(end)
                if file.read(1)[0] in _DATA_OPCODES:
                    return offset
        position += max(1, len(block) - _RECORD_HEAD.size)
    return None


def _schema_name(schema: Schema | None) -> str:
    return schema.name if schema is not None else ""
