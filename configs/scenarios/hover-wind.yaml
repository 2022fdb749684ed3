# The hover scenario under a constant 0.5 m/s^2 push along x (the estimator's disturbance-state test).
name: hover-wind
description: hold (0, 0, 1) m for 60 s under a constant 0.5 m/s^2 push along x; paper vehicle
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: hover
  position_m: [0.0, 0.0, 1.0]
  duration_s: 60.0
wind:
  mean_m_s2: [0.5, 0.0, 0.0]
settle_s: 20.0
