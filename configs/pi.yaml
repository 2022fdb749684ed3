# companion on the vehicle: a Raspberry Pi beside a Pixhawk running PX4 (systemd/install.sh installs this as
# /etc/companion/companion.yaml). The values marked MEASURE must come from your vehicle and lab.

vehicle:
  mass_kg: 0.4                # MEASURE: take-off mass with battery, kg
  hover_thrust: 0.5           # PX4's MPC_THR_HOVER as a start; refined online by the hover-thrust estimator
  drag_n_per_m_s: 0.0
  attitude:                   # MEASURE with small attitude steps in offboard (DESIGN.md section 3 shows how)
    time_constant_s: [0.17, 0.17, 0.17]
    damping: [0.35, 0.35, 0.35]
    delay_s: 0.03

camera:
  source: v4l2                # USB camera; picamera2 for the Pi CSI camera (Debian's python3-picamera2)
  device: /dev/video0
  width_px: 640
  height_px: 480
  fps: 30.0
  exposure: 50                # short exposure against motion blur (V4L2 units of 100 us); null = auto
  calibration_file: /etc/companion/camera.yaml   # `companion calibrate` writes it

vision:
  dictionary: DICT_4X4_50
  refinement: edge
  geometry: external          # the paper's set-up: a fixed camera watching the marker on the vehicle
  external:
    camera_position_m: [1.0, 1.0, 4.0]           # MEASURE: camera centre in the lab's ENU frame, m
    camera_quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]  # MEASURE: looking straight down, image top = north
    markers:
      - {id: 0, size_m: 0.1, position_m: [0.0, 0.0, 0.05], quaternion_wxyz: [1.0, 0.0, 0.0, 0.0]}

link:
  connection: /dev/serial0:921600   # Pixhawk TELEM2 on the Pi's UART (PX4: MAV_1_CONFIG = TELEM 2, onboard mode)
  vision:
    enabled: true             # forward the camera fix as VISION_POSITION_ESTIMATE so PX4's own failsafes have a position

executive:
  engage: pilot               # the pilot switches to OFFBOARD (setpoints already stream); never auto-arms
  failsafe_action: land
  geofence: {min_m: [-0.5, -0.5, 0.0], max_m: [3.0, 3.0, 2.5]}   # MEASURE: your flight area

daemon:
  control_socket: /run/companion/control.sock
  socket_group: companion
  state_dir: /var/lib/companion
  log_dir: /var/log/companion
