"""A bounded queue whose `put` never blocks the producer: when full, the oldest item goes.

The acquisition thread must keep reading the camera whatever the workers do, so the queue
sheds load at its head (the oldest frame, the one most likely to be stale by the time it
would be processed) and counts every item it sheds. Replay uses `block_when_full=True`
instead, where losing a frame would make the output depend on timing.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


class QueueClosed(Exception):
    """`get` on a closed queue that has been drained."""


@dataclass(frozen=True, slots=True)
class QueueStats:
    depth: int  # items waiting now
    capacity: int
    put: int  # items offered
    dropped: int  # items shed because the queue was full
    high_water: int  # largest depth seen


class FrameQueue(Generic[T]):
    """Bounded FIFO. Thread-safe for any number of producers and consumers."""

    def __init__(self, capacity: int, *, block_when_full: bool = False) -> None:
        if capacity < 1:
            raise ValueError(f"queue capacity must be >= 1, got {capacity}")
        self._capacity = capacity
        self._block = block_when_full
        self._items: collections.deque[T] = collections.deque()
        self._lock = threading.Lock()
        self._not_empty = threading.Condition(self._lock)
        self._not_full = threading.Condition(self._lock)
        self._closed = False
        self._put = 0
        self._dropped = 0
        self._high_water = 0

    @property
    def capacity(self) -> int:
        return self._capacity

    def put(self, item: T) -> T | None:
        """Append `item`; returns the item dropped to make room, if any.

        Never blocks unless the queue was made with `block_when_full` (replay), in which
        case it waits for room (or for `close`, after which the item is discarded).
        """
        with self._lock:
            if self._closed:
                return item
            dropped: T | None = None
            if len(self._items) >= self._capacity:
                if self._block:
                    while len(self._items) >= self._capacity and not self._closed:
                        self._not_full.wait()
                    if self._closed:
                        return item
                else:
                    dropped = self._items.popleft()
                    self._dropped += 1
            self._items.append(item)
            self._put += 1
            self._high_water = max(self._high_water, len(self._items))
            self._not_empty.notify()
            return dropped

    def get(self, timeout_s: float | None = None) -> T | None:
        """The oldest item, or None after `timeout_s` seconds without one.

        Raises `QueueClosed` once the queue is closed and empty.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._lock:
            while not self._items:
                if self._closed:
                    raise QueueClosed
                if deadline is None:
                    self._not_empty.wait()
                else:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._not_empty.wait(remaining)
            item = self._items.popleft()
            self._not_full.notify()
            return item

    def close(self) -> None:
        """No more puts; consumers drain what is left, then get `QueueClosed`."""
        with self._lock:
            self._closed = True
            self._not_empty.notify_all()
            self._not_full.notify_all()

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def stats(self) -> QueueStats:
        with self._lock:
            return QueueStats(
                depth=len(self._items),
                capacity=self._capacity,
                put=self._put,
                dropped=self._dropped,
                high_water=self._high_water,
            )
