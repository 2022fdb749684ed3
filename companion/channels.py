"""Bounded hand-offs between the daemon's tasks, each with its overflow policy and a drop counter.

* :class:`LatestMailbox` — latest wins: a sensor edge (link telemetry, camera truth) where stale data is worse
  than none. A new value replaces an unread one and the replacement is counted as a drop.
* :class:`DropOldestQueue` — a bounded FIFO for measurements that must all be seen in order when there is
  room (the EKF's camera fixes): when full, the oldest is dropped and counted.

Both are visible in ``status``.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import AsyncIterator, Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestMailbox(Generic[T]):
    """Holds at most one unread value; ``put`` overwrites (and counts a drop), ``get`` waits for a new one."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._value: T | None = None
        self._unread = False
        self._event = asyncio.Event()
        self.puts = 0
        self.drops = 0

    def put(self, value: T) -> None:
        """Store ``value``; an unread previous value is dropped and counted."""
        if self._unread:
            self.drops += 1
        self._value = value
        self._unread = True
        self.puts += 1
        self._event.set()

    def take(self) -> T | None:
        """Return the unread value and mark it read, or None when nothing new arrived (never waits)."""
        if not self._unread:
            return None
        self._unread = False
        return self._value

    def peek(self) -> T | None:
        """Return the latest value (read or not) without consuming it, None before the first."""
        return self._value

    async def get(self) -> T:
        """Return the next unread value, waiting for one if needed."""
        while not self._unread:
            self._event.clear()
            await self._event.wait()
        self._unread = False
        value = self._value
        assert value is not None
        return value

    async def stream(self) -> AsyncIterator[T]:
        """Yield values as they arrive (latest-wins: a slow consumer sees the newest, drops are counted)."""
        while True:
            yield await self.get()


class LazyLatestMailbox(LatestMailbox[T]):
    """A :class:`LatestMailbox` that can hold a value still to be decoded: ``put_lazy(decode)`` stores the
    decoder and the value is made on first read. A stream read at 20 Hz but written at 100 Hz decodes a
    fifth of its samples (the camera process's truth: decoding each cost ~30 % of its Python time).

    Reads may come from another thread than writes: a read races a write at worst into one extra decode.
    """

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._decode: Callable[[], T] | None = None

    def put(self, value: T) -> None:
        """Store ``value`` (already decoded)."""
        self._decode = None
        super().put(value)

    def put_lazy(self, decode: Callable[[], T]) -> None:
        """Store a value that ``decode()`` returns when it is first read."""
        if self._unread:
            self.drops += 1
        self._decode = decode
        self._unread = True
        self.puts += 1
        self._event.set()

    def _materialise(self) -> None:
        decode = self._decode
        if decode is not None:
            value = decode()
            if self._decode is decode:
                self._value = value
                self._decode = None

    def take(self) -> T | None:
        """Return the unread value (decoded now if it was put lazily) and mark it read, or None."""
        self._materialise()
        return super().take()

    def peek(self) -> T | None:
        """Return the latest value (decoded now if it was put lazily), None before the first."""
        self._materialise()
        return super().peek()

    async def get(self) -> T:
        """Return the next unread value, waiting for one if needed."""
        while not self._unread:
            self._event.clear()
            await self._event.wait()
        self._materialise()
        return await super().get()


class DropOldestQueue(Generic[T]):
    """A bounded FIFO: when full, ``put`` drops the oldest item (counted in ``dropped``)."""

    def __init__(self, name: str, maxlen: int) -> None:
        self.name = name
        self._items: deque[T] = deque(maxlen=maxlen)
        self.puts = 0
        self.drops = 0
        self.max_depth = 0

    def put(self, item: T) -> None:
        """Append ``item``; if the queue is full the oldest item is dropped."""
        if len(self._items) == self._items.maxlen:
            self.drops += 1
        self._items.append(item)
        self.puts += 1
        self.max_depth = max(self.max_depth, len(self._items))

    def drain(self) -> list[T]:
        """Return every queued item, oldest first, and empty the queue."""
        items = list(self._items)
        self._items.clear()
        return items

    def __len__(self) -> int:
        return len(self._items)

    def stats(self) -> dict[str, int]:
        """Return the counters for ``status``."""
        return {
            "puts": self.puts,
            "drops": self.drops,
            "depth": len(self._items),
            "max_depth": self.max_depth,
        }
