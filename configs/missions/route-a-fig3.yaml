# Route A of DESIGN.md section 4 with the paper's Fig. 3 settings: V = 0.2 m/s, n = 0.08 g.
# Format: companion/missions.py (version 1).
version: 1
name: route-a-fig3
description: "route A: (0,0) (2,0) (2,2) (0,2) (0,0) at 1 m; V = 0.2 m/s, n = 0.08 g (paper Fig. 3)"
frame: enu
altitude_m: 1.0
speed_m_s: 0.2              # V
max_normal_g: 0.08          # n_enable: kappa_lim = n g / V^2 = 19.6 1/m
max_normal_jerk_m_s3: 2.0   # j (README "Uplink fades")
accel_m_s2: 0.5
ramp_jerk_m_s3: 2.0         # S-curve ramps
hold_before_s: 3.0
hold_after_s: 3.0
yaw: fixed
yaw_deg: 0.0
points: [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0], [0.0, 0.0]]
geofence: {min_x_m: -0.5, max_x_m: 2.5, min_y_m: -0.5, max_y_m: 2.5, min_z_m: 0.2, max_z_m: 2.0}
