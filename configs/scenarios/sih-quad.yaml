# Hold (0, 0, 1) for 60 s on a vehicle like PX4 v1.16 SITL's SIH quad (airframe 10040, DESIGN.md section 3).
name: sih-quad
description: hold (0, 0, 1) m for 60 s; PX4 SIH quad (m = 1.0 kg, hover 0.49, drag 1 N/(m/s), T = 0.085 s, d = 0.6, 50 ms delay)
vehicle:
  mass_kg: 1.0
  hover_thrust: 0.49
  drag_n_per_m_s: 1.0
  attitude: {time_constant_s: [0.085, 0.085, 0.085], damping: [0.6, 0.6, 0.6], delay_s: 0.05}
reference:
  kind: hover
  position_m: [0.0, 0.0, 1.0]
  duration_s: 60.0
settle_s: 5.0
sensors:
  attitude:
    # EKF2's tilt error on SIH (its IMU noise 0.5 / 1.7 m/s^2, no bias): ATTITUDE minus SIH's truth over four
    # real PX4 v1.16 flights of route A and the identify zig-zag had std 0.70-1.29 deg roll, 0.42-0.71 pitch,
    # falling to 1/e in 1.6-4.0 s (README "Running against PX4 SITL").
    estimate_error_deg: [0.9, 0.55]
    estimate_error_correlation_s: 3.0
