# paper-fig4 flown by a vehicle like PX4 v1.16 SITL's SIH quad (DESIGN.md section 4): m = 1.0 kg, hover thrust
# 0.49 (the controller's model says 0.5, PX4's MPC_THR_HOVER), linear drag 1 N/(m/s), attitude T = 0.085 s,
# d = 0.6 with a 50 ms pure delay.
name: px4-like
description: route A, V = 0.4 m/s, n = 0.3 g; PX4 SIH-like vehicle (1 kg, drag 1, T 0.085, d 0.6, 50 ms delay)
vehicle:
  mass_kg: 1.0
  hover_thrust: 0.49
  drag_n_per_m_s: 1.0
  attitude: {time_constant_s: [0.085, 0.085, 0.085], damping: [0.6, 0.6, 0.6], delay_s: 0.05}
reference:
  kind: route
  mission: route-a.yaml
set: [vehicle.hover_thrust=0.5]
settle_s: 1.0
