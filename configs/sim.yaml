# companion sim: the daemon against the embedded simulated vehicle (`companion sim`).
# The vehicle model comes from the scenario (default paper-fig4). `companion sim` adds the loopback ports,
# starts `companion camera-sim` (renders the markers from the vehicle's HIL_STATE_QUATERNION truth with the
# `camera` settings below and streams the frames on a Unix socket: camera.source ipc), auto engage, temporary dirs.
camera:
  source: ipc
  fps: 20.0                   # the paper's camera rate (DESIGN.md section 4)
  synthetic:
    noise_sigma: 2.0
    blur_sigma_px: 0.5
link:
  truth:
    rate_hz: 100.0            # the camera process asks SIH-like truth at 100 Hz (SET_MESSAGE_INTERVAL from the truth socket)
executive:
  engage: auto                # arm, OFFBOARD, take off by ourselves (no pilot in simulation)
  geofence: {min_m: [-2.0, -2.0, -0.5], max_m: [4.0, 4.0, 3.0]}
logging:
  level: info
