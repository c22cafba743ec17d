"""Non-blocking MCAP session recorder: the loop copies each message into shared memory, a
writer process serialises, compresses and writes it.

The producer calls (``write_image``, ``write_json``, ``write_messages``, ``attach``) copy
their input into a shared-memory ring (``sessions.ring``) as one record and announce it with
one byte on a pipe: a memcpy, a small pickle and a write(2); ``write_messages`` makes one
record of a whole loop frame, most of its cost the copy of the WFS image (the loop's
``record`` stage: ``record_p50_ms`` in benchmarks/results/closed_loop.json, ``timings``).
Protobuf/JSON serialisation, chunk compression (zstd level 1) and file I/O
(``writer_cpu_ms_per_frame`` there) run in the writer process (``sessions.writer_process``),
outside the loop's GIL, which gives each record's space back once it has taken it. When the ring is past its
soft limit (in records or bytes), records of droppable topics only are dropped; a record that
does not fit is dropped; the messages of both are counted in ``stats``. The writer process
still needs CPU time: on a 2-core machine whose loop keeps both cores busy, recording slows
the loop by the time it takes.

Each chunk is flushed to the OS as soon as it is complete. If the loop process dies without
``close()`` (SIGKILL, a crash), the writer process writes every message it was handed,
flushes the open chunk and exits without a summary, so the file reads as cut short
(``sessions.reader``) and holds all the loop had handed over. If both die, every complete
chunk stays readable. Power loss can still lose what the OS had not yet written to disk.

``open()`` starts the writer process by fork+exec of this Python (never a bare fork, unsafe
in a process with torch/OpenMP threads) in its own session, so a Ctrl-C at the terminal does
not reach it (and it ignores SIGINT): the loop decides when the session ends. ``open()``
returns once that process has written the file header (a fresh interpreter importing numpy,
mcap and protobuf: a fraction of a second). POSIX only.
"""

from __future__ import annotations

import errno
import json
import mmap
import os
import pickle
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from sessions import schemas, writer_process
from sessions.live import DEFAULT_IMAGE_INTERVAL_S
from sessions.ring import RingWriter, buffer_bytes, padded
from sessions.writer_process import COMPRESSION, FAILED, FINISH, PAYLOAD_BYTES, RECORD, STATS_BYTES, WRITTEN, jsonable

_PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The writer process's whole program: the package root goes first on its path, so it runs
# this sessions package whatever its working directory holds.
_CHILD = "import sys; sys.path.insert(0, sys.argv[1]); from sessions.writer_process import main; main(sys.argv[2:])"
_PICKLE = pickle.HIGHEST_PROTOCOL


class SessionWriteError(RuntimeError):
    """Recording a session failed; the message names the file and the cause."""


class SessionFileExists(SessionWriteError):
    """``open()`` found the session file already there: another run's, never replaced."""


@dataclass(frozen=True)
class WriterStats:
    """Counters since ``open()``.

    ``written``: messages handed to the MCAP writer; ``dropped_droppable``: messages of
    droppable topics dropped (ring past its soft limit, or full); ``dropped_essential``:
    other messages and attachments dropped because the ring was full; ``bytes``: serialised
    message payload bytes written, before chunk compression.
    """

    written: int = 0
    dropped_droppable: int = 0
    dropped_essential: int = 0
    bytes: int = 0


class SessionWriter:
    """Records one session to ``path`` (a new ``.mcap`` file; an existing file is refused).

    ``metadata`` becomes the ``benchctl.session`` metadata record, each value JSON-encoded
    (MCAP metadata values are strings). ``compression``: "zstd", "lz4" or "none", applied per
    chunk; ``chunk_size_bytes``: uncompressed chunk size, which bounds what a crash of both
    processes loses; ``queue_size``: records (producer calls) the ring holds at most;
    ``buffer_bytes``: size of the shared-memory ring (a 620 x 620 mono16 frame takes 0.77 MB);
    ``droppable_topics``: topics dropped first under back-pressure, once the ring holds
    ``soft_limit`` x queue_size records or ``soft_limit`` x buffer_bytes bytes. ``live``:
    (host, port) to serve every recorded message on over Foxglove's WebSocket protocol from
    the writer process as well (``sessions.live``; images at most ``live_image_interval_s``
    apart per topic); port 0 takes a free one, ``live_port`` says which after ``open()``.

    The constructor does no I/O and starts nothing: ``open()`` / ``with`` does. The producer
    methods are meant for the loop thread (a lock makes them safe from several); each returns
    True if the message was queued and False if it was dropped, and raises
    ``SessionWriteError`` if the writer process has failed.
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
        buffer_bytes: int = 64 * 1024 * 1024,
        live: tuple[str, int] | None = None,
        live_image_interval_s: float = DEFAULT_IMAGE_INTERVAL_S,
    ):
        self.path = os.fspath(path)
        if compression not in COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(COMPRESSION)}, got {compression!r}")
        if chunk_size_bytes < 1:
            raise ValueError(f"chunk_size_bytes must be positive, got {chunk_size_bytes}")
        if queue_size < 2:
            raise ValueError(f"queue_size must be at least 2, got {queue_size}")
        if not 0.0 < soft_limit <= 1.0:
            raise ValueError(f"soft_limit must be in (0, 1], got {soft_limit}")
        if buffer_bytes < 64 * 1024:
            raise ValueError(f"buffer_bytes must be at least 64 KiB, got {buffer_bytes}")
        if live_image_interval_s < 0:
            raise ValueError(f"live_image_interval_s must be 0 or more, got {live_image_interval_s}")
        self._session = (
            _encode_metadata(metadata),
            compression,
            chunk_size_bytes,
            (*live, live_image_interval_s) if live is not None else None,
        )
        self.live_port: int | None = None  # the port the live view serves on, once open()
        self._droppable = frozenset(droppable_topics)
        self._queue_size = queue_size
        self._soft_count = max(1, int(queue_size * soft_limit))
        self._buffer_bytes = buffer_bytes
        self._soft_bytes = int(buffer_bytes * soft_limit)
        self._lock = threading.Lock()  # one producer call at a time, and close() between them
        self._dropped_droppable = 0
        self._dropped_essential = 0
        self._final: tuple[int, int] = (0, 0)  # written, bytes: what close() read last
        self._process: subprocess.Popen | None = None
        self._shared: mmap.mmap | None = None
        self._view: memoryview | None = None
        self._stats: memoryview | None = None
        self._ring: RingWriter | None = None
        self._wake = -1
        self._results: Connection | None = None
        self._error: tuple[str, BaseException | None] | None = None  # message, cause
        self._error_reported = False
        self._closed = False

    # -- lifecycle (caller thread) ----------------------------------------------------------

    def open(self) -> SessionWriter:
        """Create the file, start the writer process and wait until it has written and
        flushed the header and metadata."""
        if self._process is not None or self._closed:
            raise SessionWriteError(f"{self.path}: a SessionWriter opens once; make a new one for another session")
        try:
            file = open(self.path, "xb")
        except FileExistsError:
            raise SessionFileExists(f"{self.path}: file exists; record each session to a new file") from None
        except OSError as exc:
            raise SessionWriteError(f"{self.path}: cannot create the session file ({exc.strerror})") from exc
        try:
            with file:  # the writer process has its own descriptor of it
                self._start(file.fileno())
        except BaseException:
            # Nothing was recorded: a stub (0 bytes or a bare header) would only block the
            # next run's name and read as a session that never ran.
            os.unlink(self.path)
            raise
        return self

    def _start(self, file_fd: int) -> None:
        size = STATS_BYTES + buffer_bytes(self._buffer_bytes)
        wake_read, self._wake = os.pipe()
        result_read, result_write = os.pipe()
        self._results = Connection(result_read, writable=False)
        shared_fd = -1
        try:
            try:
                try:
                    shared_fd = _shared_memory(size)
                except OSError as exc:
                    if exc.errno != errno.EFBIG:
                        raise
                    raise SessionWriteError(
                        f"{self.path}: the process's file-size limit (ulimit -f) is below the "
                        f"{size / 2**20:.0f} MiB shared-memory buffer of the recording, which "
                        "counts against it; raise the limit (ulimit -f unlimited) or record "
                        "with a smaller buffer_bytes"
                    ) from None
                self._shared = mmap.mmap(shared_fd, size)
                self._view = memoryview(self._shared)
                self._stats = self._view[:STATS_BYTES].cast("Q")
                self._ring = RingWriter(self._view[STATS_BYTES:])
                self._queue_session()
                os.set_blocking(self._wake, False)  # from now on a full pipe drops a message, never waits
                fds = (shared_fd, wake_read, result_write, file_fd)
                self._process = subprocess.Popen(
                    [sys.executable, "-c", _CHILD, _PACKAGE_ROOT, *map(str, fds)],
                    pass_fds=fds,
                    stdin=subprocess.DEVNULL,
                    start_new_session=True,
                )
            finally:
                for fd in (shared_fd, wake_read, result_write):
                    if fd >= 0:
                        os.close(fd)
            message = self._results.recv()
        except BaseException as exc:  # EOFError: it exited before reporting; or a Ctrl-C while waiting
            code = self._shutdown()
            self._process = None  # as if never opened: close() has nothing to do
            if isinstance(exc, SessionWriteError):
                raise
            if isinstance(exc, EOFError):
                raise SessionWriteError(
                    f"{self.path}: the session writer process exited (code {code}) before "
                    "writing the header; its error is on stderr"
                ) from None
            if isinstance(exc, OSError):
                raise SessionWriteError(f"{self.path}: cannot start the session writer process ({exc})") from exc
            raise
        if message[0] == "ready":
            self.live_port = message[1]
        else:
            self._shutdown()
            self._process = None
            _, name, text, cause = message
            if name == "LiveServerError":
                raise SessionWriteError(text) from _cause(cause)
            raise SessionWriteError(f"{self.path}: cannot write the session header ({name}: {text})") from _cause(cause)

    def _queue_session(self) -> None:
        """The first record: what the writer process needs to write the header."""
        head = pickle.dumps(self._session, _PICKLE)
        record = self._ring.reserve(writer_process.record_bytes(head, 0))
        if record is None:
            raise SessionWriteError(
                f"{self.path}: the session metadata ({len(head)} bytes pickled) does not fit "
                f"buffer_bytes={self._buffer_bytes}"
            )
        writer_process.pack_head(record, head)
        self._ring.commit()
        os.write(self._wake, RECORD)

    def close(self) -> None:
        """Let the writer process write what is queued and finish the file (summary, footer);
        wait for it to exit.

        Idempotent. Raises ``SessionWriteError`` if the writer process failed and no producer
        call has reported it yet.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._process is None:
            return
        try:
            os.set_blocking(self._wake, True)
            os.write(self._wake, FINISH)
        except BrokenPipeError:
            pass  # already gone: its exit code tells
        code = self._shutdown()
        if code != 0 and self._error is None:
            self._died(code)
        if self._error is not None and not self._error_reported:
            self._error_reported = True
            raise SessionWriteError(self._error[0]) from self._error[1]

    def _shutdown(self) -> int | None:
        """Close the wake-up pipe, take what the writer process sent until it exits and free
        the shared memory; its exit code (None if it never started)."""
        os.close(self._wake)
        while True:
            try:
                self._take_message(self._results.recv())
            except EOFError:
                break
        self._results.close()
        code = self._process.wait() if self._process is not None else None
        with self._lock:  # against a concurrent ``stats``
            if self._stats is not None:
                self._final = (self._stats[WRITTEN], self._stats[PAYLOAD_BYTES])
            # Unmapped with the last view of it, which an exception's traceback may still hold.
            self._ring = self._stats = self._view = self._shared = None
        return code

    def __enter__(self) -> SessionWriter:
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def stats(self) -> WriterStats:
        with self._lock:
            stats = self._stats  # None before open() and after close()
            written, nbytes = self._final if stats is None else (stats[WRITTEN], stats[PAYLOAD_BYTES])
            return WriterStats(written, self._dropped_droppable, self._dropped_essential, nbytes)

    @property
    def pid(self) -> int | None:
        """Process id of the writer process, from ``open()`` until ``close()``; else None."""
        return self._process.pid if self._process is not None and not self._closed else None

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
        return self.write_messages(log_time_ns, images=[(topic, array, frame_id, encoding)])

    def write_json(self, topic: str, data: Mapping[str, Any], log_time_ns: int) -> bool:
        """Queue a JSON message (telemetry, estimate, command; see ``schemas.JSON_SCHEMAS``).

        ``data`` is copied (pickled); numpy scalars and arrays are accepted; non-finite floats
        are written as null (JSON has no NaN). A value that cannot be pickled raises ValueError.
        """
        return self.write_messages(log_time_ns, json_messages=[(topic, data)])

    def write_messages(
        self,
        log_time_ns: int,
        images: Iterable[tuple] = (),
        json_messages: Iterable[tuple[str, Mapping[str, Any]]] = (),
    ) -> bool:
        """Queue several messages stamped ``log_time_ns`` as one record of the ring: one loop
        frame's topics for one pickle, one reservation and one wake-up byte. ``images``:
        (topic, array, frame_id[, encoding]) as ``write_image``; ``json_messages``: (topic,
        data) as ``write_json``. All are queued or none; they count as droppable only if every
        topic is. Each call into this writer runs on a cache the loop's own arrays have just
        evicted, so it costs about the same however small the message, and the per-message
        calls of one frame cost several times one batch.
        """
        items: list[tuple] = []
        arrays: list[tuple[np.ndarray, np.dtype]] = []
        for image in images:
            item, array, dtype = _image_item(*image)
            items.append(item)
            arrays.append((array, dtype))
        for topic, data in json_messages:
            if topic not in schemas.JSON_SCHEMAS:
                raise ValueError(f"{topic!r} is not a JSON topic; JSON topics: {sorted(schemas.JSON_SCHEMAS)}")
            items.append(("json", topic, _plain(data)))
        if not items:
            raise ValueError("write_messages: no images and no JSON messages given")
        topics = [item[1] for item in items]
        droppable = all(topic in self._droppable for topic in topics)
        return self._put(", ".join(topics), ("messages", log_time_ns, items), arrays, droppable, len(items))

    def write_metadata(self, name: str, metadata: Mapping[str, Any]) -> bool:
        """Queue an MCAP metadata record ``name`` (e.g. the end state, ``schemas.END_STATE``),
        each value JSON-encoded as in the session metadata."""
        return self._put(f"metadata {name}", ("metadata", name, _encode_metadata(metadata)), b"", False, 1)

    def attach(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> bool:
        """Queue an attachment (e.g. the calibration file, ``psf_reference.npy``); one larger
        than the ring is dropped."""
        return self._put(f"attachment {name}", ("attachment", name, media_type, log_time_ns), bytes(data), False, 1)

    def _put(
        self, what: str, head: tuple, payload: list[tuple[np.ndarray, np.dtype]] | bytes, droppable: bool, count: int
    ) -> bool:
        """Copy one record into the ring and announce it; False if it was dropped. ``payload``:
        the images' (array, encoding dtype), each copied 8-aligned after the head, or bytes;
        ``count``: messages it holds."""
        try:
            head_bytes = pickle.dumps(head, _PICKLE)
        except Exception as exc:  # pickle raises TypeError, AttributeError or PicklingError
            raise ValueError(
                f"{what}: the message cannot be recorded ({type(exc).__name__}: {exc}); "
                "give plain dicts, lists, numbers, strings and arrays"
            ) from exc
        if isinstance(payload, bytes):
            nbytes = len(payload)
        else:
            nbytes = sum(padded(array.size * dtype.itemsize) for array, dtype in payload)
        with self._lock:
            self._check_alive()
            ring = self._ring
            pending = ring.pending
            if droppable and (pending >= self._soft_count or ring.used_bytes >= self._soft_bytes):
                return self._drop(droppable, count)
            record = (
                ring.reserve(writer_process.record_bytes(head_bytes, nbytes)) if pending < self._queue_size else None
            )
            if record is None:
                self._check_running()  # a dead writer process shows as a ring that stays full
                return self._drop(droppable, count)
            body = writer_process.pack_head(record, head_bytes)
            if isinstance(payload, bytes):
                body[:nbytes] = payload
            else:
                offset = 0
                for array, dtype in payload:  # the copy, cast to the encoding's dtype, straight into the ring
                    size = array.size * dtype.itemsize
                    np.copyto(np.frombuffer(body[offset : offset + size], dtype).reshape(array.shape), array)
                    offset += padded(size)
            try:
                os.write(self._wake, RECORD)
            except BlockingIOError:  # more wake-ups pending than the pipe holds: uncommitted, so dropped
                return self._drop(droppable, count)
            except BrokenPipeError:  # its end of the pipe closes only when it exits
                self._died(self._process.wait())
                self._check_alive()
            ring.commit()
            return True

    def _drop(self, droppable: bool, count: int) -> bool:
        if droppable:
            self._dropped_droppable += count
        else:
            self._dropped_essential += count
        return False

    def _check_alive(self) -> None:
        if self._error is None and self._stats is not None and self._stats[FAILED]:
            self._take_message(self._results.recv())  # sent before the flag was set
        if self._error is not None:
            self._error_reported = True
            raise SessionWriteError(self._error[0]) from self._error[1]
        if self._process is None or self._closed:
            raise SessionWriteError(f"{self.path}: session writer is not open; call open() or use it in a with block")

    def _check_running(self) -> None:
        code = self._process.poll()
        if code is not None:
            self._died(code)
            self._check_alive()

    def _died(self, code: int) -> None:
        self._error = (
            f"{self.path}: the session writer process died (exit code {code}); the file may be cut short",
            None,
        )

    def _take_message(self, message: tuple) -> None:
        if message[0] == "error" and self._error is None:
            _, name, text, cause = message
            self._error = (f"{self.path}: session writer process failed: {name}: {text}", _cause(cause))


def _shared_memory(size: int) -> int:
    """A descriptor of ``size`` bytes of anonymous shared memory, freed with the last process
    that holds it, so a killed session leaves nothing behind (no name in /dev/shm)."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("benchctl-session-ring")
    else:  # macOS: an unlinked temporary file
        with tempfile.TemporaryFile() as file:
            fd = os.dup(file.fileno())
    os.ftruncate(fd, size)
    return fd


def _cause(pickled: bytes | None) -> BaseException | None:
    return pickle.loads(pickled) if pickled is not None else None


def _encode_metadata(metadata: Mapping[str, Any]) -> dict[str, str]:
    encoded = {}
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise ValueError(f"session metadata keys must be str, got {key!r}")
        try:
            encoded[key] = json.dumps(jsonable(value), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"session metadata {key!r} is not JSON-serialisable ({exc})") from exc
    return encoded


def _image_item(
    topic: str, array: np.ndarray, frame_id: str | int, encoding: str | None = None
) -> tuple[tuple, np.ndarray, np.dtype]:
    """(record item, array, encoding dtype) of one image, checked as ``write_image`` states."""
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
    return ("image", topic, str(frame_id), encoding, *array.shape), array, dtype


def _infer_encoding(topic: str, dtype: np.dtype) -> str:
    for encoding, encoding_dtype in schemas.ENCODING_DTYPES.items():
        if dtype.kind == encoding_dtype.kind and dtype.itemsize == encoding_dtype.itemsize:
            return encoding
    raise ValueError(f"{topic}: no image encoding for dtype {dtype}; use uint8, uint16 or float32")


_SCALARS = (int, float, str, type(None))


def _plain(value: Any) -> Any:
    """Mappings as dicts, tuples as lists and numeric arrays as nested lists, so that what is
    pickled needs no class the writer process might not import (a Mapping defined in
    ``__main__``); a list of floats also pickles several times faster than an ndarray, whose
    pickling goes through Python-level reduce hooks."""
    if isinstance(value, _SCALARS):  # first: most values are, and this test is cheaper than the ABC's
        return value
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value.tolist()
    if isinstance(value, Mapping):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    return value
