"""The bounded hand-off between a node's executor (subscription callbacks, which must never block) and its worker
thread: when full, the OLDEST waiting item is dropped (counted), so a worker that falls behind works on the newest
input. ``pending`` counts what is waiting plus the item the worker holds (for ``genie4d/node_state``)."""
from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class DropOldestInbox(Generic[T]):
    """Thread-safe bounded inbox. ``put`` never blocks; ``get`` waits up to ``timeout_s`` and marks the item in
    flight until ``done``; ``close`` wakes every waiter (``get`` then returns None)."""

    def __init__(self, maxlen: int) -> None:
        self._items: deque[T] = deque()
        self._maxlen = maxlen
        self._cv = threading.Condition()
        self._in_flight = 0
        self._closed = False
        self.dropped = 0
        self.received = 0

    def put(self, item: T) -> T | None:
        """Queue ``item``; returns the oldest item it displaced (None when there was room)."""
        with self._cv:
            old = self._items.popleft() if len(self._items) >= self._maxlen else None
            self.dropped += old is not None
            self._items.append(item)
            self.received += 1
            self._cv.notify()
            return old

    def get(self, timeout_s: float) -> T | None:
        """The oldest waiting item (now in flight), or None after ``timeout_s`` or once closed."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._items or self._closed, timeout=timeout_s) or self._closed:
                return None
            self._in_flight = 1
            return self._items.popleft()

    def done(self) -> None:
        """The worker finished the item it took."""
        with self._cv:
            self._in_flight = 0

    @property
    def pending(self) -> int:
        with self._cv:
            return len(self._items) + self._in_flight

    def __len__(self) -> int:
        with self._cv:
            return len(self._items)

    @property
    def closed(self) -> bool:
        with self._cv:
            return self._closed

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
