"""What every camera source hands over: a frame, the source port, and the injected clock's type."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

#: The injected clock: monotonic seconds.
Clock = Callable[[], float]


@dataclass(frozen=True)
class Frame:
    """One camera image: grayscale (H, W) or BGR (H, W, 3) uint8, its capture time (s) and number."""

    t_s: float
    seq: int
    image: npt.NDArray[np.uint8]


class FrameSource(Protocol):
    """Where frames come from. ``read`` blocks until the next frame; None means the stream has ended."""

    def read(self) -> Frame | None:
        """Return the next frame, or None at the end of the stream."""
        ...

    def close(self) -> None:
        """Release the device or file."""
        ...
