"""Simulator ground truth: HIL_STATE_QUATERNION from PX4 SIH's display link (or the embedded vehicle's).

PX4 SITL with SIH sends it from 127.0.0.1:19450 to 19410 at 25 Hz (px4-rc.mavlink). This receiver listens
there, decodes each message into a :class:`~companion.link.telemetry.GroundTruth` (ENU/FLU, position from
the quantised lat/lon/alt relative to the configured origin) and, when ``rate_hz`` differs from 25 Hz,
asks for that rate with SET_MESSAGE_INTERVAL from this socket (SITL then sends up to ~100 Hz).
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Callable

from companion.channels import LazyLatestMailbox
from companion.config import TruthConfig
from companion.link import px4
from companion.link.codec import MavlinkCodec, dialect
from companion.link.telemetry import GeodeticOrigin, GroundTruth, ground_truth_from_hil
from companion.link.transport import parse_connection
from companion.link.udp import UdpTransport

#: Only the newest truth sample of a batch is decoded (the camera renders from the newest anyway).
_LATEST_ONLY = frozenset({dialect.MAVLINK_MSG_ID_HIL_STATE_QUATERNION})
#: The rate SIH's display link streams HIL_STATE_QUATERNION at without a request, Hz.
SIH_DEFAULT_TRUTH_RATE_HZ = 25.0


class TruthReceiver:
    """Receives HIL_STATE_QUATERNION into a latest-wins mailbox (``truth``); run it as a task."""

    def __init__(
        self,
        config: TruthConfig,
        clock: Callable[[], float] = time.monotonic,
        on_truth: Callable[[GroundTruth], None] | None = None,
    ) -> None:
        self.config = config
        self.clock = clock
        #: Also called with each sample decoded (the newest of every batch received): for a consumer that
        #: needs them as they come, not the latest when it looks.
        self.on_truth = on_truth
        self.origin = GeodeticOrigin(
            config.origin.latitude_deg, config.origin.longitude_deg, config.origin.altitude_m
        )
        self.transport = UdpTransport(parse_connection(config.listen))
        # SIH's display link also sends HIL_ACTUATOR_CONTROLS (and more): only these two are decoded.
        self.codec = MavlinkCodec(
            255,
            0,
            wanted=frozenset(
                {dialect.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, dialect.MAVLINK_MSG_ID_COMMAND_ACK}
            ),
        )
        #: Decoded when read (see LazyLatestMailbox), unless ``on_truth`` wants every sample.
        self.truth: LazyLatestMailbox[GroundTruth] = LazyLatestMailbox("truth")
        self._decoded = 0
        self._rate_result: px4.CommandResult | None = None
        #: Thread CPU time spent receiving, s.
        self.receive_cpu_s = 0.0
        #: Called with every raw datagram received (the camera process relays them to the daemon).
        self.on_datagram: Callable[[bytes], None] | None = None

    def _on_bytes(self, data: bytes) -> None:
        self._on_batch([data])

    def _on_batch(self, datagrams: list[bytes]) -> None:
        cpu0 = time.thread_time()
        self._receive(datagrams)
        self.receive_cpu_s += time.thread_time() - cpu0

    def _receive(self, datagrams: list[bytes]) -> None:
        now = self.clock()
        if self.on_datagram is not None:
            for data in datagrams:
                self.on_datagram(data)
        for msg in self.codec.feed_latest(datagrams, _LATEST_ONLY):
            name = msg.get_type()
            if name == "HIL_STATE_QUATERNION":
                self._decoded += 1
                if self.on_truth is None:
                    self.truth.put_lazy(functools.partial(ground_truth_from_hil, msg, now, self.origin))
                else:
                    truth = ground_truth_from_hil(msg, now, self.origin)
                    self.truth.put(truth)
                    self.on_truth(truth)
            elif name == "COMMAND_ACK" and int(msg.command) == dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
                self._rate_result = px4.CommandResult(int(msg.result))

    @property
    def received(self) -> int:
        """Return how many truth samples arrived (decoded, or skipped for a newer one in the same batch)."""
        return self._decoded + self.codec.counters.superseded

    @property
    def rate_request_result(self) -> px4.CommandResult | None:
        """Return PX4's answer to the rate request (None until it answered)."""
        return self._rate_result

    async def run(self) -> None:
        """Listen until cancelled; request ``rate_hz`` (re-sent each second until acknowledged)."""
        await self.transport.open(self._on_bytes, self._on_batch)
        want_rate = self.config.rate_hz > 0 and self.config.rate_hz != SIH_DEFAULT_TRUTH_RATE_HZ
        try:
            while True:
                if want_rate and self._rate_result is None and self.transport.connected:
                    cmd = px4.set_message_interval_command(
                        dialect.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, self.config.rate_hz
                    )
                    self.transport.send(self.codec.pack(cmd.message(1, 1)))
                await asyncio.sleep(1.0)
        finally:
            self.transport.close()
