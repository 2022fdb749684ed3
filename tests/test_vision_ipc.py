"""Frames from a camera process over a Unix socket (camera.source: ipc, companion camera-sim)."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.errors import VisionError
from companion.vision.ipc import HEADER_LEN, FrameHeader, IpcFrameSource, encode_frame


def _serve(path: Path, payloads: list[bytes], ready: threading.Event) -> None:
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)
    ready.set()
    conn, _ = listener.accept()
    for p in payloads:
        conn.sendall(p)
    conn.close()
    listener.close()


def test_that_frames_cross_the_socket_intact_with_their_capture_time_on_the_daemons_clock(
    tmp_path: Path,
) -> None:
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    bgr = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    now_ns = time.monotonic_ns()
    payloads = [
        encode_frame(gray, 7, now_ns - 30_000_000, (12.5, 20.25)),  # captured 30 ms ago
        encode_frame(bgr, 8, now_ns - 10_000_000),
    ]
    path = tmp_path / "cam.sock"
    ready = threading.Event()
    threading.Thread(target=_serve, args=(path, payloads, ready), daemon=True).start()
    ready.wait(5.0)
    # The daemon's clock is not the monotonic one (e.g. the vehicle's): t_s is its reading minus the age.
    source = IpcFrameSource(path, clock=lambda: 1000.0, monotonic_ns=lambda: now_ns)
    first = source.read()
    assert first is not None and first.seq == 7 and first.t_s == pytest.approx(1000.0 - 0.030)
    np.testing.assert_array_equal(first.image, gray)
    assert source.marker_centre_px() == pytest.approx((12.5, 20.25))
    second = source.read()
    assert second is not None and second.seq == 8 and second.image.shape == (48, 64, 3)
    np.testing.assert_array_equal(second.image, bgr)
    assert source.marker_centre_px() is None  # this producer did not say where the marker is
    assert source.read() is None  # the camera process closed the stream: the stream has ended
    source.close()


@pytest.mark.parametrize(
    ("field", "header", "message"),
    [
        ("magic", FrameHeader(1, 0, 64, 48, 1).pack().replace(b"CFR1", b"JUNK"), "bad magic"),
        ("channels", FrameHeader(1, 0, 64, 48, 2).pack(), "channels 2"),
        ("size", FrameHeader(1, 0, 0, 48, 1).pack(), "frame size 0x48"),
    ],
)
def test_that_a_broken_stream_is_refused_naming_the_field(
    tmp_path: Path, field: str, header: bytes, message: str
) -> None:
    assert len(header) == HEADER_LEN
    path = tmp_path / f"{field}.sock"
    ready = threading.Event()
    threading.Thread(target=_serve, args=(path, [header + bytes(64 * 48)], ready), daemon=True).start()
    ready.wait(5.0)
    source = IpcFrameSource(path, clock=time.monotonic)
    with pytest.raises(VisionError, match=message):
        source.read()
    source.close()


def test_that_no_camera_process_is_refused_with_what_to_start(tmp_path: Path) -> None:
    source = IpcFrameSource(tmp_path / "nobody.sock", clock=time.monotonic, connect_timeout_s=0.2)
    with pytest.raises(VisionError, match=r"no camera process on .*companion camera-sim"):
        source.read()


def test_that_a_config_asking_for_the_in_process_synthetic_camera_is_told_what_replaced_it() -> None:
    from companion.config import load_config
    from companion.errors import ConfigError

    with pytest.raises(
        ConfigError, match=r"camera: source: synthetic.*companion camera-sim.*camera.source: ipc"
    ):
        load_config(overrides=["camera.source=synthetic"])
