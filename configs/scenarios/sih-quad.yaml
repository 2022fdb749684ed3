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
