# A short hop for a quick try and for the end-to-end tests: 1.5 m east, one 90 deg turn, 0.5 m north.
version: 1
name: short-hop
description: "1.5 m east then 0.5 m north at 1 m; V = 0.4 m/s, n = 0.3 g, 0.5 m/s^2 ramps, 1 s holds"
frame: enu
altitude_m: 1.0
speed_m_s: 0.4
max_normal_g: 0.3
max_normal_jerk_m_s3: 2.0   # j (README "Uplink fades")
accel_m_s2: 0.5
ramp_jerk_m_s3: 2.0         # S-curve ramps
hold_before_s: 1.0
hold_after_s: 1.0
yaw: fixed
yaw_deg: 0.0
points: [[0.0, 0.0], [1.5, 0.0], [1.5, 0.5]]
geofence: {min_x_m: -0.5, max_x_m: 2.0, min_y_m: -0.5, max_y_m: 1.0, min_z_m: 0.2, max_z_m: 2.0}
