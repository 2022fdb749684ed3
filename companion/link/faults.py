"""Fault injection on the link: a :class:`Transport` wrapper that loses, delays, duplicates, reorders and
corrupts packets, seeded, per direction (``link.faults``; testing only).

Why a transport wrapper rather than a UDP proxy process between the daemon and the vehicle: it sits exactly
where a real network's faults reach the daemon (below the codec, above the socket), it needs no extra
process or port wiring, it works the same for ``companion sim``, the end-to-end tests and a bench against
PX4 SITL, and it is one object to reason about. Everything above it — codec, PX4 rules, EKF, executive — is
the production code. It is off unless ``link.faults.enabled``; then the link builds it around its transport.

The model of one direction, per packet, in this order (netem's vocabulary):

* loss bursts: bursts start as a Poisson process (``burst_per_s``), or exactly every 1 / ``burst_per_s``
  (``burst_regular``), each loses every packet for ``burst_ms`` (a radio fade, a Wi-Fi roam);
* independent loss with probability ``loss``;
* corruption: with probability ``corrupt``, ``corrupt_bytes`` random bytes get a random non-zero XOR
  (the codec's CRC must catch it);
* delay: ``delay_ms`` plus a uniform random ``0..jitter_ms`` — packets overtake each other when the jitter
  exceeds their spacing;
* duplication with probability ``duplicate`` (the copy gets its own delay);
* reordering: with probability ``reorder`` the packet is held back and delivered right after the next one
  (or after 50 ms if none follows).

Delays are timers on the running event loop; nothing blocks.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from companion.config import LinkFaultsConfig
from companion.link.transport import BatchCallback, ReceiveCallback, Transport, TransportCounters

#: A held-back packet is released after this long when no other packet follows, s.
_HOLD_RELEASE_S = 0.05

Deliver = Callable[[bytes], object]


@dataclass
class FaultCounters:
    """What the fault model did to one direction's packets."""

    packets: int = 0
    lost: int = 0
    burst_lost: int = 0
    bursts: int = 0
    corrupted: int = 0
    delayed: int = 0
    duplicated: int = 0
    reordered: int = 0


@dataclass(frozen=True)
class Fate:
    """What happens to one packet: the copies delivered (delay s, bytes), and whether it is held back."""

    copies: tuple[tuple[float, bytes], ...]
    hold: bool = False


class FaultModel:
    """Decides, seeded, the fate of each packet of one direction (time comes from the caller)."""

    def __init__(self, config: LinkFaultsConfig, seed: int) -> None:
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.counters = FaultCounters()
        self._burst_until_s = -math.inf
        self._next_burst_s: float | None = None

    def in_burst(self, now_s: float) -> bool:
        """Return whether a loss burst covers ``now_s`` (advancing the burst process to it)."""
        c = self.config
        if c.burst_per_s <= 0.0 or c.burst_ms <= 0.0:
            return False
        if self._next_burst_s is None:
            self._next_burst_s = now_s + self._gap_s()
        while now_s >= self._next_burst_s:
            start = self._next_burst_s
            self._burst_until_s = start + c.burst_ms / 1000.0
            self.counters.bursts += 1
            if c.burst_regular:
                self._next_burst_s = max(start + 1.0 / c.burst_per_s, self._burst_until_s)
            else:  # the next burst starts after this one has ended
                self._next_burst_s = self._burst_until_s + self._gap_s()
        return now_s < self._burst_until_s

    def _gap_s(self) -> float:
        """Return the time to the next burst's start: one period when regular, else exponential."""
        c = self.config
        return 1.0 / c.burst_per_s if c.burst_regular else float(self.rng.exponential(1.0 / c.burst_per_s))

    def _corrupted(self, data: bytes) -> bytes:
        buf = bytearray(data)
        n = min(self.config.corrupt_bytes, len(buf))
        for i in self.rng.choice(len(buf), size=n, replace=False):
            buf[int(i)] ^= int(self.rng.integers(1, 256))  # never 0: the byte really changes
        return bytes(buf)

    def _delay_s(self) -> float:
        c = self.config
        jitter = float(self.rng.uniform(0.0, c.jitter_ms)) if c.jitter_ms > 0.0 else 0.0
        return (c.delay_ms + jitter) / 1000.0

    def fate(self, now_s: float, data: bytes) -> Fate:
        """Return what happens to ``data`` sent at ``now_s``."""
        c, n = self.config, self.counters
        n.packets += 1
        if self.in_burst(now_s):
            n.burst_lost += 1
            return Fate(())
        if c.loss > 0.0 and self.rng.random() < c.loss:
            n.lost += 1
            return Fate(())
        if c.corrupt > 0.0 and data and self.rng.random() < c.corrupt:
            data = self._corrupted(data)
            n.corrupted += 1
        delay = self._delay_s()
        if delay > 0.0:
            n.delayed += 1
        copies = [(delay, data)]
        if c.duplicate > 0.0 and self.rng.random() < c.duplicate:
            copies.append((self._delay_s(), data))
            n.duplicated += 1
        hold = c.reorder > 0.0 and self.rng.random() < c.reorder
        return Fate(tuple(copies), hold)


class _Direction:
    """One direction of the wrapper: its model, its held-back packet and how packets are delivered."""

    def __init__(self, model: FaultModel) -> None:
        self.model = model
        self.held: tuple[tuple[float, bytes], ...] | None = None
        self.held_handle: asyncio.TimerHandle | None = None


class FaultyTransport:
    """A :class:`~companion.link.transport.Transport` that applies ``link.faults`` to what passes through."""

    def __init__(
        self, inner: Transport, config: LinkFaultsConfig, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.inner = inner
        self.datagram = inner.datagram
        #: The wrapped transport's counters (what really crossed the socket), shared.
        self.counters: TransportCounters = inner.counters
        self.config = config
        self.clock = clock
        self.rx = _Direction(FaultModel(config, config.seed)) if config.direction != "tx" else None
        self.tx = _Direction(FaultModel(config, config.seed + 1)) if config.direction != "rx" else None
        self._on_receive: ReceiveCallback | None = None
        self._closed = False

    @property
    def connected(self) -> bool:
        """Return whether the wrapped transport has a peer."""
        return self.inner.connected

    async def open(self, on_receive: ReceiveCallback, on_batch: BatchCallback | None = None) -> None:
        """Open the wrapped transport; received packets pass through the rx faults first, one by one (each
        has its own fate and delay; ``on_batch`` is not used)."""
        self._on_receive = on_receive
        await self.inner.open(self._received)

    def _deliver_rx(self, data: bytes) -> None:
        if not self._closed and self._on_receive is not None:
            self._on_receive(data)

    def _deliver_tx(self, data: bytes) -> None:
        if not self._closed:
            self.inner.send(data)

    def _received(self, data: bytes) -> None:
        if self.rx is None:
            self._deliver_rx(data)
        else:
            self._apply(self.rx, data, self._deliver_rx)

    def send(self, data: bytes) -> bool:
        """Send through the tx faults; True once handed on (a packet lost "on the wire" looks sent)."""
        if self.tx is None or not self.inner.connected:
            return self.inner.send(data)  # no peer yet: the transport itself counts the drop
        self._apply(self.tx, data, self._deliver_tx)
        return True

    def _apply(self, d: _Direction, data: bytes, deliver: Deliver) -> None:
        fate = d.model.fate(self.clock(), data)
        if not fate.copies:
            return
        loop = asyncio.get_running_loop()
        if fate.hold and d.held is None:
            d.model.counters.reordered += 1
            d.held = fate.copies
            d.held_handle = loop.call_later(_HOLD_RELEASE_S, self._release, d, deliver)
            return
        self._send_copies(loop, fate.copies, deliver)
        if d.held is not None:
            self._release(d, deliver)  # the held-back packet goes right after this one

    def _release(self, d: _Direction, deliver: Deliver) -> None:
        held, d.held = d.held, None
        if d.held_handle is not None:
            d.held_handle.cancel()
            d.held_handle = None
        if held is not None:
            self._send_copies(asyncio.get_running_loop(), held, deliver)

    @staticmethod
    def _send_copies(
        loop: asyncio.AbstractEventLoop, copies: tuple[tuple[float, bytes], ...], deliver: Deliver
    ) -> None:
        for delay, payload in copies:
            if delay <= 0.0:
                deliver(payload)
            else:
                loop.call_later(delay, deliver, payload)

    def close(self) -> None:
        """Close the wrapped transport; packets still delayed are dropped."""
        self._closed = True
        for d in (self.rx, self.tx):
            if d is not None and d.held_handle is not None:
                d.held_handle.cancel()
        self.inner.close()

    def stats(self) -> dict[str, float]:
        """Return the fault counters as ``fault_{rx,tx}_{name}`` (for the link's counters in ``status``)."""
        out: dict[str, float] = {}
        for name, d in (("rx", self.rx), ("tx", self.tx)):
            if d is not None:
                out.update({f"fault_{name}_{k}": float(v) for k, v in asdict(d.model.counters).items()})
        return out
