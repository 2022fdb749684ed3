"""Capture sources behind one :class:`FrameSource` port, and a capture thread with a latest-wins handoff.

Sources: a V4L2 device (index or ``/dev/videoN``, with resolution, fps and exposure where the driver
allows), a GStreamer pipeline string (ending in ``appsink``; needs an OpenCV built with GStreamer), a video
file, a folder (or glob) of images, a Pi CSI camera through picamera2 (an optional import: Debian's
``python3-picamera2``, never a dependency), and frames streamed by another process on a Unix socket
(:mod:`companion.vision.ipc`: ``companion camera-sim``, the simulator's synthetic camera, or an integrator's
own capture program).

Every frame carries ``t_s``, the capture time on the injected clock (the daemon's one clock): the moment the
driver handed the frame over, minus ``camera.latency_s``, and ``seq``, its number in the stream.

Capture blocks, so it runs in a thread (:class:`ThreadedCapture`), never on the event loop. The thread hands
frames to the detector through a one-slot mailbox: a new frame replaces one not yet taken (stale frames
are worse than none), and every replaced frame is counted as a drop.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from companion.config import CameraConfig, Config
from companion.errors import VisionError
from companion.vision.frame import Clock, Frame, FrameSource
from companion.vision.ipc import IpcFrameSource

__all__ = ["Clock", "Frame", "FrameSource", "ThreadedCapture", "open_source"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


# --- OpenCV VideoCapture: V4L2, GStreamer, video files --------------------------------------------


class VideoCaptureSource:
    """A cv2.VideoCapture: V4L2 device, GStreamer pipeline or video file."""

    def __init__(
        self,
        capture: Any,
        clock: Clock,
        *,
        latency_s: float = 0.0,
        description: str = "camera",
        to_gray: bool = True,
    ) -> None:
        self._cap = capture
        self._clock = clock
        self._latency_s = latency_s
        self._seq = 0
        self._to_gray = to_gray
        self.description = description
        #: Consecutive failed reads on a live device before the stream is declared ended.
        self.max_failures = 30
        self._failures = 0

    @property
    def size_px(self) -> tuple[int, int]:
        """Return the (width, height) the driver actually delivers."""
        return (
            int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )

    def read(self) -> Frame | None:
        """Return the next frame (timestamped when the driver returned it), or None at the end."""
        while True:
            ok, image = self._cap.read()
            t_s = self._clock() - self._latency_s
            if ok and image is not None:
                self._failures = 0
                break
            self._failures += 1
            if self._failures >= self.max_failures or not self._cap.isOpened():
                return None
        if self._to_gray and image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        frame = Frame(t_s=t_s, seq=self._seq, image=image)
        self._seq += 1
        return frame

    def close(self) -> None:
        """Release the capture."""
        self._cap.release()


def open_v4l2(camera: CameraConfig, clock: Clock) -> VideoCaptureSource:
    """Return a V4L2 device source with the config's resolution, fps and exposure (as far as allowed)."""
    device: int | str = int(camera.device) if camera.device.isdigit() else camera.device
    cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
    if not cap.isOpened():
        raise VisionError(f"camera.device: cannot open V4L2 device {camera.device!r}")
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, camera.width_px)
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, camera.height_px)
    cap.set(cv2.CAP_PROP_FPS, camera.fps)
    # One driver buffer: the newest frame, not one queued behind older ones (not every driver obeys).
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    if camera.exposure is not None:
        # V4L2 through OpenCV: auto-exposure 1 = manual, 3 = aperture priority (auto).
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)
        cap.set(cv2.CAP_PROP_EXPOSURE, camera.exposure)
    source = VideoCaptureSource(cap, clock, latency_s=camera.latency_s, description=f"v4l2 {camera.device}")
    got = source.size_px
    if got != (camera.width_px, camera.height_px):
        source.close()
        raise VisionError(
            f"camera: {camera.device} delivers {got[0]}x{got[1]}, not camera.width_px x height_px "
            f"{camera.width_px}x{camera.height_px}"
        )
    return source


def open_gstreamer(camera: CameraConfig, clock: Clock) -> VideoCaptureSource:
    """Return a GStreamer pipeline source (``camera.device`` is the pipeline, ending in appsink)."""
    cap = cv2.VideoCapture(camera.device, cv2.CAP_GSTREAMER)
    if not cap.isOpened():
        build = cv2.getBuildInformation()
        has = any("GStreamer" in line and "YES" in line for line in build.splitlines())
        why = "" if has else " (this OpenCV build has no GStreamer support)"
        raise VisionError(f"camera.device: cannot open GStreamer pipeline {camera.device!r}{why}")
    return VideoCaptureSource(cap, clock, latency_s=camera.latency_s, description="gstreamer")


def open_video_file(path: str, clock: Clock, latency_s: float = 0.0) -> VideoCaptureSource:
    """Return a source reading a video file frame by frame (timestamps from the clock at read time)."""
    if not Path(path).is_file():
        raise VisionError(f"camera.device: no such video file {path!r}")
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise VisionError(f"camera.device: cannot decode video file {path!r}")
    source = VideoCaptureSource(cap, clock, latency_s=latency_s, description=path)
    source.max_failures = 1  # a file that fails to read has ended
    return source


# --- image folders ----------------------------------------------------------------------------------


def image_paths(dir_or_glob: str) -> list[Path]:
    """Return the image files of a directory, or matching a glob, sorted by name."""
    p = Path(dir_or_glob)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    else:
        # An absolute glob (/data/*.png) is anchored at the root; a relative one at the working directory.
        root = Path(p.anchor) if p.is_absolute() else Path()
        pattern = str(p.relative_to(p.anchor)) if p.is_absolute() else dir_or_glob
        files = sorted(f for f in root.glob(pattern) if f.suffix.lower() in IMAGE_SUFFIXES)
    return files


class ImageFolderSource:
    """Frames from image files in name order (grayscale); an unreadable file is skipped."""

    def __init__(self, dir_or_glob: str, clock: Clock) -> None:
        self._files = image_paths(dir_or_glob)
        if not self._files:
            raise VisionError(f"camera.device: no images ({', '.join(IMAGE_SUFFIXES)}) in {dir_or_glob!r}")
        self._clock = clock
        self._next = 0
        self.unreadable: list[Path] = []

    def read(self) -> Frame | None:
        """Return the next image as a frame, or None after the last one."""
        while self._next < len(self._files):
            path = self._files[self._next]
            seq = self._next
            self._next += 1
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                self.unreadable.append(path)
                continue
            return Frame(t_s=self._clock(), seq=seq, image=np.asarray(image, dtype=np.uint8))
        return None

    def close(self) -> None:
        """Nothing to release."""


# --- Raspberry Pi CSI camera ------------------------------------------------------------------------


class PiCameraSource:
    """A Pi CSI camera through picamera2 (imported only when this source is chosen)."""

    def __init__(self, camera: CameraConfig, clock: Clock) -> None:
        try:
            picamera2 = importlib.import_module("picamera2")
        except ImportError:
            raise VisionError(
                "camera.source: picamera2 is not installed "
                "(on Raspberry Pi OS: apt install python3-picamera2)"
            ) from None
        self._cam = picamera2.Picamera2()
        controls: dict[str, Any] = {"FrameRate": camera.fps}
        if camera.exposure is not None:
            controls |= {"AeEnable": False, "ExposureTime": int(camera.exposure)}
        config = self._cam.create_video_configuration(
            main={"size": (camera.width_px, camera.height_px), "format": "YUV420"}, controls=controls
        )
        self._cam.configure(config)
        self._cam.start()
        self._clock = clock
        self._latency_s = camera.latency_s
        self._size = (camera.width_px, camera.height_px)
        self._seq = 0

    def read(self) -> Frame | None:
        """Return the next frame: the Y (luma) plane of the YUV420 buffer, i.e. grayscale."""
        yuv = self._cam.capture_array("main")
        t_s = self._clock() - self._latency_s
        frame = Frame(
            t_s=t_s, seq=self._seq, image=np.ascontiguousarray(yuv[: self._size[1], : self._size[0]])
        )
        self._seq += 1
        return frame

    def close(self) -> None:
        """Stop the camera."""
        self._cam.stop()
        self._cam.close()


def open_source(config: Config, clock: Clock) -> FrameSource:
    """Return the configured frame source (``ipc``: connects when first read)."""
    camera = config.camera
    if camera.source == "v4l2":
        return open_v4l2(camera, clock)
    if camera.source == "gstreamer":
        return open_gstreamer(camera, clock)
    if camera.source == "file":
        return open_video_file(camera.device, clock, camera.latency_s)
    if camera.source == "folder":
        return ImageFolderSource(camera.device, clock)
    if camera.source == "picamera2":
        return PiCameraSource(camera, clock)
    return IpcFrameSource(camera.socket, clock)


# --- capture thread and latest-wins mailbox ---------------------------------------------------------


@dataclass(frozen=True)
class CaptureStats:
    """Counts of the capture thread: frames read, frames replaced before being taken, source errors."""

    frames: int
    dropped: int
    errors: int
    ended: bool


class ThreadedCapture:
    """Reads a FrameSource in a thread; the consumer takes the newest frame (latest wins, drops counted).

    Use ``await capture.next()`` on the event loop (it never blocks the loop), or ``wait(timeout_s)`` from a
    thread. An exception in the source ends the stream (counted in ``errors``; the message is kept in
    ``last_error``) rather than killing the thread silently.
    """

    def __init__(self, source: FrameSource, name: str = "camera-capture") -> None:
        self._source = source
        self._name = name
        self._cond = threading.Condition()
        self._slot: Frame | None = None
        self._frames = 0
        self._dropped = 0
        self._errors = 0
        self._ended = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None
        self.last_error: str | None = None

    def start(self) -> None:
        """Start the capture thread."""
        if self._thread is not None:
            raise RuntimeError("capture already started")
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the thread to stop, close the source, and wait for the thread at most ``timeout_s``."""
        self._stop.set()
        with contextlib.suppress(Exception):
            self._source.close()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self._source.read()
                if frame is None:
                    break
                self._put(frame)
        except Exception as exc:  # a broken driver ends the stream; the daemon sees `ended` and `errors`
            with self._cond:
                self._errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()
            self._wake_loop()

    def _put(self, frame: Frame) -> None:
        with self._cond:
            if self._slot is not None:
                self._dropped += 1  # latest wins: the untaken older frame is stale now
            self._slot = frame
            self._frames += 1
            self._cond.notify_all()
        self._wake_loop()

    def _wake_loop(self) -> None:
        loop, event = self._loop, self._event
        if loop is not None and event is not None:
            with contextlib.suppress(RuntimeError):  # the loop may already be closed at shutdown
                loop.call_soon_threadsafe(event.set)

    def latest(self) -> Frame | None:
        """Return the newest untaken frame and empty the slot, or None when there is none."""
        with self._cond:
            frame, self._slot = self._slot, None
            return frame

    def wait(self, timeout_s: float) -> Frame | None:
        """Return the newest frame, waiting up to ``timeout_s``; None on timeout or end of stream."""
        with self._cond:
            self._cond.wait_for(lambda: self._slot is not None or self._ended, timeout_s)
            frame, self._slot = self._slot, None
            return frame

    async def next(self) -> Frame | None:
        """Return the newest frame as soon as there is one; None once the stream has ended."""
        if self._event is None:
            self._loop = asyncio.get_running_loop()
            self._event = asyncio.Event()
        while True:
            # No await between clear() and the check: a frame put after the check sets the event again.
            self._event.clear()
            frame = self.latest()
            if frame is not None:
                return frame
            if self._ended:
                return None
            await self._event.wait()

    @property
    def stats(self) -> CaptureStats:
        """Return the capture counters."""
        with self._cond:
            return CaptureStats(self._frames, self._dropped, self._errors, self._ended)
