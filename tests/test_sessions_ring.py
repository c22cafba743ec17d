"""sessions.ring on a plain bytearray: records come out whole and in order across many laps,
the producer never overwrites what the consumer has not released, and reservations that are
not committed publish nothing."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from sessions.ring import RingReader, RingWriter, buffer_bytes

CAPACITY = 4096
MAX_SIZE = 900
MAX_NEED = 8 + -(-MAX_SIZE // 8) * 8  # ring bytes of the largest record: its length and padded bytes


def _ring(capacity: int = CAPACITY) -> tuple[RingWriter, RingReader]:
    shared = memoryview(bytearray(buffer_bytes(capacity)))
    return RingWriter(shared), RingReader(shared)


def _fill(view: memoryview, seed: int) -> bytes:
    data = np.random.default_rng(seed).integers(0, 256, len(view), dtype=np.uint8).tobytes()
    view[:] = data
    return data


def test_records_come_out_whole_and_in_order_over_many_laps():
    writer, reader = _ring()
    rng = np.random.default_rng(0)
    queued: deque[bytes] = deque()  # what was committed and not yet released, oldest first
    refused = 0
    for step in range(20_000):
        if queued and (rng.random() < 0.45 or step % 997 == 0):
            record = reader.read()
            assert bytes(record) == queued.popleft()  # intact: nothing overwrote it
            reader.release()
            continue
        size = int(rng.integers(0, MAX_SIZE))
        view = writer.reserve(size)
        if view is None:
            refused += 1
            # Refused only when it does not fit: what is queued (each record with its 8-byte
            # length, padded to 8) and this one, less than the unused ends of two laps (each
            # shorter than a record: the one being read and the one this record would skip).
            used = sum(8 + -(-len(q) // 8) * 8 for q in queued)
            assert used + 8 + -(-size // 8) * 8 > CAPACITY - 2 * MAX_NEED
            continue
        assert len(view) == size
        queued.append(_fill(view, step))
        writer.commit()
        assert writer.pending == len(queued)
    assert refused > 100  # the ring was full many times, so laps wrapped with data in them
    while queued:
        assert bytes(reader.read()) == queued.popleft()
        reader.release()
    assert writer.pending == 0 and writer.used_bytes == 0


def test_a_record_that_would_cross_the_end_starts_again_at_the_beginning():
    writer, reader = _ring(1024)
    first = writer.reserve(600)  # 8 + 600 bytes: the next 600 do not fit before the end
    first_data = _fill(first, 1)
    writer.commit()
    assert writer.reserve(600) is None  # the only room is behind the first record, still held
    assert bytes(reader.read()) == first_data
    reader.release()
    second = writer.reserve(600)
    second_data = _fill(second, 2)
    writer.commit()
    assert bytes(reader.read()) == second_data
    reader.release()
    assert writer.used_bytes == 0


def test_a_record_larger_than_the_ring_never_fits():
    writer, _ = _ring(1024)
    assert writer.reserve(1024) is None  # its 8-byte length does not fit beside it
    assert writer.reserve(1016) is not None


def test_a_reservation_not_committed_publishes_nothing_and_is_reused():
    writer, reader = _ring()
    kept = _fill(writer.reserve(100), 1)
    writer.commit()
    _fill(writer.reserve(3000), 2)  # e.g. the wake-up could not be sent: dropped, not committed
    assert writer.pending == 1
    last = _fill(writer.reserve(50), 3)
    writer.commit()
    assert bytes(reader.read()) == kept
    reader.release()
    assert bytes(reader.read()) == last
    reader.release()
    assert writer.pending == 0


@pytest.mark.parametrize("size", [0, 1, 7, 8, 9])
def test_record_sizes_are_kept_exactly(size):
    writer, reader = _ring(64)
    for lap in range(20):  # many laps of a small ring
        data = _fill(writer.reserve(size), lap)
        writer.commit()
        record = reader.read()
        assert len(record) == size and bytes(record) == data
        reader.release()
