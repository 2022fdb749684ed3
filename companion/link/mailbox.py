"""Latest-wins mailboxes: the sensor edge between the link's receive path and its consumers.

Stale data is worse than none: a new value replaces an unread one, and the replacement is counted as a
drop (visible in ``status``). Readers either wait for the next value or peek at the latest.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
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
