# Route A of DESIGN.md section 4 with the paper's Fig. 4 settings: a 2 m square at z = 1 m, yaw fixed 0.
# Format: companion/missions.py (version 1). Plan it: `companion plan configs/missions/route-a.yaml`.
version: 1
name: route-a
description: "route A: (0,0) (2,0) (2,2) (0,2) (0,0) at 1 m; V = 0.4 m/s, n = 0.3 g (paper Fig. 4)"
frame: enu                  # points are [east, north] m
altitude_m: 1.0
speed_m_s: 0.4              # V
max_normal_g: 0.3           # n_enable: kappa_lim = n g / V^2 = 18.4 1/m
# The corners' normal jerk and the ramps' tangential jerk are limited (without: 13.8 m/s^3 on each 90 deg
# corner, which model inversion turns into commands at the 35 deg tilt limit, and a 200 ms uplink fade
# holding one throws the vehicle metres off; README "Uplink fades"). n stays the bound on normal g.
max_normal_jerk_m_s3: 2.0   # j: the corners become clothoid pairs peaking at 1.12 m/s^2 (0.11 g)
accel_m_s2: 0.5             # tangential ramp 0 -> V at the start, V -> 0 at the end (absent or 0: step)
ramp_jerk_m_s3: 2.0         # the ramp's acceleration rises to 0.5 m/s^2 in 0.25 s (an S-curve)
hold_before_s: 3.0
hold_after_s: 3.0
yaw: fixed
yaw_deg: 0.0
points: [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0], [0.0, 0.0]]
geofence: {min_x_m: -0.5, max_x_m: 2.5, min_y_m: -0.5, max_y_m: 2.5, min_z_m: 0.2, max_z_m: 2.0}
