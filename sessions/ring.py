"""A single-producer, single-consumer ring of byte records in memory shared by two processes.

The producer reserves a record, fills it in place and commits it; the consumer reads the
records in commit order and releases each when it is done with it, which gives its bytes back
to the producer. A record is contiguous (one that would cross the end of the buffer starts
again at its beginning), so each side sees it as one memoryview, without a copy.

The ring does not tell the consumer that a record is ready: the caller does, after
``commit``, through a pipe, whose write and read order the record's bytes before the
consumer's reads of them. The release counters go the other way unordered: the consumer stores
them once it has copied the record out, the producer only reads them, each is one aligned
8-byte word (read and written whole), and a stale value only means less free space.

Layout of the shared buffer (``buffer_bytes(capacity)`` long): two native uint64 counters
written by the consumer only (bytes released, records released), then the record space. A
record is a uint64 length and its bytes, padded to 8 bytes; a length of ``_WRAP`` in place of
a record sends the reader back to the start of the space.
"""

from __future__ import annotations

_WORD = 8
_COUNTERS = 2  # bytes released, records released
_WRAP = 2**64 - 1


def buffer_bytes(capacity: int) -> int:
    """Bytes of shared memory for a ring of ``capacity`` bytes of records (rounded up to 8)."""
    return _COUNTERS * _WORD + padded(capacity)


def padded(size: int) -> int:
    """``size`` rounded up to 8 bytes (records, and the payloads that share one, stay aligned)."""
    return -(-size // _WORD) * _WORD


class _Ring:
    def __init__(self, buffer: memoryview):
        self._counters = buffer[: _COUNTERS * _WORD].cast("Q")
        self._space = buffer[_COUNTERS * _WORD :]
        self.capacity = len(self._space) - len(self._space) % _WORD
        self._space = self._space[: self.capacity]
        self._words = self._space.cast("Q")  # record lengths, indexed by byte offset // 8


class RingWriter(_Ring):
    """The producer's side: ``reserve``, fill the returned view, ``commit``. One thread at a
    time (the caller locks)."""

    def __init__(self, buffer: memoryview):
        super().__init__(buffer)
        self._head = 0  # bytes committed over the ring's life, padding included
        self._committed = 0  # records committed
        self._reserved_end = 0

    @property
    def used_bytes(self) -> int:
        """Bytes committed and not yet released (a lower bound of what is free is capacity - this)."""
        return self._head - self._counters[0]

    @property
    def pending(self) -> int:
        """Records committed and not yet released."""
        return self._committed - self._counters[1]

    def reserve(self, size: int) -> memoryview | None:
        """A view of ``size`` bytes for the next record, or None if the ring lacks the room now
        (or ever: a record larger than the capacity). Until ``commit`` nothing is published, and
        the next ``reserve`` reuses the same space."""
        need = _WORD + padded(size)
        offset = self._head % self.capacity
        skip = self.capacity - offset if offset + need > self.capacity else 0
        if self._head + skip + need - self._counters[0] > self.capacity:
            return None
        if skip:
            self._words[offset // _WORD] = _WRAP
            offset = 0
        self._words[offset // _WORD] = size
        self._reserved_end = self._head + skip + need
        return self._space[offset + _WORD : offset + _WORD + size]

    def commit(self) -> None:
        """Publish the reserved record (the caller then announces it to the consumer)."""
        self._head = self._reserved_end
        self._committed += 1


class RingReader(_Ring):
    """The consumer's side: ``read`` the next announced record, ``release`` it when done."""

    def __init__(self, buffer: memoryview):
        super().__init__(buffer)
        self._tail = 0  # bytes released over the ring's life
        self._released = 0
        self._record_end = 0

    def read(self) -> memoryview:
        """The oldest unreleased record; the caller knows that one has been committed."""
        offset = self._tail % self.capacity
        size = self._words[offset // _WORD]
        start = self._tail
        if size == _WRAP:
            start += self.capacity - offset
            offset = 0
            size = self._words[0]
        self._record_end = start + _WORD + padded(size)
        return self._space[offset + _WORD : offset + _WORD + size]

    def release(self) -> None:
        """Give the record last read back to the producer; do not touch its view after this."""
        self._tail = self._record_end
        self._released += 1
        self._counters[0] = self._tail
        self._counters[1] = self._released
