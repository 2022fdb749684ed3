# paper-fig4 plus a constant 0.5 m/s^2 horizontal push along +x (DESIGN.md section 4).
name: wind
description: route A, V = 0.4 m/s, n = 0.3 g, constant 0.5 m/s^2 push along +x; paper vehicle
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: route
  mission: route-a.yaml
wind:
  mean_m_s2: [0.5, 0.0, 0.0]
settle_s: 1.0
