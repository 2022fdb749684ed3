# companion against real PX4 SITL v1.16 with the SIH quad (airframe 10040 sihsim_quadx): see README
# "Running against PX4 SITL". Start PX4 with `make px4_sitl sihsim_quadx`; it listens on 127.0.0.1:14580 and
# sends its onboard (API) link to 14540, and SIH's ground truth (HIL_STATE_QUATERNION) to 19410.
# The same file flies `companion vehicle-sim --scenario sih-quad`, which stands in for it on the same ports.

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
    enabled: true             # the synthetic camera renders the marker from SIH's truth
    listen: udpin:127.0.0.1:19410
    rate_hz: 100.0            # SIH sends 25 Hz until asked (SET_MESSAGE_INTERVAL from this socket)
    origin: {latitude_deg: 47.397742, longitude_deg: 8.545594, altitude_m: 489.4}   # SIH_LOC_* defaults

camera:
  source: synthetic           # rendered from SIH's truth and found by the real detector
  fps: 20.0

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
