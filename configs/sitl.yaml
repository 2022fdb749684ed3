# companion against real PX4 SITL v1.16 with the SIH quad (airframe 10040 sihsim_quadx): see README
# "Running against PX4 SITL". Start PX4 with `make px4_sitl sihsim_quadx`; it listens on 127.0.0.1:14580 and
# sends its onboard (API) link to 14540, and SIH's ground truth (HIL_STATE_QUATERNION) to 19410.
# The same file flies `companion vehicle-sim --scenario sih-quad`, which stands in for it on the same ports.
# The camera is a process of its own:
#   companion camera-sim --config configs/sitl.yaml --truth udpin:127.0.0.1:19410 --truth-rate 100 \
#       --forward-truth udpout:127.0.0.1:19411

vehicle:                      # SIH quad as measured on v1.16 (DESIGN.md section 3)
  mass_kg: 1.0                # SIH_MASS
  hover_thrust: 0.49          # true hover of SIH's linear thrust (MPC_THR_HOVER says 0.5)
  drag_n_per_m_s: 1.0         # SIH_KDV
  attitude:                   # +-5 deg steps in offboard: eq. 2 fit plus a pure delay
    time_constant_s: [0.085, 0.085, 0.085]
    damping: [0.6, 0.6, 0.6]
    delay_s: 0.05

link:
  backend: pymavlink
  connection: udpin:127.0.0.1:14540   # PX4 SITL's offboard link (mavlink instance on 14580, remote 14540)
  target_system: 1
  target_component: 1
  attitude_message: ATTITUDE
  attitude_rate_hz: 50.0
  setpoint_timeout_s: 0.3
  stall_action: land
  vision:
    enabled: false            # true + EKF2_EV_CTRL = 15 to feed the camera fix to EKF2
  truth:
    enabled: true             # SIH's truth for the flight log's figures, relayed by companion camera-sim (which owns 19410)
    listen: udpin:127.0.0.1:19411
    rate_hz: 25.0             # a relay: the camera process asks SIH for 100 Hz on 19410
    origin: {latitude_deg: 47.397743225097656, longitude_deg: 8.545594215393066, altitude_m: 489.4}   # SIH_LOC_* as SIH's float32 holds them

camera:
  source: ipc                 # frames from companion camera-sim (rendered from SIH's truth); the real detector finds the marker
  socket: /tmp/companion-sitl/camera.sock
  fps: 20.0

estimator:
  process_noise:
    # PX4's own attitude estimate (EKF2, which the filter fuses as the autopilot attitude) wanders from the truth
    # by 0.4-1.3 deg over 1.6-4 s on SIH; the disturbance states must follow the acceleration that tilt error
    # makes (0.1-0.2 m/s^2). Route A on real PX4: RMS 40-61 mm at the default 0.05, 16-21 mm at 0.6 (hover
    # 7-9 mm), 16-22 mm but hover 10-17 mm and one take-off lost at 1.0 (README "Running against PX4 SITL").
    disturbance_m_s2_per_rt_s: 0.6
  tilt_bias:
    # Measure that tilt error itself, as PX4's attitude less the camera's marker attitude, and point the
    # model's thrust where the vehicle really points (README "State estimation").
    enabled: true

control:
  law: full_order             # the model above carries PX4's 50 ms attitude delay: the law predicts across it

executive:
  engage: auto                # SITL needs no pilot: arm, OFFBOARD, take off
  geofence: {min_m: [-3.0, -3.0, -0.5], max_m: [5.0, 5.0, 3.0]}

daemon:
  clock: vehicle              # SIH's lockstep clock drifts from wall time (0.86-1.05x): follow time_boot_ms
  control_socket: /tmp/companion-sitl/control.sock
  state_dir: /tmp/companion-sitl/state
  log_dir: ./flights-sitl
