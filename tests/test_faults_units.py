"""The fault injectors themselves, and the parts that must survive them, without processes or real time:
the link fault model and transport wrapper, the codec under corruption, camera faults and the pipeline's
answers to them, the flight log and the state store on a disk that hangs."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import CameraFaultsConfig, CameraFaultWindow, LinkFaultsConfig, load_config
from companion.daemon import store as store_module
from companion.daemon.store import StateStore
from companion.errors import VisionError
from companion.flightlog import COLUMNS, FlightLogWriter, read_events, read_table
from companion.link import px4
from companion.link.codec import MavlinkCodec, dialect
from companion.link.faults import FaultModel, FaultyTransport
from companion.link.mavlink_link import MavlinkLink
from companion.link.transport import ReceiveCallback, TransportCounters
from companion.link.udp import UdpTransport
from companion.sim.camera import SyntheticCamera, SyntheticSource, TruePose
from companion.vision.camera import Frame
from companion.vision.faults import FaultyFrameSource
from companion.vision.pipeline import VisionPipeline

# --- the link fault model ----------------------------------------------------------------------------


def _fates(config: LinkFaultsConfig, n: int, spacing_s: float = 0.001) -> list[Any]:
    model = FaultModel(config, seed=1)
    return [model.fate(k * spacing_s, bytes([k % 256]) * 40) for k in range(n)]


def test_that_independent_loss_happens_at_the_configured_rate() -> None:
    n = 20_000
    lost = sum(1 for f in _fates(LinkFaultsConfig(enabled=True, loss=0.1), n) if not f.copies)
    assert abs(lost / n - 0.1) < 5 * math.sqrt(0.09 / n)


def test_that_a_burst_loses_every_packet_for_its_duration() -> None:
    config = LinkFaultsConfig(enabled=True, burst_per_s=2.0, burst_ms=100.0)
    model = FaultModel(config, seed=1)
    lost = [not model.fate(k * 0.001, b"x" * 20).copies for k in range(30_000)]  # 30 s at 1 kHz
    runs: list[int] = []
    run = 0
    for is_lost in [*lost, False]:
        if is_lost:
            run += 1
        elif run:
            runs.append(run)
            run = 0
    assert len(runs) == model.counters.bursts and 30 <= len(runs) <= 90  # ~ 30 s x 2/s, minus burst time
    assert all(99 <= r <= 101 for r in runs), sorted(set(runs))  # 100 ms at 1 ms spacing


def test_that_regular_bursts_start_exactly_one_period_apart() -> None:
    config = LinkFaultsConfig(enabled=True, burst_per_s=2.0, burst_ms=100.0, burst_regular=True)
    model = FaultModel(config, seed=1)
    lost = [not model.fate(k * 0.001, b"x" * 20).copies for k in range(10_000)]  # 10 s at 1 kHz
    starts = [k for k in range(1, len(lost)) if lost[k] and not lost[k - 1]]
    assert starts == list(range(500, 10_000, 500)) and model.counters.bursts == len(starts)
    assert sum(lost) == 100 * len(starts)  # each 100 ms, at 1 ms spacing


def test_that_delays_stay_within_delay_plus_jitter_and_duplicates_and_reorders_happen_at_their_rates() -> (
    None
):
    config = LinkFaultsConfig(enabled=True, delay_ms=10.0, jitter_ms=20.0, duplicate=0.05, reorder=0.05)
    fates = _fates(config, 10_000)
    delays = [d for f in fates for d, _ in f.copies]
    assert min(delays) >= 0.010 and max(delays) <= 0.030 and abs(np.mean(delays) - 0.020) < 0.001
    dup = sum(1 for f in fates if len(f.copies) == 2) / len(fates)
    held = sum(1 for f in fates if f.hold) / len(fates)
    assert abs(dup - 0.05) < 0.01 and abs(held - 0.05) < 0.01


def test_that_corruption_changes_exactly_the_configured_number_of_bytes() -> None:
    config = LinkFaultsConfig(enabled=True, corrupt=1.0, corrupt_bytes=3)
    model = FaultModel(config, seed=2)
    for k in range(200):
        data = bytes(np.random.default_rng(k).integers(0, 256, 60, dtype=np.uint8))
        out = model.fate(0.0, data).copies[0][1]
        assert sum(a != b for a, b in zip(data, out, strict=True)) == 3


class FakeTransport:
    """An in-memory transport: records what is sent, lets the test inject what is received."""

    datagram = True

    def __init__(self) -> None:
        self.counters = TransportCounters()
        self.sent: list[bytes] = []
        self.on_receive: ReceiveCallback | None = None
        self.closed = False

    async def open(self, on_receive: ReceiveCallback) -> None:
        self.on_receive = on_receive

    def send(self, data: bytes) -> bool:
        self.sent.append(data)
        return True

    @property
    def connected(self) -> bool:
        return True

    def close(self) -> None:
        self.closed = True


def test_that_the_wrapper_with_every_fault_at_zero_passes_packets_through_unchanged_and_in_order() -> None:
    async def main() -> tuple[list[bytes], list[bytes]]:
        inner = FakeTransport()
        faulty = FaultyTransport(inner, LinkFaultsConfig(enabled=True))
        got: list[bytes] = []
        await faulty.open(got.append)
        packets = [bytes([k]) * 10 for k in range(100)]
        for p in packets:
            faulty.send(p)
            assert inner.on_receive is not None
            inner.on_receive(p)
        return inner.sent, got

    sent, got = asyncio.run(main())
    assert sent == got == [bytes([k]) * 10 for k in range(100)]


def test_that_reordering_swaps_a_held_packet_with_the_next_and_delays_never_deliver_early() -> None:
    async def main() -> tuple[list[bytes], list[bytes], list[bytes]]:
        inner = FakeTransport()
        faulty = FaultyTransport(inner, LinkFaultsConfig(enabled=True, reorder=1.0, direction="tx"))
        await faulty.open(lambda _d: None)
        for k in range(6):
            faulty.send(bytes([k]))
        swapped = list(inner.sent)
        delayed_inner = FakeTransport()
        delayed = FaultyTransport(delayed_inner, LinkFaultsConfig(enabled=True, delay_ms=30.0))
        await delayed.open(lambda _d: None)
        delayed.send(b"late")
        before = list(delayed_inner.sent)  # a timer on the loop: never delivered synchronously
        await asyncio.sleep(0.1)
        return swapped, before, delayed_inner.sent

    swapped, before, after = asyncio.run(main())
    assert swapped == [bytes([k]) for k in (1, 0, 3, 2, 5, 4)]
    assert before == [] and after == [b"late"]


def test_that_with_faults_off_the_link_builds_no_wrapper_at_all() -> None:
    off = MavlinkLink(load_config().link)
    on = MavlinkLink(load_config(overrides=["link.faults.enabled=true", "link.faults.loss=0.1"]).link)
    assert isinstance(off._transport, UdpTransport) and isinstance(on._transport, FaultyTransport)
    assert not any(k.startswith("fault_") for k in off.counters())
    assert on.counters()["fault_rx_packets"] == 0.0


def test_that_the_codec_refuses_corrupted_frames_and_delivers_every_intact_one() -> None:
    sender = MavlinkCodec(1, 1)
    receiver = MavlinkCodec(1, 191)
    model = FaultModel(LinkFaultsConfig(enabled=True, corrupt=0.5, corrupt_bytes=2), seed=3)
    intact = corrupted = 0
    accepted_corrupt = 0
    for k in range(3000):
        msg = dialect.MAVLink_attitude_message(k, 0.01 * (k % 7), -0.02, 0.3, 0.0, 0.1, -0.1)
        data = sender.pack(msg)
        out = model.fate(0.0, data).copies[0][1]
        got = receiver.feed(out, datagram=True)
        if out == data:
            intact += 1
            assert len(got) == 1 and got[0].time_boot_ms == k
        else:
            corrupted += 1
            accepted_corrupt += sum(1 for m in got if m.get_type() != "ATTITUDE" or m.time_boot_ms != k)
    # CRC-16 with CRC_EXTRA lets ~1/65536 corrupted frames through; none in 1500 is what to expect.
    assert corrupted > 1000 and intact > 1000 and accepted_corrupt <= 1
    c = receiver.counters
    assert c.frames_ok >= intact and c.bad_crc + c.garbage_bytes + c.truncated + c.unknown_id > 0


def test_that_non_finite_or_future_stamped_telemetry_never_reaches_the_mailboxes() -> None:
    link = MavlinkLink(load_config().link)
    codec = MavlinkCodec(1, 1)
    link._target_system = 1

    def feed(msg: Any) -> None:
        link._on_bytes(codec.pack(msg))

    feed(dialect.MAVLink_attitude_message(1000, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert link.attitude.take() is not None
    feed(dialect.MAVLink_attitude_message(1020, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
    feed(dialect.MAVLink_attitude_message(1040, 0.0, 0.0, 0.0, math.inf, 0.0, 0.0))
    feed(dialect.MAVLink_highres_imu_message(1_060_000, math.nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    # A stamp far in the future (a corrupted frame that passed the CRC) is an outlier, not the new clock.
    feed(dialect.MAVLink_attitude_message(4_000_000_000, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert link.attitude.take() is None and link.imu.take() is None
    feed(dialect.MAVLink_attitude_message(1080, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert link.attitude.take() is not None, "the clock mapping survived the outlier"
    counters = link.counters()
    assert counters["telemetry_rejected"] == 4 and counters["clock_outliers"] == 1


# --- camera faults -----------------------------------------------------------------------------------


class _Rig:
    """A synthetic camera on a manual clock (20 Hz), a pipeline, and a vehicle hovering in view."""

    def __init__(self, windows: tuple[CameraFaultWindow, ...], *, epoch: float | None = 0.0) -> None:
        self.config = load_config(overrides=["camera.synthetic.noise_sigma=2.0"])
        self.t = [0.0]
        self.events: list[str] = []
        camera = SyntheticCamera.from_config(self.config)
        pose = TruePose(0.0, np.array([0.5, 0.3, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
        self.position = pose.position_m
        self.source = SyntheticSource(camera, lambda: pose, self.clock, 20.0, sleep=self.sleep)
        self.faults = FaultyFrameSource(
            self.source,
            CameraFaultsConfig(relative_to="route", windows=windows),
            self.clock,
            epoch=lambda: epoch,
            on_event=self.events.append,
        )
        self.pipeline = VisionPipeline.from_config(self.config)

    def clock(self) -> float:
        return self.t[0]

    def sleep(self, dt: float) -> None:
        self.t[0] += dt

    def frames(self, n: int) -> list[tuple[float, Frame | None, Any]]:
        out = []
        for _ in range(n):
            frame = self.faults.read()
            out.append((self.t[0], frame, self.pipeline.process(frame) if frame is not None else None))
        return out


def _window(kind: str, start: float = 1.0, duration: float = 1.0, **kw: Any) -> CameraFaultWindow:
    return CameraFaultWindow(kind=kind, start_s=start, duration_s=duration, **kw)  # type: ignore[arg-type]


def test_that_a_dropout_delivers_no_frame_inside_its_window_and_every_frame_outside() -> None:
    rig = _Rig((_window("dropout"),))
    seen = rig.frames(40)  # 0 .. 3 s; the window swallows 20 frames, read() waits through them
    times = [t for t, _, _ in seen]
    assert not any(1.0 <= t < 2.0 for t in times)
    assert all(fix is not None for _, _, fix in seen)
    assert rig.faults.counters.dropped == 20


def test_that_a_frozen_camera_is_recognised_and_refused_until_it_moves_again() -> None:
    rig = _Rig((_window("freeze"),))
    seen = rig.frames(60)
    inside = [(f, fix) for t, f, fix in seen if 1.0 < t < 2.0]
    before = [f for t, f, _ in seen if t <= 1.0]
    assert inside and all(fix is None for _, fix in inside)
    assert all(np.array_equal(f.image, before[-1].image) for f, _ in inside)  # the stale image again
    assert rig.pipeline.counters.frozen >= len(inside) - 1
    after = [fix for t, _, fix in seen if t > 2.1]
    assert after and all(fix is not None for fix in after)


def test_that_a_stray_marker_is_ignored_and_a_twin_of_the_vehicles_marker_is_refused() -> None:
    stray = _Rig((_window("false_marker", 0.0, 10.0, marker_id=7),))
    fixes = [fix for _, _, fix in stray.frames(10)]
    assert all(fix is not None and np.linalg.norm(fix.position_m - stray.position) < 0.02 for fix in fixes)
    assert stray.pipeline.counters.unknown_id == 0  # the real marker is still in view: fixes as usual
    twin = _Rig((_window("false_marker", 0.0, 10.0, marker_id=0),))
    assert all(fix is None for _, _, fix in twin.frames(10))
    assert twin.pipeline.counters.duplicate_id == 10


def test_that_a_marker_cut_by_the_image_border_gives_no_fix_rather_than_a_wrong_one() -> None:
    rig = _Rig((_window("half_out_of_view", 0.0, 10.0),))
    assert all(fix is None for _, _, fix in rig.frames(10))
    c = rig.pipeline.counters
    assert c.no_marker + c.at_border == 10 and rig.faults.counters.shifted == 10


def test_that_route_relative_windows_wait_for_the_route_and_report_their_start_and_end() -> None:
    waiting = _Rig((_window("dropout", 0.0, 100.0),), epoch=None)
    assert all(fix is not None for _, _, fix in waiting.frames(5)), "no route yet: no fault"
    rig = _Rig((_window("dropout", 0.5, 0.5),))
    rig.frames(30)
    assert rig.events == ["camera fault dropout started (0.5 s)", "camera fault dropout ended"]


def test_that_a_cut_marker_fault_on_a_real_camera_is_refused_at_start() -> None:
    class Plain:
        def read(self) -> Frame | None:
            return None

        def close(self) -> None:
            pass

    with pytest.raises(VisionError, match=r"windows\[0\]: half_out_of_view needs"):
        FaultyFrameSource(Plain(), CameraFaultsConfig(windows=(_window("half_out_of_view"),)), lambda: 0.0)


# --- a disk that hangs -------------------------------------------------------------------------------


def _row(k: int) -> list[object]:
    values: dict[str, object] = dict.fromkeys(COLUMNS, math.nan)
    values.update(t_s=float(k), tick_s=float(k), state="route", phase="", stream=1)
    return [values[c] for c in COLUMNS]


def _returns(fn: Any, timeout_s: float = 10.0) -> bool:
    """Return whether ``fn()`` returned within ``timeout_s`` (a hang becomes a test failure, not a hang)."""
    done = threading.Event()

    def run() -> None:
        fn()
        done.set()

    threading.Thread(target=run, daemon=True).start()
    return done.wait(timeout_s)


def test_that_a_hung_log_disk_never_blocks_the_loop_drops_and_counts_rows_and_keeps_every_event(
    tmp_path: Path,
) -> None:
    disk = threading.Event()  # cleared: every file write hangs
    log = FlightLogWriter(tmp_path / "f", {}, queue_rows=50, flush_interval_s=0.05, before_write=disk.wait)

    def flight() -> None:
        for k in range(1000):
            log.row(_row(k))
            if k % 10 == 0:
                log.event(float(k), f"event {k}")

    assert _returns(flight), "row() or event() blocked on the hung disk"
    stats = log.stats()
    assert stats["rows_dropped"] >= 1000 - 51 and stats["events_pending"] >= 99
    assert _returns(lambda: log.close(timeout_s=0.0)), "closing from the loop must not wait for the disk"
    disk.set()  # the disk recovers
    log.close(timeout_s=10.0)
    assert log.closed
    stats = log.stats()
    assert stats["rows_written"] + stats["rows_dropped"] == 1000 and stats["events_dropped"] == 0
    events = [e["event"] for e in read_events(tmp_path / "f" / "events.jsonl")]
    assert events == [f"event {k}" for k in range(0, 1000, 10)]
    assert len(read_table(tmp_path / "f" / "flight.csv")["t_s"]) == stats["rows_written"]


def test_that_the_flight_record_is_saved_off_the_loop_and_the_newest_one_wins(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    disk = threading.Event()
    real = store_module.write_atomic

    def slow_write(path: Path, text: str, mode: int = 0o640) -> None:
        disk.wait()
        real(path, text, mode)

    monkeypatch.setattr(store_module, "write_atomic", slow_write)
    store = StateStore(tmp_path / "state")
    assert _returns(lambda: [store.save_flight_soon({"state": f"s{k}"}) for k in range(100)])
    disk.set()
    for _ in range(200):
        if (store.load_flight() or {}).get("state") == "s99":
            break
        threading.Event().wait(0.02)
    assert store.load_flight() == {"state": "s99"} and store.records_written <= 3


def test_that_a_flight_log_row_is_written_as_json_safe_text_even_with_odd_values(tmp_path: Path) -> None:
    log = FlightLogWriter(tmp_path / "f", {})
    row = _row(1)
    row[COLUMNS.index("est_x_m")] = np.float32(1.5)
    log.row(row)
    log.event(0.0, 'text with "quotes" and \n newline', detail={"nested": [1, 2]})
    log.close()
    assert read_table(tmp_path / "f" / "flight.csv")["est_x_m"][0] == 1.5
    assert json.loads((tmp_path / "f" / "events.jsonl").read_text().splitlines()[0])["detail"] == {
        "nested": [1, 2]
    }


def test_that_px4_heartbeats_from_a_stranger_cannot_take_over_the_link() -> None:
    async def main() -> tuple[int, bool]:
        from link_helpers import free_udp_port

        port = free_udp_port()
        link = MavlinkLink(load_config(overrides=[f"link.connection=udpin:127.0.0.1:{port}"]).link)
        task = asyncio.create_task(link.run())
        await asyncio.sleep(0.1)
        codec = MavlinkCodec(1, 1)
        hb = px4.set_mode_command(px4.OFFBOARD)  # any message; then a heartbeat saying OFFBOARD
        loop = asyncio.get_running_loop()
        first, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
        second, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
        standby = dialect.MAVLink_heartbeat_message(2, 12, 1, 0x040000, 3, 3)  # PX4, quadrotor, AUTO.LOITER
        first.sendto(codec.pack(standby), ("127.0.0.1", port))
        await asyncio.sleep(0.1)
        offboard = dialect.MAVLink_heartbeat_message(2, 12, 1 | 128, 0x060000, 4, 3)  # OFFBOARD, armed
        for _ in range(5):
            second.sendto(codec.pack(offboard), ("127.0.0.1", port))
            second.sendto(codec.pack(hb.message(1, 1)), ("127.0.0.1", port))
        await asyncio.sleep(0.2)
        status = link.vehicle_status()
        foreign = int(link.counters()["foreign_packets"])
        task.cancel()
        first.close()
        second.close()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return foreign, status.mode_name == "OFFBOARD" or status.armed

    foreign, taken_over = asyncio.run(main())
    assert foreign == 10 and not taken_over


def test_that_a_second_auto_flight_switches_to_offboard_before_arming_where_px4_refuses_to_arm() -> None:
    from companion.executive import (
        EngageMode,
        ExecutiveParams,
        ExecutiveState,
        FlightState,
        Observation,
        Plan,
        Request,
        step,
    )
    from companion.planning.reference import HoverReference

    params = ExecutiveParams(engage=EngageMode.AUTO)
    plan = Plan("p", HoverReference((0.0, 0.0, 1.0), 5.0, 0.0))
    state = ExecutiveState(flight=FlightState.ENGAGING, since_s=0.0, plan=plan, flying=plan)

    def obs(mode: str, armed: bool) -> Observation:
        return Observation(2.0, True, mode, armed, True, True, 0.02, np.zeros(3))

    # The last flight ended in AUTO.LAND: PX4 will not arm there, so OFFBOARD comes first ...
    _, decision = step(state, obs("AUTO.LAND", False), (), params)
    assert decision.requests == (Request.OFFBOARD,)
    # ... and once in OFFBOARD (disarmed, setpoints streaming) it arms; from Hold it arms first as before.
    _, decision = step(state, obs("OFFBOARD", False), (), params)
    assert decision.requests == (Request.ARM,)
    _, decision = step(state, obs("AUTO.LOITER", False), (), params)
    assert decision.requests == (Request.ARM,)
