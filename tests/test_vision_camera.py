"""Capture sources and the capture thread's latest-wins handoff (in-memory fakes, files in tmp_path)."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.config import load_config
from companion.errors import VisionError
from companion.sim.camera import SyntheticCamera, SyntheticSource, TruePose
from companion.vision.camera import (
    Frame,
    ImageFolderSource,
    ThreadedCapture,
    image_paths,
    open_source,
    open_video_file,
)
from companion.vision.pipeline import VisionPipeline


class FakeClock:
    """A clock that advances only when slept on."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s

    def sleep(self, dt_s: float) -> None:
        self.now_s += dt_s


class CountingSource:
    """Produces ``n`` small frames; optionally waits on a gate before each, or raises after some."""

    def __init__(
        self, n: int, gate: threading.Semaphore | None = None, fail_after: int | None = None
    ) -> None:
        self.n = n
        self.i = 0
        self.gate = gate
        self.fail_after = fail_after
        self.closed = False

    def read(self) -> Frame | None:
        if self.gate is not None:
            self.gate.acquire()
        if self.fail_after is not None and self.i >= self.fail_after:
            raise OSError("device unplugged")
        if self.i >= self.n:
            return None
        self.i += 1
        return Frame(float(self.i), self.i - 1, np.zeros((4, 4), np.uint8))

    def close(self) -> None:
        self.closed = True


def test_that_the_capture_thread_hands_over_the_newest_frame_and_counts_the_dropped_ones() -> None:
    gate = threading.Semaphore(0)
    capture = ThreadedCapture(CountingSource(10, gate))
    capture.start()
    for _ in range(5):
        gate.release()
    first = None
    while first is None or first.seq < 4:  # wait until the 5th frame has landed
        first = capture.wait(1.0) or first
    gate.release(6)  # the rest, and the end of stream
    frames = [first]
    while (f := capture.wait(1.0)) is not None:
        frames.append(f)
    capture.stop()
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and seqs[-1] == 9
    stats = capture.stats
    assert stats.frames == 10 and stats.ended and stats.errors == 0
    assert stats.dropped == 10 - len(frames)


def test_that_a_failing_source_ends_the_stream_and_is_counted() -> None:
    source = CountingSource(10, fail_after=3)
    capture = ThreadedCapture(source)
    capture.start()
    while capture.wait(1.0) is not None:
        pass
    capture.stop()
    assert capture.stats.errors == 1 and capture.stats.ended
    assert capture.last_error == "OSError: device unplugged"
    assert source.closed


@pytest.mark.asyncio
async def test_that_next_awaits_frames_without_blocking_the_event_loop() -> None:
    gate = threading.Semaphore(0)
    capture = ThreadedCapture(CountingSource(3, gate))
    capture.start()
    ticks = 0

    async def ticker() -> None:
        nonlocal ticks
        while True:
            ticks += 1
            await asyncio.sleep(0.001)

    task = asyncio.create_task(ticker())
    got = []
    for _ in range(3):
        asyncio.get_running_loop().call_later(0.02, gate.release)
        frame = await asyncio.wait_for(capture.next(), 2.0)
        assert frame is not None
        got.append(frame.seq)
    gate.release()
    assert await asyncio.wait_for(capture.next(), 2.0) is None  # end of stream
    task.cancel()
    capture.stop()
    assert got == [0, 1, 2]
    assert ticks > 10  # the loop kept running while frames were awaited


def test_that_an_image_folder_is_read_in_name_order_skipping_unreadable_files(tmp_path: Path) -> None:
    for i in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.full((8, 8), 10 * i, np.uint8))
    (tmp_path / "f1b.png").write_bytes(b"not a png")
    (tmp_path / "notes.txt").write_text("ignored")
    clock = FakeClock()
    source = ImageFolderSource(str(tmp_path), clock)
    frames = []
    while (f := source.read()) is not None:
        frames.append(f)
    assert [int(f.image[0, 0]) for f in frames] == [0, 10, 20]
    assert [p.name for p in source.unreadable] == ["f1b.png"]
    assert all(f.t_s == 100.0 for f in frames)
    assert [p.name for p in image_paths(str(tmp_path / "f[01].png"))] == ["f0.png", "f1.png"]


def test_that_a_video_file_is_read_frame_by_frame_in_grayscale(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48), isColor=False)
    for i in range(4):
        writer.write(np.full((48, 64), 40 * i, np.uint8))
    writer.release()
    clock = FakeClock()
    source = open_video_file(str(path), clock, latency_s=0.03)
    frames = []
    while (f := source.read()) is not None:
        frames.append(f)
    source.close()
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert frames[0].image.shape == (48, 64)
    assert [round(float(f.image.mean()) / 40) for f in frames] == [0, 1, 2, 3]
    assert frames[0].t_s == pytest.approx(100.0 - 0.03)


def test_that_the_synthetic_source_renders_the_latest_truth_at_its_frame_rate() -> None:
    config = load_config()
    clock = FakeClock()
    truths = iter([None, *[TruePose(0.0, np.array([1.0, 1.0, 1.0]), np.array([1.0, 0, 0, 0]))] * 10])
    source = SyntheticSource(
        SyntheticCamera.from_config(config),
        lambda: next(truths),
        clock,
        fps=20.0,
        sleep=clock.sleep,
        max_frames=4,
    )
    frames = []
    while (f := source.read()) is not None:
        frames.append(f)
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert np.allclose(np.diff([f.t_s for f in frames]), 0.05)
    pipeline = VisionPipeline.from_config(config)
    fix = pipeline.process(frames[-1])
    assert fix is not None and np.linalg.norm(fix.position_m - [1.0, 1.0, 1.0]) < 0.01


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["camera.source=v4l2", "camera.device=/dev/video99"], "cannot open V4L2 device"),
        (["camera.source=file", "camera.device=/nonexistent.avi"], "no such video file"),
        (["camera.source=folder", "camera.device=/nonexistent/*.png"], "no images"),
    ],
)
def test_that_sources_that_cannot_open_raise_a_vision_error(overrides: list[str], message: str) -> None:
    with pytest.raises(VisionError, match=message):
        open_source(load_config(overrides=overrides), FakeClock())


def test_that_the_daemons_ipc_camera_waits_for_its_process_and_for_it_again_after_a_restart(
    tmp_path: Path,
) -> None:
    import socket
    import time

    from companion.vision.ipc import IpcFrameSource, encode_frame

    path = tmp_path / "cam.sock"
    source = open_source(load_config(overrides=[f"camera.socket={path}"]), FakeClock())
    assert isinstance(source, IpcFrameSource)
    got: list[int] = []
    reader = threading.Thread(target=lambda: got.extend(f.seq for f in iter(source.read, None)), daemon=True)
    reader.start()
    time.sleep(0.3)  # no camera process yet: the source waits, it does not end the stream
    assert reader.is_alive() and got == []
    image = np.zeros((16, 16), dtype=np.uint8)
    for run, seqs in enumerate(([1, 2], [3])):  # the camera process starts, stops, and starts again
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as listener:
            listener.bind(str(path))
            listener.listen(1)
            conn, _ = listener.accept()
            for seq in seqs:
                conn.sendall(encode_frame(image, seq, time.monotonic_ns()))
            deadline = time.monotonic() + 5.0
            while len(got) < (2 if run == 0 else 3) and time.monotonic() < deadline:
                time.sleep(0.01)
            conn.close()
        path.unlink()
    assert got == [1, 2, 3] and source.connections >= 2
    source.close()
    reader.join(2.0)
    assert not reader.is_alive()


def test_that_closing_the_ipc_camera_while_it_waits_for_its_process_ends_the_stream_without_an_error(
    tmp_path: Path,
) -> None:
    import time

    from companion.vision.ipc import IpcFrameSource

    source = open_source(load_config(overrides=[f"camera.socket={tmp_path / 'none.sock'}"]), FakeClock())
    assert isinstance(source, IpcFrameSource)
    ended: list[object] = []
    errors: list[BaseException] = []

    def read() -> None:
        try:
            ended.append(source.read())
        except BaseException as exc:  # the assertion below names it
            errors.append(exc)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    time.sleep(0.2)  # the reader is inside the wait for a camera process
    source.close()
    reader.join(2.0)
    assert not reader.is_alive() and errors == [] and ended == [None]


def test_that_picamera2_is_an_optional_import() -> None:
    try:
        import picamera2  # noqa: F401
    except ImportError:
        with pytest.raises(VisionError, match="picamera2 is not installed"):
            open_source(load_config(overrides=["camera.source=picamera2"]), FakeClock())
    else:
        pytest.skip("picamera2 is installed here")
