# companion — default configuration. Every key, its unit and its default.
# Load with `--config FILE`; override one key with `--set key.path=value` (value parsed as YAML).
# Unknown keys and out-of-range values are refused with the key path named.
# Frames: the core works in ENU world / FLU body (z up); PX4's NED/FRD appears only on the MAVLink wire.

vehicle:                      # the model of eq. 1-2 that the controller and the estimator use
  mass_kg: 0.4                # m, kg (paper: 0.4; PX4 SIH quad: 1.0)
  hover_thrust: 0.5           # normalised thrust that hovers (PX4 MPC_THR_HOVER), refined online
  drag_n_per_m_s: 0.0         # linear drag k_d, N/(m/s): force -k_d v (PX4 SIH quad: 1.0)
  gravity_m_s2: 9.80665       # g, m/s^2
  attitude:                   # the autopilot's closed attitude loop, eq. 2, per axis [roll, pitch, yaw]
    time_constant_s: [0.17, 0.17, 0.17]   # T, s (paper: 0.17; PX4 v1.16 SIH measured: 0.085)
    damping: [0.35, 0.35, 0.35]           # d (paper: 0.35; PX4 SIH: 0.6)
    delay_s: 0.0                          # pure delay before the loop reacts, s (PX4 SIH: ~0.05)

control:
  law: full_order             # full_order (4th-order deviation equation through eq. 2) | paper (eq. 3-9)
  rate_hz: 100.0              # controller and setpoint rate, Hz (10-500)
  paper:                      # eq. 3-4 gains per axis [x, y, z], 1/s; unstable on T = 0.17 s above alpha+k = 4.1
    k: [4.0, 4.0, 4.0]
    alpha: [4.0, 4.0, 4.0]
  full_order:
    horizontal_poles_rad_s: [6.0, 6.0, 6.0, 6.0]  # k1..k4: roots of the 4th-order horizontal deviation eq.
    vertical_poles_rad_s: [4.0, 4.0]              # k, alpha of the vertical S_z law (eq. 3-4)
    max_velocity_error_m_s: 1.0                   # far from the path: closing speed cap, m/s
    braking_deceleration_m_s2: 1.0                # far from the path: braking curve deceleration, m/s^2
    max_acceleration_error_m_s2: 3.0              # clip on the horizontal acceleration error, m/s^2
    max_jerk_error_m_s3: 20.0                     # clip on the horizontal jerk error, m/s^3
    max_vertical_velocity_error_m_s: 1.0          # clip on the vertical closing speed, m/s
    max_vertical_acceleration_error_m_s2: 3.0     # clip on the vertical acceleration error, m/s^2
  limits:
    max_tilt_deg: 35.0        # largest commanded tilt from vertical, deg (0-60]
    min_thrust: 0.05          # normalised thrust floor sent to PX4 [0, 1]
    max_thrust: 0.9           # normalised thrust ceiling sent to PX4 [0, 1]
  hover_thrust_estimator:     # PX4-like one-state Kalman filter on the hover thrust
    enabled: true
    process_noise_per_s: 1.296e-05   # random-walk variance growth per s (PX4 HTE_HT_NOISE = 0.0036, squared)
    accel_noise_m_s2: 0.5            # vertical acceleration measurement noise, m/s^2
    gate_sigma: 3.0                  # innovations beyond this many sigma are ignored

executive:                    # the mission state machine (companion/executive.py)
  engage: pilot               # pilot: the pilot switches PX4 to OFFBOARD while setpoints stream | auto: arm + OFFBOARD + take off
  prestream_s: 1.5            # setpoints stream this long before OFFBOARD is requested (PX4 needs >= 1 s), s
  engage_timeout_s: 15.0      # auto: give up engaging after this long, s
  request_retry_s: 1.0        # re-send an unanswered arm/OFFBOARD/LAND request after this long, s
  max_requests: 5             # ... at most this many times
  takeoff_speed_m_s: 0.5      # climb to the mission altitude: peak speed, m/s
  takeoff_accel_m_s2: 0.5     # ... peak acceleration, m/s^2
  transfer_speed_m_s: 0.5     # move to the route's first point: peak speed, m/s
  transfer_accel_m_s2: 0.5    # ... peak acceleration, m/s^2
  max_yaw_rate_deg_s: 30.0    # yaw turn on the way to the first point, deg/s
  failsafe_action: land       # land (PX4 LAND) | stop_streaming (PX4's COM_OBL_RC_ACT after COM_OF_LOSS_T)
  max_fix_age_s: 2.5          # failsafe when the last camera fix is older, s (shorter gaps are flown on prediction)
  geofence: null              # optional box, e.g. {min_m: [-1, -1, 0], max_m: [3, 3, 2.5]} (ENU, m)
  geofence_margin_m: 0.5      # breach when outside a fence (config's or mission's) by more than this, m
  land_confirm_timeout_s: 5.0 # if PX4 does not confirm LAND within this, stop streaming, s

daemon:
  control_socket: /run/companion/control.sock   # Unix socket of the operator CLI
  socket_mode: "0660"         # its permission bits (octal string)
  socket_group: null          # group allowed besides the service user and root, e.g. companion
  max_request_bytes: 1048576  # larger control requests are refused, bytes
  state_dir: /var/lib/companion   # uploaded mission, last flight state
  log_dir: /var/log/companion     # flight logs go to LOG_DIR/flights/<time>-<mission>/
  log_flush_interval_s: 1.0   # flight log reaches the OS at least this often, s (<= 1)
  log_fsync: false            # also fsync each flush (protects against power loss; costs SD-card writes)
  shutdown_timeout_s: 30.0    # SIGTERM while airborne: wait this long for the landing, s
  timer_spin_ms: 1.5          # 100 Hz ticker wakes this early and yields to the deadline, ms

logging:
  level: info                 # debug | info | warning | error
  format: auto                # auto (console on a TTY, JSON lines otherwise) | console | json
