# paper-fig4 with the paper's 0 -> V step at the start (and V -> 0 at the end) instead of the ramps: the
# start transient dominates the max error (DESIGN.md section 2).
name: paper-fig4-step
description: route A, V = 0.4 m/s, n = 0.3 g, 0 -> V step; paper vehicle
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: route
  mission: route-a.yaml
  set: [accel_m_s2=0]
settle_s: 1.0
