"""Camera fault injection: a :class:`~companion.vision.camera.FrameSource` wrapper applying the windows of
``camera.faults`` (testing only; the daemon builds it only when windows are configured).

Kinds (each a window ``start_s``..``start_s + duration_s`` after the start of the current route, or after
the first frame):

* ``freeze``: the image of the last frame before the window is delivered again and again, with fresh
  timestamps and numbers — a driver re-delivering a stale buffer, the nastiest camera fault because it looks
  like data (the pipeline recognises and refuses such frames, ``vision.refuse_frozen_frames``);
* ``dropout``: no frames at all (a cable, a driver hang);
* ``false_marker``: a printed marker ``marker_id`` drawn at ``position_px`` (side ``size_px``): an id outside
  the layout is a stray marker, the layout's own id a decoy twin;
* ``half_out_of_view``: the image is shifted so that its nearest border passes through the vehicle's marker
  centre (what the camera sees when the vehicle flies to the edge of its view); needs a source that knows
  where the marker is (the synthetic camera).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import CameraFaultsConfig, CameraFaultWindow
from companion.errors import VisionError
from companion.vision.frame import Clock, Frame, FrameSource
from companion.vision.markers import aruco_dictionary

UInt8Array = npt.NDArray[np.uint8]


class MarkerLocator(Protocol):
    """A source that can tell where the vehicle's marker is in its last frame (the synthetic camera)."""

    def marker_centre_px(self) -> tuple[float, float] | None:
        """Return the marker centre in the last frame, px, or None."""
        ...


@dataclass
class CameraFaultCounters:
    """What the fault windows did to the frames."""

    frames: int = 0
    dropped: int = 0
    frozen: int = 0
    false_markers: int = 0
    shifted: int = 0


class FaultyFrameSource:
    """Applies ``camera.faults`` to the frames of ``inner`` (see the module docstring)."""

    def __init__(
        self,
        inner: FrameSource,
        faults: CameraFaultsConfig,
        clock: Clock,
        *,
        epoch: Callable[[], float | None] | None = None,
        dictionary: str = "DICT_4X4_50",
        levels: tuple[float, float] = (0.06, 0.85),
        on_event: Callable[[str], None] | None = None,
    ) -> None:
        self.inner = inner
        self.faults = faults
        self.clock = clock
        self._epoch = epoch
        self._start_s: float | None = None
        self._dictionary = aruco_dictionary(dictionary)
        self._levels = levels
        self._on_event = on_event
        self._locate: Callable[[], tuple[float, float] | None] | None = getattr(
            inner, "marker_centre_px", None
        )
        for i, w in enumerate(faults.windows):
            if w.kind == "half_out_of_view" and self._locate is None:
                raise VisionError(
                    f"camera.faults.windows[{i}]: half_out_of_view needs a source that knows where the "
                    "marker is (camera.source: ipc from companion camera-sim, which says where it drew it)"
                )
        self.counters = CameraFaultCounters()
        self._active: frozenset[int] = frozenset()
        self._last_image: UInt8Array | None = None
        self._frozen: UInt8Array | None = None
        self._textures: dict[tuple[int, int], UInt8Array] = {}

    def _elapsed_s(self, now_s: float) -> float | None:
        if self.faults.relative_to == "start":
            if self._start_s is None:
                self._start_s = now_s
            return now_s - self._start_s
        t0 = self._epoch() if self._epoch is not None else None
        return None if t0 is None else now_s - t0

    def active_windows(self, now_s: float) -> list[CameraFaultWindow]:
        """Return the windows in force at ``now_s`` (and report windows that start or end)."""
        elapsed = self._elapsed_s(now_s)
        active: list[CameraFaultWindow] = []
        ids: set[int] = set()
        for i, w in enumerate(self.faults.windows):
            if elapsed is not None and w.start_s <= elapsed < w.start_s + w.duration_s:
                active.append(w)
                ids.add(i)
        now_active = frozenset(ids)
        if now_active != self._active and self._on_event is not None:
            for i in sorted(now_active - self._active):
                w = self.faults.windows[i]
                self._on_event(f"camera fault {w.kind} started ({w.duration_s:g} s)")
            for i in sorted(self._active - now_active):
                self._on_event(f"camera fault {self.faults.windows[i].kind} ended")
        self._active = now_active
        return active

    def read(self) -> Frame | None:
        """Return the next frame with the faults in force applied, or None at the end of the stream."""
        while True:
            frame = self.inner.read()
            if frame is None:
                return None
            self.counters.frames += 1
            windows = self.active_windows(self.clock())
            kinds = {w.kind for w in windows}
            if "dropout" in kinds:
                self.counters.dropped += 1
                continue
            image = frame.image
            if "freeze" in kinds:
                if self._frozen is None:
                    self._frozen = self._last_image if self._last_image is not None else image
                image = self._frozen
                self.counters.frozen += 1
            else:
                self._frozen = None
                self._last_image = image
            if "half_out_of_view" in kinds:
                image = self._cut_marker(image)
            for w in windows:
                if w.kind == "false_marker":
                    image = self._draw_marker(image, w)
                    self.counters.false_markers += 1
            return Frame(frame.t_s, frame.seq, image)

    def _cut_marker(self, image: UInt8Array) -> UInt8Array:
        """Return the image shifted so that its nearest border passes through the marker's centre."""
        assert self._locate is not None
        centre = self._locate()
        if centre is None or not all(math.isfinite(c) for c in centre):
            return image
        h, w = image.shape[:2]
        u, v = centre
        # Distance to each border and the shift (dx, dy) that puts the centre on it.
        options = [
            (u, (-u, 0.0)),
            (w - 1 - u, (w - 1 - u, 0.0)),
            (v, (0.0, -v)),
            (h - 1 - v, (0.0, h - 1 - v)),
        ]
        _, (dx, dy) = min(options, key=lambda o: o[0])
        ix, iy = round(dx), round(dy)
        out = np.full_like(image, int(image.mean()))
        src = image[max(0, -iy) : min(h, h - iy), max(0, -ix) : min(w, w - ix)]
        out[max(0, iy) : max(0, iy) + src.shape[0], max(0, ix) : max(0, ix) + src.shape[1]] = src
        self.counters.shifted += 1
        return out

    def _texture(self, marker_id: int, side_px: int) -> UInt8Array:
        key = (marker_id, side_px)
        texture = self._textures.get(key)
        if texture is None:
            cells = int(self._dictionary.markerSize) + 2
            inner = max(cells, round(side_px * cells / (cells + 2)))  # the black square; a cell of quiet zone
            marker = cv2.aruco.generateImageMarker(self._dictionary, marker_id, inner, borderBits=1)
            pad = max(1, (side_px - inner) // 2)
            printed = cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
            black, white = self._levels
            texture = np.asarray(
                np.clip(255.0 * (black + (white - black) * printed / 255.0), 0, 255), dtype=np.uint8
            )
            self._textures[key] = texture
        return texture

    def _draw_marker(self, image: UInt8Array, window: CameraFaultWindow) -> UInt8Array:
        """Return a copy of the image with the window's marker drawn at its position."""
        try:
            texture = self._texture(window.marker_id, round(window.size_px))
        except cv2.error:
            return image  # an id the dictionary does not have: nothing to draw
        out = image.copy()
        h, w = out.shape[:2]
        n = texture.shape[0]
        x0 = round(window.position_px[0] - n / 2)
        y0 = round(window.position_px[1] - n / 2)
        xs, ys = max(0, x0), max(0, y0)
        xe, ye = min(w, x0 + n), min(h, y0 + n)
        if xe <= xs or ye <= ys:
            return image
        patch = texture[ys - y0 : ye - y0, xs - x0 : xe - x0]
        if out.ndim == 3:
            out[ys:ye, xs:xe] = patch[:, :, None]
        else:
            out[ys:ye, xs:xe] = patch
        return out

    def close(self) -> None:
        """Close the wrapped source."""
        with contextlib.suppress(Exception):
            self.inner.close()

    def stats(self) -> dict[str, int]:
        """Return the fault counters for ``status``."""
        return asdict(self.counters)
