# Hold (0, 0, 1) for 60 s on the paper's vehicle (DESIGN.md section 4).
name: hover
description: hold (0, 0, 1) m for 60 s; paper vehicle (m = 0.4 kg, T = 0.17 s, d = 0.35)
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: hover
  position_m: [0.0, 0.0, 1.0]
  duration_s: 60.0
settle_s: 5.0
