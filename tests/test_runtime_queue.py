"""FrameQueue: bounded, put never blocks, drops the oldest and counts it."""

from __future__ import annotations

import threading

import pytest

from rigd.runtime.frame_queue import FrameQueue, QueueClosed


def test_overflow_drops_oldest_and_counts() -> None:
    q: FrameQueue[int] = FrameQueue(3)
    dropped = [q.put(i) for i in range(10)]
    # the first three fit; each later put pushes out the oldest waiting item
    assert dropped == [None, None, None, 0, 1, 2, 3, 4, 5, 6]
    st = q.stats()
    assert (st.depth, st.put, st.dropped, st.high_water, st.capacity) == (3, 10, 7, 3, 3)
    assert [q.get(0) for _ in range(3)] == [7, 8, 9]
    assert q.get(timeout_s=0.01) is None


def test_put_never_blocks_with_no_consumer() -> None:
    q: FrameQueue[int] = FrameQueue(2)
    done = threading.Event()

    def producer() -> None:
        for i in range(10_000):
            q.put(i)
        done.set()

    t = threading.Thread(target=producer)
    t.start()
    t.join(timeout=30)
    # a blocking put would leave the producer stuck on the third item forever
    assert done.is_set()
    assert q.stats().dropped == 10_000 - 2
    assert [q.get(0), q.get(0)] == [9998, 9999]


def test_high_water_mark_tracks_the_deepest_point() -> None:
    q: FrameQueue[str] = FrameQueue(8)
    for c in "abcde":
        q.put(c)
    for _ in range(4):
        q.get(0)
    q.put("f")
    st = q.stats()
    assert st.high_water == 5
    assert st.depth == 2
    assert st.dropped == 0


def test_close_drains_then_raises() -> None:
    q: FrameQueue[int] = FrameQueue(4)
    q.put(1)
    q.put(2)
    q.close()
    assert q.put(3) == 3  # refused after close
    assert q.get(0) == 1
    assert q.get(0) == 2
    with pytest.raises(QueueClosed):
        q.get(0.01)


def test_lossless_mode_blocks_instead_of_dropping() -> None:
    q: FrameQueue[int] = FrameQueue(2, block_when_full=True)
    got: list[int] = []

    def producer() -> None:
        for i in range(200):
            q.put(i)
        q.close()

    t = threading.Thread(target=producer)
    t.start()
    while True:
        try:
            item = q.get(timeout_s=5)
        except QueueClosed:
            break
        assert item is not None
        got.append(item)
    t.join(timeout=5)
    assert got == list(range(200))
    assert q.stats().dropped == 0


def test_capacity_must_be_positive() -> None:
    with pytest.raises(ValueError):
        FrameQueue(0)
