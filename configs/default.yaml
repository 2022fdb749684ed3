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

estimator:                    # the EKF of eq. 10 (companion.estimation): camera fixes + autopilot attitude
  disturbance_states: true    # 3 extra states: external acceleration (wind, model error), ENU m/s^2, cancelled by the laws
  process_noise:              # continuous white noise (square roots of the spectral densities)
    acceleration_m_s2_per_rt_hz: 0.1           # on each velocity axis, m/s^2/sqrt(Hz)
    euler_acceleration_rad_s2_per_rt_hz: 0.5   # on each attitude-rate state (autopilot vs eq. 2), rad/s^2/sqrt(Hz)
    disturbance_m_s2_per_rt_s: 0.05            # random walk of each disturbance state, m/s^2/sqrt(s)
  initial_sigma:              # standard deviations of the initial estimate, per axis
    position_m: 0.02
    velocity_m_s: 0.05
    attitude_deg: 1.0
    attitude_rate_rad_s: 0.05
    disturbance_m_s2: 0.5
  attitude_sigma_deg: 0.5     # autopilot attitude noise the filter assumes, deg (ATTITUDE carries no covariance)
  body_rate_sigma_rad_s: 0.01 # autopilot body-rate noise the filter assumes, rad/s
  gate_sigma: 3.5             # Mahalanobis gate, paper's sigma units: chi-square quantile of the same tail (17.8 for 3-D)
  history_s: 0.3              # oldest measurement still applied at its own time (then re-propagated), s (0-2]
  max_predict_step_s: 0.02    # longest single prediction step, s

logging:
  level: info                 # debug | info | warning | error
  format: auto                # auto (console on a TTY, JSON lines otherwise) | console | json
