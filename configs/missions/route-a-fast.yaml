# Route A of DESIGN.md section 4 flown fast (scenario `fast`): V = 1.0 m/s, n = 0.5 g, 0.5 m/s^2 ramps.
# Format: companion/missions.py (version 1). The mission file of `python -m bench --only px4` at V = 1.0.
version: 1
name: route-a-fast
description: "route A: (0,0) (2,0) (2,2) (0,2) (0,0) at 1 m; V = 1.0 m/s, n = 0.5 g"
frame: enu                  # points are [east, north] m
altitude_m: 1.0
speed_m_s: 1.0              # V
max_normal_g: 0.5           # n: kappa_lim = n g / V^2 = 4.9 1/m
accel_m_s2: 0.5             # tangential ramp 0 -> V at the start, V -> 0 at the end
hold_before_s: 3.0
hold_after_s: 3.0
yaw: fixed
yaw_deg: 0.0
points: [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0], [0.0, 0.0]]
geofence: {min_x_m: -0.5, max_x_m: 2.5, min_y_m: -0.5, max_y_m: 2.5, min_z_m: 0.2, max_z_m: 2.0}
