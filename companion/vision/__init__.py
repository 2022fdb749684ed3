"""Vision (shell): capture, marker detection and pose, calibration, camera geometry -> PositionFix."""
