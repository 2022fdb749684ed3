# Route A with the paper's Fig. 3 settings (DESIGN.md section 4): V = 0.2 m/s, n = 0.08 g, 0.5 m/s^2 ramps,
# holds 3 s; paper vehicle (m = 0.4 kg, attitude T = 0.17 s, d = 0.35).
name: paper-fig3
description: route A, V = 0.2 m/s, n = 0.08 g, 0.5 m/s^2 ramps; paper vehicle
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: route
  mission: route-a-fig3.yaml
settle_s: 1.0
