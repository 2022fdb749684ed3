# A raw 1 m step in x and z from a hover at (0, 0, 1): the reference jumps, v/a/jerk stay zero.
name: step
description: 1 m step in x and z at t = 1 s; paper vehicle
vehicle:
  mass_kg: 0.4
  attitude: {time_constant_s: [0.17, 0.17, 0.17], damping: [0.35, 0.35, 0.35], delay_s: 0.0}
reference:
  kind: step
  start_m: [0.0, 0.0, 1.0]
  end_m: [1.0, 0.0, 2.0]
  step_at_s: 1.0
  duration_s: 10.0
settle_s: 0.5
