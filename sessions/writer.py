"""Non-blocking MCAP session recorder: the loop enqueues, a writer thread serialises and writes.

The producer calls (``write_image``, ``write_json``, ``attach``) only copy their input and
``put_nowait`` it on a bounded queue; protobuf/JSON serialisation, compression and file I/O
all run on the writer thread. When the queue is past its soft limit, messages of droppable
topics are dropped; when it is full, any message is dropped; both are counted in ``stats``.
Each chunk is flushed to the OS as soon as it is complete, so a process killed mid-run
(SIGKILL) leaves every complete chunk readable (``sessions.reader``). Power loss can still
lose what the OS had not yet written to disk.
"""

from __future__ import annotations

import json
import math
import os
import queue
import sys
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import IO, Any, NamedTuple

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from sessions import schemas

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
# Bytes a Message record adds to its payload inside a chunk: opcode, length, channel id,
# sequence, log and publish times.
_MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
_STOP = object()


def _varint(value: int) -> bytes:
    """Protobuf base-128 varint."""
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


# RawImage.data is appended to the other fields as its own length-delimited field (protobuf
# parsers take fields in any order): one copy of the pixels instead of three, which for a
# 620 x 620 mono16 frame cuts the writer's time holding the GIL from ~160 to ~20 us.
_DATA_TAG = _varint(RawImage.DESCRIPTOR.fields_by_name["data"].number << 3 | 2)


class SessionWriteError(RuntimeError):
    """Recording a session failed; the message names the file and the cause."""


@dataclass(frozen=True)
class WriterStats:
    """Counters since ``open()``.

    ``written``: messages handed to the MCAP writer; ``dropped_droppable``: messages of
    droppable topics dropped (queue past its soft limit, or full); ``dropped_essential``:
    other messages and attachments dropped because the queue was full; ``bytes``: serialised
    message payload bytes written, before chunk compression.
    """

    written: int = 0
    dropped_droppable: int = 0
    dropped_essential: int = 0
    bytes: int = 0


class _Image(NamedTuple):
    topic: str
    log_time_ns: int
    frame_id: str
    encoding: str
    array: np.ndarray


class _Json(NamedTuple):
    topic: str
    log_time_ns: int
    value: Any


class _Attachment(NamedTuple):
    name: str
    media_type: str
    log_time_ns: int
    data: bytes


class SessionWriter:
    """Records one session to ``path`` (a new ``.mcap`` file; an existing file is refused).

    ``metadata`` becomes the ``benchctl.session`` metadata record, each value JSON-encoded
    (MCAP metadata values are strings). ``compression``: "zstd", "lz4" or "none", applied per
    chunk; ``chunk_size_bytes``: uncompressed chunk size, which bounds what a crash loses;
    ``queue_size``: messages the queue holds (memory ~ queue_size x largest image);
    ``droppable_topics``: topics dropped first under back-pressure, once the queue holds
    ``soft_limit`` x queue_size messages.

    The constructor does no I/O and starts no thread: ``open()`` / ``with`` does. The producer
    methods are meant for the loop thread; each returns True if the message was queued and
    False if it was dropped, and raises ``SessionWriteError`` if the writer thread has failed.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Any],
        compression: str = "zstd",
        chunk_size_bytes: int = 4 * 1024 * 1024,
        queue_size: int = 512,
        droppable_topics: Iterable[str] = schemas.DEFAULT_DROPPABLE,
        soft_limit: float = 0.5,
    ):
        self.path = os.fspath(path)
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if chunk_size_bytes < 1:
            raise ValueError(f"chunk_size_bytes must be positive, got {chunk_size_bytes}")
        if queue_size < 2:
            raise ValueError(f"queue_size must be at least 2, got {queue_size}")
        if not 0.0 < soft_limit <= 1.0:
            raise ValueError(f"soft_limit must be in (0, 1], got {soft_limit}")
        self._metadata = _encode_metadata(metadata)
        self._compression = _COMPRESSION[compression]
        self._chunk_size = chunk_size_bytes
        self._droppable = frozenset(droppable_topics)
        self._soft_cap = max(1, int(queue_size * soft_limit))
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._drop_lock = threading.Lock()
        self._dropped_droppable = 0
        self._dropped_essential = 0
        self._written = 0
        self._bytes = 0
        self._file: IO[bytes] | None = None
        self._mcap: Writer | None = None
        self._thread: threading.Thread | None = None
        self._channels: dict[str, int] = {}  # these three: writer thread only
        self._schema_ids: dict[str, int] = {}
        self._chunk_bytes = 0
        self._error: Exception | None = None
        self._error_reported = False
        self._closed = False

    # -- lifecycle (caller thread) ----------------------------------------------------------

    def open(self) -> SessionWriter:
        """Create the file, write header and metadata, flush them, start the writer thread."""
        if self._thread is not None or self._closed:
            raise SessionWriteError(f"{self.path}: a SessionWriter opens once; make a new one for another session")
        try:
            self._file = open(self.path, "xb")
        except FileExistsError:
            raise SessionWriteError(f"{self.path}: file exists; record each session to a new file") from None
        except OSError as exc:
            raise SessionWriteError(f"{self.path}: cannot create the session file ({exc.strerror})") from exc
        try:
            # Chunks are finished by _write_message (and flushed), never by mcap itself.
            self._mcap = Writer(self._file, chunk_size=sys.maxsize, compression=self._compression)
            self._mcap.start(profile="", library=f"benchctl.sessions {LIBRARY_IDENTIFIER}")
            self._mcap.add_metadata(schemas.SESSION_METADATA, self._metadata)
            self._file.flush()
        except OSError as exc:
            self._file.close()
            raise SessionWriteError(f"{self.path}: cannot write the session header ({exc})") from exc
        self._thread = threading.Thread(target=self._run, name="benchctl-session-writer", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Drain the queue, finish the file (summary, footer) and join the writer thread.

        Idempotent. Raises ``SessionWriteError`` if the writer thread failed and no producer
        call has reported it yet.
        """
        if self._closed:
            return
        self._closed = True
        if self._thread is None:
            return
        # The writer thread keeps consuming even after a failure, so this put cannot hang.
        self._queue.put(_STOP)
        self._thread.join()
        if self._error is not None and not self._error_reported:
            self._error_reported = True
            raise self._write_error() from self._error

    def __enter__(self) -> SessionWriter:
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def stats(self) -> WriterStats:
        return WriterStats(self._written, self._dropped_droppable, self._dropped_essential, self._bytes)

    # -- producer API (loop thread) ---------------------------------------------------------

    def write_image(
        self,
        topic: str,
        array: np.ndarray,
        log_time_ns: int,
        frame_id: str | int,
        encoding: str | None = None,
    ) -> bool:
        """Queue a 2-D image (height, width) as foxglove.RawImage; the array is copied.

        ``encoding`` defaults from the dtype: uint8 -> mono8, uint16 -> mono16, float32 ->
        32FC1; an explicit 32FC1 also accepts any float dtype (cast to float32 in the copy).
        ``frame_id`` is the loop frame number.
        """
        if topic not in schemas.IMAGE_TOPICS:
            raise ValueError(f"{topic!r} is not an image topic; image topics: {sorted(schemas.IMAGE_TOPICS)}")
        array = np.asarray(array)
        if array.ndim != 2:
            raise ValueError(f"{topic}: images are 2-D (height, width), got shape {array.shape}")
        encoding = encoding or _infer_encoding(topic, array.dtype)
        if encoding not in schemas.ENCODING_DTYPES:
            raise ValueError(f"{topic}: encoding must be one of {sorted(schemas.ENCODING_DTYPES)}, got {encoding!r}")
        dtype = schemas.ENCODING_DTYPES[encoding]
        if array.dtype.kind != dtype.kind or (array.dtype.itemsize != dtype.itemsize and encoding != "32FC1"):
            raise ValueError(f"{topic}: a {array.dtype} array cannot be written as {encoding}; convert it first")
        self._check_alive()
        # Copy now: the loop reuses its frame buffers.
        return self._put(_Image(topic, log_time_ns, str(frame_id), encoding, np.array(array, dtype, order="C")), topic)

    def write_json(self, topic: str, data: Mapping[str, Any], log_time_ns: int) -> bool:
        """Queue a JSON message (telemetry, estimate, command; see ``schemas.JSON_SCHEMAS``).

        Dicts, lists and arrays inside ``data`` are copied; numpy scalars and arrays are
        accepted; non-finite floats are written as null (JSON has no NaN).
        """
        if topic not in schemas.JSON_SCHEMAS:
            raise ValueError(f"{topic!r} is not a JSON topic; JSON topics: {sorted(schemas.JSON_SCHEMAS)}")
        self._check_alive()
        return self._put(_Json(topic, log_time_ns, _snapshot(data)), topic)

    def attach(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> bool:
        """Queue an attachment (e.g. the calibration file, ``psf_reference.npy``)."""
        self._check_alive()
        return self._put(_Attachment(name, media_type, log_time_ns, bytes(data)), None)

    def _check_alive(self) -> None:
        if self._error is not None:
            self._error_reported = True
            raise self._write_error() from self._error
        if self._thread is None or self._closed:
            raise SessionWriteError(f"{self.path}: session writer is not open; call open() or use it in a with block")

    def _put(self, item: object, topic: str | None) -> bool:
        droppable = topic in self._droppable
        if droppable and self._queue.qsize() >= self._soft_cap:
            self._count_drop(droppable)
            return False
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._count_drop(droppable)
            return False
        return True

    def _count_drop(self, droppable: bool) -> None:
        with self._drop_lock:
            if droppable:
                self._dropped_droppable += 1
            else:
                self._dropped_essential += 1

    def _write_error(self) -> SessionWriteError:
        cause = self._error
        return SessionWriteError(f"{self.path}: session writer thread failed: {type(cause).__name__}: {cause}")

    # -- writer thread ----------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                break
            if self._error is not None:
                continue  # keep draining so producers and close() never block on a dead writer
            try:
                self._write(item)
            except Exception as exc:  # re-raised on the caller's thread
                self._error = exc
        # Finish even after a failed message, so the file stays complete up to it.
        try:
            try:
                self._mcap.finish()
            finally:
                self._file.close()
        except Exception as exc:
            if self._error is None:
                self._error = exc

    def _write(self, item: object) -> None:
        if isinstance(item, _Image):
            self._write_message(item.topic, item.log_time_ns, _serialise_image(item))
        elif isinstance(item, _Json):
            data = json.dumps(_jsonable(item.value), allow_nan=False, separators=(",", ":")).encode()
            self._write_message(item.topic, item.log_time_ns, data)
        else:
            self._mcap.add_attachment(item.log_time_ns, item.log_time_ns, item.name, item.media_type, item.data)
            self._file.flush()

    def _write_message(self, topic: str, log_time_ns: int, data: bytes) -> None:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            channel_id = self._register(topic)
        self._mcap.add_message(channel_id, log_time_ns, data, log_time_ns)
        self._written += 1
        self._bytes += len(data)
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


def _encode_metadata(metadata: Mapping[str, Any]) -> dict[str, str]:
    encoded = {}
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise ValueError(f"session metadata keys must be str, got {key!r}")
        try:
            encoded[key] = json.dumps(_jsonable(value), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"session metadata {key!r} is not JSON-serialisable ({exc})") from exc
    return encoded


def _infer_encoding(topic: str, dtype: np.dtype) -> str:
    for encoding, encoding_dtype in schemas.ENCODING_DTYPES.items():
        if dtype.kind == encoding_dtype.kind and dtype.itemsize == encoding_dtype.itemsize:
            return encoding
    raise ValueError(f"{topic}: no image encoding for dtype {dtype}; use uint8, uint16 or float32")


def _serialise_image(image: _Image) -> bytes:
    height, width = image.array.shape
    seconds, nanos = divmod(image.log_time_ns, 1_000_000_000)
    fields = RawImage(
        timestamp=Timestamp(seconds=seconds, nanos=nanos),
        frame_id=image.frame_id,
        width=width,
        height=height,
        encoding=image.encoding,
        step=width * image.array.itemsize,
    ).SerializeToString()
    return b"".join((fields, _DATA_TAG, _varint(image.array.nbytes), image.array.data))


def _snapshot(value: Any) -> Any:
    """Copy the mutable containers and arrays a producer may reuse after the call."""
    if isinstance(value, Mapping):
        return {key: _snapshot(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_snapshot(item) for item in value]
    if isinstance(value, np.ndarray):
        return value.copy()
    return value


def _jsonable(value: Any) -> Any:
    """Plain JSON values: numpy to Python, non-finite floats to None."""
    if isinstance(value, Mapping):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "iub" or (value.dtype.kind == "f" and np.isfinite(value).all()):
            return value.tolist()  # already plain JSON values: skip the per-element walk
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
