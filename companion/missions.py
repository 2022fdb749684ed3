"""Mission files: a versioned YAML format (and QGroundControl ``.plan`` import) planned into a Route.

A mission file (``configs/missions/*.yaml``), version 1::

    version: 1                  # format version (required)
    name: route-a               # (required)
    description: ""
    frame: enu                  # enu: points are [east, north] m | ned: [north, east] m (converted to ENU)
    altitude_m: 1.0             # flight altitude above the local origin, m (up, in both frames)
    speed_m_s: 0.4              # V, target speed along the route, m/s (> 0)
    max_normal_g: 0.3           # n, the largest normal acceleration on turns, g (> 0)
    max_normal_jerk_m_s3: 5.0   # optional: the largest rate of change of the normal acceleration, m/s^3
    accel_m_s2: 0.5             # tangential ramp 0 -> V and V -> 0, m/s^2; absent or 0: the paper's step
    ramp_jerk_m_s3: 2.0         # optional: rate of rise and fall of the ramps' acceleration (S-curve), m/s^3
    hold_before_s: 3.0          # hold at the first point before moving, s
    hold_after_s: 3.0           # hold at the last point after stopping, s
    yaw: fixed                  # fixed (yaw_deg) | along_path (heading of the path)
    yaw_deg: 0.0                # fixed yaw, deg (ENU: from east, anticlockwise; NED: from north, clockwise)
    points: [[0, 0], [2, 0], [2, 2], [0, 2], [0, 0]]   # turning points, m (or qgc_plan, not both)
    qgc_plan: hall.plan         # QGroundControl plan whose NAV_WAYPOINT items are the points
    origin: {lat_deg: 47.39, lon_deg: 8.54, alt_m: 488.0}   # the local origin for qgc_plan (WGS-84)
    geofence: {min_x_m: -1, max_x_m: 3, min_y_m: -1, max_y_m: 3, min_z_m: 0.2, max_z_m: 2.5}  # optional

A ``.plan`` is read for its NAV_WAYPOINT items (MAV_CMD 16) only; their latitude and longitude are converted
to local ENU about ``origin`` with pymap3d, and their altitudes are ignored (a route is flat at
``altitude_m``). Files are validated strictly: an unknown key, a wrong type or an infeasible route raises
:class:`~companion.errors.MissionError` naming the key path, point or corner and what would fit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
import numpy.typing as npt
import pymap3d

from companion.config import NonNegative, Positive, Section, apply_override, decode, read_yaml
from companion.errors import ConfigError, MissionError
from companion.executive import Plan
from companion.frames import ned_to_enu, yaw_enu_to_ned
from companion.planning.route import Route, RouteParams, YawMode, plan_route

FloatArray = npt.NDArray[np.float64]

#: The mission format version this companion reads and writes.
MISSION_VERSION = 1
#: MAV_CMD_NAV_WAYPOINT.
MAV_CMD_NAV_WAYPOINT = 16


class Origin(Section, frozen=True):
    """The local frame's origin on the WGS-84 ellipsoid (for QGroundControl import)."""

    lat_deg: Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]
    lon_deg: Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]
    alt_m: float = 0.0


class Geofence(Section, frozen=True):
    """A box the route must stay in, m, in the mission's frame (NED: z is down)."""

    min_x_m: float
    max_x_m: float
    min_y_m: float
    max_y_m: float
    min_z_m: float
    max_z_m: float

    def __post_init__(self) -> None:
        for axis in "xyz":
            lo, hi = getattr(self, f"min_{axis}_m"), getattr(self, f"max_{axis}_m")
            if lo >= hi:
                raise ValueError(f"min_{axis}_m must be < max_{axis}_m, got {lo} >= {hi}")


class Mission(Section, frozen=True, kw_only=True):
    """A mission file (format version 1; see the module docstring for every key)."""

    version: int
    name: str
    description: str = ""
    frame: Literal["enu", "ned"] = "enu"
    altitude_m: float
    speed_m_s: Positive
    max_normal_g: Positive
    max_normal_jerk_m_s3: Positive | None = None
    accel_m_s2: NonNegative | None = None
    ramp_jerk_m_s3: Positive | None = None
    hold_before_s: NonNegative = 0.0
    hold_after_s: NonNegative = 0.0
    yaw: Literal["fixed", "along_path"] = "fixed"
    yaw_deg: float = 0.0
    points: list[tuple[float, float]] | None = None
    qgc_plan: str | None = None
    origin: Origin | None = None
    geofence: Geofence | None = None

    def __post_init__(self) -> None:
        if self.version != MISSION_VERSION:
            raise ValueError(f"unsupported mission version {self.version} (this companion reads version 1)")
        if (self.points is None) == (self.qgc_plan is None):
            raise ValueError("give exactly one of points and qgc_plan")

    def route_params(self) -> RouteParams:
        """Return the planner's parameters (yaw converted to ENU)."""
        yaw = math.radians(self.yaw_deg)
        if self.frame == "ned":
            yaw = float(yaw_enu_to_ned(yaw))  # the map pi/2 - yaw is its own inverse
        return RouteParams(
            speed_m_s=self.speed_m_s,
            max_normal_g=self.max_normal_g,
            altitude_m=self.altitude_m,
            max_normal_jerk_m_s3=self.max_normal_jerk_m_s3,
            accel_m_s2=self.accel_m_s2,
            ramp_jerk_m_s3=self.ramp_jerk_m_s3,
            hold_before_s=self.hold_before_s,
            hold_after_s=self.hold_after_s,
            yaw_mode=YawMode(self.yaw),
            yaw_rad=yaw,
        )


def parse_origin(text: str) -> Origin:
    """Return the origin written ``LAT,LON[,ALT]`` (degrees, degrees, metres); MissionError if malformed."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise MissionError(f"--origin {text!r}: expected LAT,LON[,ALT] in degrees and metres")
    data = {"lat_deg": values[0], "lon_deg": values[1], "alt_m": values[2] if len(values) == 3 else 0.0}
    try:
        return decode(data, Origin, source="--origin")
    except ConfigError as exc:
        raise MissionError(str(exc)) from None


def decode_mission(data: Any, source: str, overrides: Sequence[str] = ()) -> Mission:
    """Return the mission in ``data`` (parsed YAML) with ``key=value`` overrides; MissionError if invalid."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise MissionError(f"{source}: expected a mapping of mission keys at the top level")
    try:
        for assignment in overrides:
            apply_override(data, assignment)
        return decode(data, Mission, source=source)
    except ConfigError as exc:
        raise MissionError(str(exc)) from None


def load_mission(path: Path, overrides: Sequence[str] = ()) -> Mission:
    """Return the mission file at ``path`` validated (not yet planned); MissionError if unreadable/invalid."""
    try:
        data = read_yaml(path)
    except ConfigError as exc:
        raise MissionError(str(exc)) from None
    return decode_mission(data, str(path), overrides)


def read_qgc_plan(path: Path, origin: Origin) -> FloatArray:
    """Return the NAV_WAYPOINT items of a QGroundControl ``.plan`` as (N, 2) local ENU m about ``origin``."""
    try:
        plan = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MissionError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError(f"{path}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise MissionError(
            f"{path}: not a QGroundControl plan (invalid JSON: {exc.msg}, line {exc.lineno})"
        ) from None
    items = plan.get("mission", {}).get("items") if isinstance(plan, dict) else None
    if not isinstance(items, list):
        raise MissionError(f"{path}: not a QGroundControl plan (no mission.items list)")
    lat, lon = [], []
    for k, item in enumerate(items):
        where = f"{path}: mission.items[{k}]"
        if not isinstance(item, dict):
            raise MissionError(f"{where}: expected an object")
        if item.get("type") == "ComplexItem":
            raise MissionError(
                f"{where}: complex items ({item.get('complexItemType', 'survey')}) are not supported; "
                "convert them to waypoints in QGroundControl"
            )
        if item.get("command") != MAV_CMD_NAV_WAYPOINT:
            continue  # takeoff, land, speed changes...: the route is made of the waypoints alone
        params = item.get("params")
        if not isinstance(params, list) or len(params) < 7:
            raise MissionError(f"{where}: expected params of 7 numbers")
        try:
            la, lo = float(params[4]), float(params[5])
        except (TypeError, ValueError):
            raise MissionError(f"{where}: latitude/longitude must be numbers, got {params[4:6]}") from None
        if not (math.isfinite(la) and math.isfinite(lo) and abs(la) <= 90.0 and abs(lo) <= 180.0):
            raise MissionError(f"{where}: latitude/longitude out of range, got {la}, {lo}")
        lat.append(la)
        lon.append(lo)
    if not lat:
        raise MissionError(f"{path}: no NAV_WAYPOINT (MAV_CMD 16) items")
    e, n, _ = pymap3d.geodetic2enu(
        np.array(lat),
        np.array(lon),
        np.full(len(lat), origin.alt_m),
        origin.lat_deg,
        origin.lon_deg,
        origin.alt_m,
    )
    return np.stack([np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64)], axis=1)


def write_qgc_plan(path: Path, points_enu_m: npt.ArrayLike, origin: Origin, altitude_m: float) -> None:
    """Write ENU points (m) as a QGroundControl ``.plan`` of NAV_WAYPOINT items about ``origin``."""
    P = np.asarray(points_enu_m, dtype=np.float64)
    lat, lon, _ = pymap3d.enu2geodetic(
        P[:, 0], P[:, 1], np.zeros(len(P)), origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    items = [
        {
            "type": "SimpleItem",
            "autoContinue": True,
            "command": MAV_CMD_NAV_WAYPOINT,
            "doJumpId": k + 1,
            "frame": 3,  # MAV_FRAME_GLOBAL_RELATIVE_ALT
            "params": [0, 0, 0, None, float(la), float(lo), altitude_m],
        }
        for k, (la, lo) in enumerate(zip(np.atleast_1d(lat), np.atleast_1d(lon), strict=True))
    ]
    plan = {
        "fileType": "Plan",
        "groundStation": "companion",
        "version": 1,
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "mission": {
            "cruiseSpeed": 15,
            "firmwareType": 12,  # MAV_AUTOPILOT_PX4
            "hoverSpeed": 5,
            "items": items,
            "plannedHomePosition": [origin.lat_deg, origin.lon_deg, origin.alt_m],
            "vehicleType": 2,  # MAV_TYPE_QUADROTOR
            "version": 2,
        },
    }
    path.write_text(json.dumps(plan, indent=4) + "\n", encoding="utf-8")


def mission_points_enu(mission: Mission, base_dir: Path, origin: Origin | None = None) -> FloatArray:
    """Return the mission's turning points as (N, 2) local ENU m; ``origin`` overrides the mission's."""
    if mission.qgc_plan is not None:
        where = origin or mission.origin
        if where is None:
            raise MissionError(
                f"qgc_plan {mission.qgc_plan}: needs a local origin (origin: {{lat_deg, lon_deg, alt_m}} in "
                "the mission, or --origin LAT,LON,ALT)"
            )
        plan_path = Path(mission.qgc_plan)
        return read_qgc_plan(plan_path if plan_path.is_absolute() else base_dir / plan_path, where)
    assert mission.points is not None
    P = np.array(mission.points, dtype=np.float64).reshape(-1, 2)
    if mission.frame == "ned":
        P = ned_to_enu(np.column_stack([P, np.zeros(len(P))]))[:, :2]
    return P


def check_geofence(mission: Mission, points_enu_m: FloatArray) -> None:
    """Raise MissionError naming the first point (or the altitude) outside the mission's geofence box.

    Checking the points is enough for the path: each corner's curve is convex and turns less than pi, so it
    stays in the triangle of its tangent points and vertex, and the route in the convex hull of its points.
    """
    fence = mission.geofence
    if fence is None:
        return
    lo = np.array([fence.min_x_m, fence.min_y_m, fence.min_z_m])
    hi = np.array([fence.max_x_m, fence.max_y_m, fence.max_z_m])
    if mission.frame == "ned":
        lo, hi = ned_to_enu(lo), ned_to_enu(hi)
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    z = mission.altitude_m
    if not lo[2] <= z <= hi[2]:
        raise MissionError(
            f"altitude_m {z:g} is outside the geofence (altitude from {lo[2]:g} to {hi[2]:g} m)"
        )
    names = ("x", "y") if mission.frame == "enu" else ("east (y)", "north (x)")
    for i, p in enumerate(points_enu_m):
        for axis in (0, 1):
            if not lo[axis] <= p[axis] <= hi[axis]:
                raise MissionError(
                    f"points[{i}] ({p[0]:.4g}, {p[1]:.4g}) ENU is outside the geofence: {names[axis]} "
                    f"{p[axis]:.4g} m not in [{lo[axis]:g}, {hi[axis]:g}]"
                )


def plan_mission(mission: Mission, base_dir: Path, origin: Origin | None = None) -> Route:
    """Return the planned route of a validated mission; MissionError if infeasible or outside the fence."""
    points = mission_points_enu(mission, base_dir, origin)
    check_geofence(mission, points)
    return plan_route(points, mission.route_params())


def load_and_plan(
    path: Path, origin: Origin | None = None, overrides: Sequence[str] = ()
) -> tuple[Mission, Route]:
    """Return the mission file at ``path`` and its planned route; MissionError naming what is wrong."""
    mission = load_mission(path, overrides)
    try:
        route = plan_mission(mission, path.parent, origin)
    except MissionError as exc:
        raise MissionError(f"{path}: {exc}") from None
    return mission, route


def mission_plan(mission: Mission, route: Route) -> Plan:
    """Return the executive's plan of a planned mission (its geofence as ENU boxes)."""
    fence = mission.geofence
    lo = hi = None
    if fence is not None:
        lo = (fence.min_x_m, fence.min_y_m, fence.min_z_m)
        hi = (fence.max_x_m, fence.max_y_m, fence.max_z_m)
    return Plan(mission.name, route, lo, hi)
