"""Shared helpers of the vision tests: configs and true poses synthesised from ground truth."""

from __future__ import annotations

import numpy as np

from companion.config import Config, load_config
from companion.frames import quaternion_from_euler

#: The test camera is straight above the origin looking down: a CoM at height z is CAMERA_Z_M - z - 0.05 away.
CAMERA_Z_M = 5.0
MARKER_ABOVE_COM_M = 0.05


def external_config(*overrides: str, noise: float = 0.0, blur: float = 0.0) -> Config:
    """Return a config: camera at (0, 0, CAMERA_Z_M) looking down; a 0.10 m marker 5 cm above the CoM."""
    return load_config(
        overrides=[
            f"vision.external.camera_position_m=[0, 0, {CAMERA_Z_M}]",
            f"camera.synthetic.noise_sigma={noise}",
            f"camera.synthetic.blur_sigma_px={blur}",
            *overrides,
        ]
    )


def pose_at_range(
    rng: np.random.Generator, range_m: float, tilt_deg: float = 15.0, spread: float = 0.3
) -> tuple[np.ndarray, np.ndarray]:
    """Return a true (position ENU m, attitude wxyz) putting the marker ``range_m`` below the test camera.

    Roll and pitch uniform in +-tilt_deg, yaw in +-180 deg; lateral offset up to ``spread`` x range.
    """
    xy = rng.uniform(-spread, spread, 2) * range_m
    position = np.array([xy[0], xy[1], CAMERA_Z_M - range_m - MARKER_ABOVE_COM_M])
    euler = np.radians(
        [rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-180, 180)]
    )
    return position, quaternion_from_euler(euler)
