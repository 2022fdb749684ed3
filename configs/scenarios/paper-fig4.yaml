# Route A with the paper's Fig. 4 settings (DESIGN.md section 4): V = 0.4 m/s, n = 0.3 g, 0.5 m/s^2 ramps,
# holds 3 s; paper vehicle (m = 0.4 kg, attitude T = 0.17 s, d = 0.35).
name: paper-fig4
description: route A, V = 0.4 m/s, n = 0.3 g, 0.5 m/s^2 ramps; paper vehicle
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: route
  mission: route-a.yaml
settle_s: 1.0
