# An identification flight for `companion identify`: a zig-zag with sharp corners and step ramps, so that the
# attitude commands move several degrees above 0.5 Hz (the smooth shipped routes do not excite the attitude
# loop enough to fit it: README "Identifying your vehicle"). Not for fault tests: its corners take the
# commands near the tilt limit, where a held command (an uplink fade) throws the vehicle off.
version: 1
name: identify
description: "zig-zag 2 x 1.5 m at 1 m; V = 0.5 m/s, n = 0.4 g, no jerk limits, step ramps"
frame: enu
altitude_m: 1.0
speed_m_s: 0.5
max_normal_g: 0.4
hold_before_s: 2.0
hold_after_s: 2.0
yaw: fixed
yaw_deg: 0.0
points: [[0.0, 0.0], [2.0, 0.0], [0.0, 0.5], [2.0, 1.0], [0.0, 1.5], [2.0, 1.5], [0.0, 0.0]]
geofence: {min_x_m: -0.5, max_x_m: 2.5, min_y_m: -0.5, max_y_m: 2.0, min_z_m: 0.2, max_z_m: 2.0}
