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

camera:                       # where frames come from (companion.vision.camera)
  source: ipc                 # ipc (frames streamed by a camera process on `socket`: companion camera-sim, or your own) | v4l2 | gstreamer | file | folder | picamera2
  device: "0"                 # v4l2: index or /dev/videoN; gstreamer: pipeline ending in appsink; file: video path; folder: directory or glob of images
  socket: /run/companion/camera.sock   # ipc: the camera process's Unix socket (protocol: companion/vision/ipc.py)
  width_px: 640               # requested (and calibrated) image width, px; a V4L2 device that delivers another size is refused
  height_px: 480              # image height, px
  fps: 30.0                   # requested frame rate, Hz (the synthetic camera renders at this rate)
  exposure: null              # null: the driver's auto exposure; a number: manual exposure in driver units (V4L2: 100 us; picamera2: us)
  latency_s: 0.0              # subtracted from the time a frame is handed over to give its capture time t_s, s
  calibration_file: null      # OpenCV calibration YAML (`companion calibrate` writes one); null: use `intrinsics` below
  intrinsics:                 # pinhole intrinsics when there is no calibration file (and for the synthetic camera)
    fx_px: 600.0              # focal length, px
    fy_px: 600.0
    cx_px: 319.5              # principal point, px (pixel centres at integers: 319.5 is the centre of 640)
    cy_px: 239.5
    distortion: [0.0, 0.0, 0.0, 0.0, 0.0]   # OpenCV (k1, k2, p1, p2[, k3[, k4, k5, k6]])
  synthetic:                  # the simulator's camera (companion camera-sim renders with these); levels are fractions of full scale
    noise_sigma: 1.0          # Gaussian pixel noise, grey levels (0-255)
    blur_sigma_px: 0.0        # Gaussian blur, px (lens + motion); 0 = none
    background: 0.45          # background reflectance
    black: 0.06               # reflectance of the printed black
    white: 0.85               # reflectance of the printed white
    illumination_gradient: 0.0  # lighting change across the image width, fraction of the mean
    clutter: 0                # random shapes drawn behind the markers (contours the detector must reject)
    supersample: 4            # anti-aliasing: planes are drawn at least this many times finer (small ones up to 16), then area-averaged
    seed: 0                   # noise and clutter seed
  faults:                     # camera fault injection (testing only; companion/vision/faults.py)
    relative_to: route        # route: windows count from the start of each flight's route | start: from the first frame
    windows: []               # e.g. [{kind: dropout, start_s: 3.0, duration_s: 2.0}]; a window's keys:
                              #   kind: freeze (the last image again, new timestamps) | dropout (no frames) |
                              #         false_marker (a marker drawn into the image) | half_out_of_view (the image border cuts the marker; synthetic source)
                              #   start_s, duration_s: when, s; false_marker only: marker_id (default 7; the layout's own id = a decoy twin),
                              #   position_px [u, v] (default [80, 80]) and size_px (default 40) of the drawn marker

vision:                       # marker detection and pose (companion.vision)
  dictionary: DICT_4X4_50     # cv2.aruco dictionary: DICT_{4X4,5X5,6X6,7X7}_{50,100,250,1000}, DICT_ARUCO_ORIGINAL, DICT_ARUCO_MIP_36h12, DICT_APRILTAG_{16h5,25h9,36h10,36h11}
  refinement: edge            # corner refinement: edge (line fits to the marker's edges; no range bias) | subpix | contour | apriltag (cv2's) | none
  geometry: external          # external: a fixed camera watches markers on the vehicle (the paper) | onboard: a camera on the vehicle sees a marker map
  external:                   # camera pose in the world; markers on the body (frames: companion.vision.geometry)
    camera_position_m: [1.0, 1.0, 4.0]           # camera centre, ENU world, m
    camera_quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]  # optical frame (x right, y down, z forward) to ENU; [0, 1, 0, 0] looks straight down, image top = north
    markers:                  # one entry per marker: id, black-square side, pose in body FLU (position = offset from the centre of mass)
      - {id: 0, size_m: 0.1, position_m: [0.0, 0.0, 0.05], quaternion_wxyz: [1.0, 0.0, 0.0, 0.0]}   # on top, face up, printed top towards body +y (left)
  onboard:                    # camera pose in the body; marker map in the world
    camera_position_m: [0.0, 0.0, -0.05]         # camera centre, FLU body relative to the centre of mass, m
    camera_quaternion_wxyz: [0.0, 0.7071067811865476, -0.7071067811865476, 0.0]  # optical frame to FLU; this one looks down, image top = nose
    markers:                  # the map: id, side, pose in ENU world (marker frame: x right, y up as printed, z out of the face)
      - {id: 0, size_m: 0.1, position_m: [0.0, 0.0, 0.0], quaternion_wxyz: [1.0, 0.0, 0.0, 0.0]}    # on the floor, face up, printed top towards north
  detector:                   # cv2.aruco.DetectorParameters (tuned for speed at 640x480)
    adaptive_thresh_win_size_min: 5    # adaptive threshold windows, px: min, max, step (cv2 default 3, 23, 10)
    adaptive_thresh_win_size_max: 15
    adaptive_thresh_win_size_step: 10
    min_marker_perimeter_rate: 0.08    # smallest marker perimeter / larger image side (0.08 at 640 px: 13 px sides)
    perspective_remove_pixel_per_cell: 8  # px per cell when reading bits (cv2 default 4 misreads small blurred markers)
    border_margin_px: 3.0              # markers with a corner closer than this to the image edge are refused (may be cut off), px
  pose:                       # IPPE ambiguity and the measurement covariance
    ambiguity_ratio: 3.0      # an IPPE solution stays a candidate while its reprojection RMS <= ratio x best + slack;
    ambiguity_slack_px: 0.5   #   among candidates the one nearest the predicted attitude wins
    corner_sigma_px: 0.1      # corner noise floor, px: the covariance uses max(this, the fit's residual sigma)
    covariance_inflation: 1.5 # multiplies the standard deviations (calibration and model errors the fit cannot see)
    min_sigma_m: 0.001        # floor on each axis' standard deviation, m
  refuse_frozen_frames: true  # refuse a new frame with exactly the previous frame's pixels (a frozen driver); false for a noiseless synthetic camera

estimator:                    # the EKF of eq. 10 (companion.estimation): camera fixes + autopilot attitude
  disturbance_states: true    # 3 extra states: external acceleration (wind, model error), ENU m/s^2, cancelled by the laws
  process_noise:              # continuous white noise (square roots of the spectral densities)
    acceleration_m_s2_per_rt_hz: 0.1           # on each velocity axis, m/s^2/sqrt(Hz)
    euler_acceleration_rad_s2_per_rt_hz: 0.5   # on each attitude-rate state (autopilot vs eq. 2), rad/s^2/sqrt(Hz)
    disturbance_m_s2_per_rt_s: 0.05            # random walk of each disturbance state, m/s^2/sqrt(s)
  uncontrolled_process_noise: # instead, while the pilot or PX4 flies (not OFFBOARD): the filter's input is a guess
    acceleration_m_s2_per_rt_hz: 2.0           # m/s^2/sqrt(Hz): the camera fixes then carry the velocity
    euler_acceleration_rad_s2_per_rt_hz: 5.0   # rad/s^2/sqrt(Hz): the autopilot's attitude carries the angles
  initial_sigma:              # standard deviations of the initial estimate, per axis
    position_m: 0.02
    velocity_m_s: 0.05
    attitude_deg: 1.0
    attitude_rate_rad_s: 0.05
    disturbance_m_s2: 0.5
  attitude_sigma_deg: 0.5     # autopilot attitude noise the filter assumes, deg (ATTITUDE carries no covariance)
  body_rate_sigma_rad_s: 0.01 # autopilot body-rate noise the filter assumes, rad/s
  gate_sigma: 3.5             # Mahalanobis gate, paper's sigma units: chi-square quantile of the same tail (17.8 for 3-D)
  attitude_reset_after: 3     # after this many attitude samples in a row refused by the gate, fuse the next ungated with the
                              #   attitude covariance opened (setpoints lost on the link make the model lose the vehicle); 0: never
  position_reset_after: 5     # after this many camera fixes in a row refused by the gate that agree on a constant-velocity line,
                              #   restart position and velocity from that line (the prediction missed real motion); 0: never
  coast:                      # a pause of the camera fixes (a dropout): fly on the disturbance's recent mean, not its last value
    after_s: 0.25             # once no fix has been accepted for this long, s (0: never)
    average_s: 1.0            # the mean over the fixes of this long before the pause, s
    sigma_m_s2: 0.05          # fused as a prior with this standard deviation per axis, m/s^2
  tilt_bias:                  # the autopilot's roll/pitch less the camera's (marker pose): where the thrust really points
    enabled: false            # in the air: PX4 flies its own attitude estimate, which stands off the truth (SIH: ~1 deg); on in configs/sitl.yaml
    wander_sigma_deg: 1.0     # spread of that error per axis, deg (0-30] ...
    wander_correlation_s: 3.0 # ... and its 1/e time, s
    camera_sigma_deg: 0.4     # noise of the marker pose's roll and pitch per frame, deg (0-30], while pose_sigma_scale is 0
    pose_sigma_scale: 0.0     # > 0: each frame's noise is this x the pose fit's rotation sigma (configs/sitl.yaml's images: 0.04); [0-10]
    min_camera_sigma_deg: 0.05  # ... but never below this, deg (0-30]
    timing_sigma_ms: 0.0      # capture-time uncertainty: adds the attitude rate x this to the noise, ms [0-500]
    gate_sigma: 4.0           # a measurement this many sigma off is refused (ten in a row that agree restart it)
    max_deg: 5.0              # a measured bias beyond this is refused outright (a wrong pose), deg (0-30]
  zero_velocity_sigma_m_s: 0.05  # zero-velocity update while PX4 reports the vehicle landed and we are not taking off, m/s; 0: off
  history_s: 0.3              # oldest measurement still applied at its own time (then re-propagated), s (0-2]
  max_predict_step_s: 0.02    # longest single prediction step, s

control:
  law: full_order             # full_order (4th-order deviation equation through eq. 2) | paper (eq. 3-9)
  rate_hz: 100.0              # controller and setpoint rate, Hz (10-500)
  tick_on_fix: true           # an extra tick the moment a camera fix arrives (used at once, not up to a period later); the grid stays
  paper:                      # eq. 3-4 gains per axis [x, y, z], 1/s; unstable on T = 0.17 s above alpha+k = 4.1
    k: [4.0, 4.0, 4.0]
    alpha: [4.0, 4.0, 4.0]
  full_order:
    horizontal_poles_rad_s: [5.0, 5.0, 5.0, 5.0]  # k1..k4: roots of the 4th-order horizontal deviation eq.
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
    min_height_m: 0.5                # learn only this far above the take-off point, m (PX4 waits for 1 m; on the ground the legs carry the weight)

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
  max_position_sigma_m: 0.15  # the estimate is unfit to fly on beyond this position sigma (largest axis), m
  max_consecutive_rejections: 10   # ... or after this many camera fixes in a row refused by the gate
  max_attitude_age_s: 0.5     # ... or when the newest autopilot attitude fused is older than this (stale telemetry), s
  sigma_grace_s: 0.3          # the position sigma must stay above max_position_sigma_m this long before it counts, s
  lift_off_height_m: 0.1      # taking off, the vehicle counts as in the air (tilt commanded, disturbance restarted) this far above its ground, m
  starved_skipped_fraction: 0.75 # CPU starvation failsafe: over the last ~2 s more than this fraction of ticks skipped ...
  starved_late_p90_s: 0.03    # ... or the ticks' lateness p90 above this, s
  geofence: null              # optional box, e.g. {min_m: [-1, -1, 0], max_m: [3, 3, 2.5]} (ENU, m)
  geofence_margin_m: 0.5      # breach when outside a fence (config's or mission's) by more than this, m
  land_confirm_timeout_s: 5.0 # if PX4 does not confirm LAND within this, stop streaming, s

link:                         # the MAVLink link to PX4 (PX4's NED/FRD exists only on this wire)
  backend: pymavlink          # pymavlink (sans-IO codec, default) | mavsdk (optional extra: pip install 'companion[mavsdk]')
  connection: udpin:0.0.0.0:14540   # udpin:HOST:PORT (answer the first peer) | udpout:HOST:PORT | /dev/serial0:921600
  system_id: 1                # our MAVLink system id (PX4 convention: the autopilot's own, 1)
  component_id: 191           # our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)
  target_system: 1            # the autopilot's system id (0: take it from its first heartbeat)
  target_component: 1         # the autopilot's component id (1 = MAV_COMP_ID_AUTOPILOT1)
  heartbeat_hz: 1.0           # companion HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) rate, Hz
  link_timeout_s: 3.0         # nothing from the autopilot (no heartbeat, no telemetry) for this long -> link lost, s
  command_timeout_s: 0.5      # COMMAND_LONG: wait this long for COMMAND_ACK before re-sending, s
  command_retries: 3          # COMMAND_LONG: re-sends before giving up (result TIMEOUT)
  attitude_message: ATTITUDE  # ATTITUDE | ATTITUDE_QUATERNION: which stream feeds the estimator
  attitude_rate_hz: 50.0      # requested with MAV_CMD_SET_MESSAGE_INTERVAL on connect, Hz (0: leave PX4's rate)
  imu_rate_hz: 50.0           # HIGHRES_IMU rate requested on connect, Hz (0: leave PX4's rate)
  setpoint_timeout_s: 0.3     # watchdog: no setpoint from the controller for this long in OFFBOARD -> stall_action, s (0: off)
  stall_action: land          # land: command AUTO.LAND (and stop MAVSDK's re-sending) | none: rely on PX4's COM_OF_LOSS_T
  stop_streams:               # PX4 onboard streams the daemon never reads: stopped on connect (SET_MESSAGE_INTERVAL -1); [] keeps PX4's
    - ATTITUDE_QUATERNION     #   (never the attitude_message in use; ATTITUDE, HIGHRES_IMU, HEARTBEAT, EXTENDED_SYS_STATE, SYS_STATUS, TIMESYNC cannot be listed)
    - LOCAL_POSITION_NED
    - ODOMETRY
    - GLOBAL_POSITION_INT
    - ALTITUDE
    - ATTITUDE_TARGET
    - POSITION_TARGET_LOCAL_NED
    - POSITION_TARGET_GLOBAL_INT
    - NAV_CONTROLLER_OUTPUT
    - RC_CHANNELS
    - SERVO_OUTPUT_RAW
    - VFR_HUD
    - WIND_COV
    - DISTANCE_SENSOR
    - OPTICAL_FLOW_RAD
    - GIMBAL_DEVICE_SET_ATTITUDE
    - ORBIT_EXECUTION_STATUS
    - RAW_RPM
    - DEBUG
    - DEBUG_VECT
    - DEBUG_FLOAT_ARRAY
    - NAMED_VALUE_FLOAT
  signing:                    # MAVLink 2 message signing: sign outgoing, refuse unsigned incoming
    key_file: ""              # file holding the 32-byte key (raw or 64 hex chars), mode 600; empty: signing off
    link_id: 0                # signing link id (0-255)
    require: true             # refuse the autopilot's unsigned messages; false: accept them (PX4 v1.16 does not sign)
  vision:                     # forward camera fixes so PX4's own failsafes have a position (set EKF2_EV_CTRL)
    enabled: false
    message: vision_position_estimate   # vision_position_estimate | odometry (NED, time in us of the daemon clock)
  truth:                      # simulator ground truth: HIL_STATE_QUATERNION on PX4 SIH's display link
    enabled: false
    listen: udpin:127.0.0.1:19410       # where SIH (and companion vehicle-sim) send it
    rate_hz: 25.0             # SIH sends 25 Hz; another value is requested with SET_MESSAGE_INTERVAL (SITL: up to ~100 Hz)
    origin:                   # SIH's local-frame origin (SIH_LOC_LAT0, SIH_LOC_LON0, SIH_LOC_H0)
      latitude_deg: 47.397743225097656   # SIH_LOC_LAT0 as SIH holds it (float32 of 47.397742): the vehicle at rest reads 0, 0
      longitude_deg: 8.545594215393066   # SIH_LOC_LON0 (float32 of 8.545594)
      altitude_m: 489.4
  faults:                     # fault injection on the link's transport (testing only; pymavlink backend; companion/link/faults.py)
    enabled: false            # false: no effect at all
    seed: 0                   # seed of the fault draws (rx uses seed, tx seed + 1)
    direction: both           # both | rx (autopilot -> companion) | tx (companion -> autopilot)
    loss: 0.0                 # probability that a packet is lost
    burst_per_s: 0.0          # loss bursts start at this mean rate, 1/s (Poisson) ...
    burst_ms: 200.0           # ... and lose every packet for this long, ms
    burst_regular: false      # true: bursts start exactly every 1 / burst_per_s s instead (start to start)
    delay_ms: 0.0             # every packet is delayed by delay_ms plus a uniform random 0..jitter_ms, ms
    jitter_ms: 0.0
    duplicate: 0.0            # probability that a packet is delivered twice
    reorder: 0.0              # probability that a packet is held back and delivered after the next one
    corrupt: 0.0              # probability that a packet has corrupt_bytes random bytes changed
    corrupt_bytes: 1

daemon:
  control_socket: /run/companion/control.sock   # Unix socket of the operator CLI
  socket_mode: "0660"         # its permission bits (octal string)
  socket_group: null          # group allowed besides the service user and root, e.g. companion
  max_request_bytes: 1048576  # larger control requests are refused, bytes
  state_dir: /var/lib/companion   # uploaded mission, last flight state
  log_dir: /var/log/companion     # flight logs go to LOG_DIR/flights/<time>-<mission>/
  log_flush_interval_s: 1.0   # flight log reaches the OS at least this often, s (<= 1)
  log_fsync: false            # also fsync each flush (protects against power loss; costs SD-card writes)
  log_queue_rows: 6000        # flight-log rows waiting for a slow disk at most (60 s at 100 Hz); beyond, rows are dropped and counted (events never)
  shutdown_timeout_s: 30.0    # SIGTERM while airborne: wait this long for the landing, s
  timer_spin_ms: 1.5          # 100 Hz ticker wakes this early and yields to the deadline, ms
  gil_switch_interval_ms: 0.5 # Python's GIL switch interval (default 5 ms would let the camera threads delay a tick), ms
  clock: local                # local (monotonic wall time) | vehicle (follow ATTITUDE.time_boot_ms: PX4 SITL's lockstep clock drifts from wall time; pymavlink backend)
  faults:                     # fault injection in the daemon (testing only)
    log_write_delay_ms: 0.0   # every flight-log file write sleeps this long (a slow SD card), ms

logging:
  level: info                 # debug | info | warning | error
  format: auto                # auto (console on a TTY, JSON lines otherwise) | console | json
