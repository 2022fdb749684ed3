# Route A flown fast (DESIGN.md section 4): V = 1.0 m/s, n = 0.5 g, 0.5 m/s^2 ramps; paper vehicle.
name: fast
description: route A, V = 1.0 m/s, n = 0.5 g, 0.5 m/s^2 ramps; paper vehicle
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: route
  mission: route-a.yaml
  set: [speed_m_s=1.0, max_normal_g=0.5, max_normal_jerk_m_s3=3.0, ramp_jerk_m_s3=2.0]
settle_s: 1.0
