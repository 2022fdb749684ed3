"""Bounded hand-offs between the daemon's tasks, each with its overflow policy and a drop counter.

* :class:`Mailbox` — latest wins: a sensor edge where stale data is worse than none. A value overwritten
  before anyone took it counts as a drop.
* :class:`DropOldestQueue` — bounded FIFO for measurements that must all be seen in order when there is
  room (the EKF's fixes): when full, the oldest is dropped and counted.
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class Mailbox(Generic[T]):
    """Holds at most one value; ``put`` replaces an untaken value (counted in ``dropped``)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._value: T | None = None
        self._event = asyncio.Event()
        self.put_count = 0
        self.dropped = 0

    def put(self, value: T) -> None:
        """Deliver ``value``, replacing any value not taken yet."""
        if self._value is not None:
            self.dropped += 1
        self._value = value
        self.put_count += 1
        self._event.set()

    def take(self) -> T | None:
        """Return the latest value and empty the box, or None if empty."""
        value, self._value = self._value, None
        self._event.clear()
        return value

    def peek(self) -> T | None:
        """Return the latest value without taking it."""
        return self._value

    async def get(self) -> T:
        """Wait for a value and take it."""
        while self._value is None:
            await self._event.wait()
        value = self.take()
        assert value is not None
        return value

    def stats(self) -> dict[str, int]:
        """Return the counters for ``status``."""
        return {"put": self.put_count, "dropped": self.dropped, "depth": 0 if self._value is None else 1}


class DropOldestQueue(Generic[T]):
    """A bounded FIFO: when full, ``put`` drops the oldest item (counted in ``dropped``)."""

    def __init__(self, name: str, maxlen: int) -> None:
        self.name = name
        self._items: deque[T] = deque(maxlen=maxlen)
        self._event = asyncio.Event()
        self.put_count = 0
        self.dropped = 0
        self.max_depth = 0

    def put(self, item: T) -> None:
        """Append ``item``; if the queue is full the oldest item is dropped."""
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(item)
        self.put_count += 1
        self.max_depth = max(self.max_depth, len(self._items))
        self._event.set()

    def drain(self) -> list[T]:
        """Return every queued item, oldest first, and empty the queue."""
        items = list(self._items)
        self._items.clear()
        self._event.clear()
        return items

    def __len__(self) -> int:
        return len(self._items)

    async def wait(self) -> None:
        """Return once at least one item is queued."""
        while not self._items:
            await self._event.wait()
            self._event.clear()

    def stats(self) -> dict[str, int]:
        """Return the counters for ``status``."""
        return {
            "put": self.put_count,
            "dropped": self.dropped,
            "depth": len(self._items),
            "max_depth": self.max_depth,
        }
