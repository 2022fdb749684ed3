"""Mission files, QGroundControl import, the ``plan`` and ``mission`` commands and route scenarios."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from companion.errors import MissionError
from companion.missions import (
    Origin,
    load_and_plan,
    load_mission,
    parse_origin,
    read_qgc_plan,
    write_qgc_plan,
)
from companion.planning.route import Route, YawMode
from companion.sim.lockstep import run_lockstep, scenario_config
from companion.sim.scenarios import RouteSpec, Scenario, available_scenarios, load_scenario

ROOT = Path(__file__).resolve().parents[1]
ROUTE_A = ROOT / "configs" / "missions" / "route-a.yaml"
ZURICH = Origin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)

MINIMAL = """\
version: 1
name: t
altitude_m: 1.0
speed_m_s: 0.4
max_normal_g: 0.3
"""


def write(tmp_path: Path, text: str, name: str = "m.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=120
    )


# --- the file format --------------------------------------------------------------------------------


def test_that_route_a_plans_as_design_section_4_says() -> None:
    mission, route = load_and_plan(ROUTE_A)
    assert mission.name == "route-a"
    np.testing.assert_array_equal(route.points_m, [[0, 0], [2, 0], [2, 2], [0, 2], [0, 0]])
    p = route.params
    assert (p.speed_m_s, p.max_normal_g, p.accel_m_s2, p.altitude_m) == (0.4, 0.3, 0.5, 1.0)
    assert (p.hold_before_s, p.hold_after_s, p.yaw_mode, p.yaw_rad) == (3.0, 3.0, YawMode.FIXED, 0.0)
    assert len(route.corners) == 3


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("points: [[0, 0], [1, 0]]\nspeed: 3\n", "speed: unknown key"),
        ("points: [[0, 0], [1, 0]]\nhold_before_s: -1\n", "hold_before_s: expected float >= 0.0, got -1"),
        ("points: [[0, 0], [1, 0]]\nyaw: sideways\n", "yaw: invalid enum value 'sideways'"),
        ("points: [[0, 0], [1, 0, 2]]\n", "points[1]"),
        ("points: [[0, 0], [1, .nan]]\n", "points[1][1]: must be a finite number, got nan"),
        ("", "give exactly one of points and qgc_plan"),
        ("points: [[0, 0], [1, 0]]\nqgc_plan: a.plan\n", "give exactly one of points and qgc_plan"),
        ("points: [[0, 0], [0, 0]]\n", "points[1] (0, 0) repeats points[0]"),
        ("points: [[0, 0]]\n", "at least 2 points, got 1"),
    ],
)
def test_that_a_bad_mission_file_is_refused_naming_the_key(tmp_path: Path, extra: str, message: str) -> None:
    path = write(tmp_path, MINIMAL + extra)
    with pytest.raises(MissionError) as exc:
        load_and_plan(path)
    assert message in str(exc.value) and str(path) in str(exc.value)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("speed_m_s", "0", "speed_m_s: expected float > 0.0, got 0"),
        ("max_normal_g", "-0.3", "max_normal_g: expected float > 0.0, got -0.3"),
        ("max_normal_jerk_m_s3", "0", "max_normal_jerk_m_s3: expected float > 0.0, got 0"),
        ("version", "2", "unsupported mission version 2"),
    ],
)
def test_that_non_positive_speed_g_and_jerk_are_refused(
    tmp_path: Path, key: str, value: str, message: str
) -> None:
    path = write(tmp_path, MINIMAL + "points: [[0, 0], [1, 0]]\n")
    with pytest.raises(MissionError, match=message):
        load_mission(path, [f"{key}={value}"])


def test_that_a_missing_file_and_bad_yaml_are_mission_errors(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="no such file"):
        load_mission(tmp_path / "nope.yaml")
    with pytest.raises(MissionError, match="invalid YAML"):
        load_mission(write(tmp_path, "points: [[0, 0]\n"))


def test_that_points_outside_the_geofence_are_refused(tmp_path: Path) -> None:
    fence = "geofence: {min_x_m: -1, max_x_m: 1.5, min_y_m: -1, max_y_m: 3, min_z_m: 0, max_z_m: 2}\n"
    path = write(tmp_path, MINIMAL + "points: [[0, 0], [2, 0], [2, 2]]\n" + fence)
    with pytest.raises(MissionError, match=r"points\[1\] \(2, 0\) ENU is outside the geofence: x 2 m not in"):
        load_and_plan(path)
    high = MINIMAL.replace("altitude_m: 1.0", "altitude_m: 2.5")
    low = write(tmp_path, high + "points: [[0, 0], [1, 0]]\n" + fence, "low.yaml")
    with pytest.raises(MissionError, match=r"altitude_m 2\.5 is outside the geofence"):
        load_and_plan(low)
    box = fence.replace("max_z_m: 2", "max_z_m: -1")
    bad_box = write(tmp_path, MINIMAL + "points: [[0, 0], [1, 0]]\n" + box, "box.yaml")
    with pytest.raises(MissionError, match="min_z_m must be < max_z_m"):
        load_and_plan(bad_box)


def test_that_an_infeasible_mission_names_its_file_and_corner(tmp_path: Path) -> None:
    path = write(tmp_path, MINIMAL + "points: [[0, 0], [2, 0], [2, 0.1], [0, 0.1]]\n")
    with pytest.raises(MissionError) as exc:
        load_and_plan(path)
    assert str(path) in str(exc.value) and "segment points[1] (2, 0) -> points[2] (2, 0.1)" in str(exc.value)


def test_that_a_ned_mission_is_the_same_route_as_its_enu_twin(tmp_path: Path) -> None:
    enu = write(tmp_path, MINIMAL + "points: [[0, 0], [2, 0], [2, 1]]\nyaw_deg: 0\n", "enu.yaml")
    ned = write(tmp_path, MINIMAL + "frame: ned\npoints: [[0, 0], [0, 2], [1, 2]]\nyaw_deg: 90\n", "ned.yaml")
    _, a = load_and_plan(enu)
    _, b = load_and_plan(ned)
    np.testing.assert_allclose(a.points_m, b.points_m, atol=1e-15)
    assert b.params.yaw_rad == pytest.approx(0.0, abs=1e-15)  # NED yaw 90 deg (east) is ENU yaw 0
    np.testing.assert_allclose(a.sample(2.0).position_m, b.sample(2.0).position_m, atol=1e-15)


# --- QGroundControl .plan ------------------------------------------------------------------------------


def test_that_a_qgc_plan_round_trips_through_pymap3d(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    points = np.cumsum(rng.uniform(-20.0, 20.0, size=(6, 2)), axis=0)
    plan = tmp_path / "hall.plan"
    write_qgc_plan(plan, points, ZURICH, altitude_m=1.0)
    back = read_qgc_plan(plan, ZURICH)
    np.testing.assert_allclose(back, points, atol=1e-6)
    # The plan holds real geodetic coordinates: check one against pymap3d directly.
    items = json.loads(plan.read_text())["mission"]["items"]
    lat, lon, _ = pymap3d.enu2geodetic(points[2, 0], points[2, 1], 0.0, ZURICH.lat_deg, ZURICH.lon_deg, 488.0)
    assert items[2]["params"][4:6] == pytest.approx([float(lat), float(lon)], abs=1e-12)
    assert abs(items[2]["params"][4] - ZURICH.lat_deg) < 1e-3


def test_that_a_mission_can_take_its_points_from_a_qgc_plan(tmp_path: Path) -> None:
    points = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    write_qgc_plan(tmp_path / "hall.plan", points, ZURICH, altitude_m=1.0)
    # Items that are not waypoints are skipped: add a takeoff first and a land at the end.
    plan = json.loads((tmp_path / "hall.plan").read_text())
    items = plan["mission"]["items"]
    items.insert(0, {"type": "SimpleItem", "command": 22, "params": [0, 0, 0, None, 0, 0, 5]})
    items.append({"type": "SimpleItem", "command": 21, "params": [0, 0, 0, None, 47.0, 8.0, 0]})
    (tmp_path / "hall.plan").write_text(json.dumps(plan))
    origin = "origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}\n"
    path = write(tmp_path, MINIMAL + "qgc_plan: hall.plan\n" + origin)
    _, route = load_and_plan(path)
    np.testing.assert_allclose(route.points_m, points, atol=1e-6)
    # The origin can come from the command line instead, and then it wins.
    no_origin = write(tmp_path, MINIMAL + "qgc_plan: hall.plan\n", "no-origin.yaml")
    with pytest.raises(MissionError, match="needs a local origin"):
        load_and_plan(no_origin)
    moved = Origin(lat_deg=ZURICH.lat_deg, lon_deg=ZURICH.lon_deg + 1e-4, alt_m=488.0)
    _, shifted = load_and_plan(path, moved)
    east_shift = points[0, 0] - shifted.points_m[0, 0]
    assert east_shift == pytest.approx(
        1e-4 * math.pi / 180 * 6_378_137 * math.cos(math.radians(47.3977)), rel=3e-3
    )


def test_that_bad_qgc_plans_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.plan"
    bad.write_text("{not json")
    with pytest.raises(MissionError, match="invalid JSON"):
        read_qgc_plan(bad, ZURICH)
    bad.write_text(json.dumps({"mission": {"items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}))
    with pytest.raises(MissionError, match=r"mission.items\[0\]: complex items \(survey\) are not supported"):
        read_qgc_plan(bad, ZURICH)
    bad.write_text(
        json.dumps({"mission": {"items": [{"type": "SimpleItem", "command": 22, "params": [0] * 7}]}})
    )
    with pytest.raises(MissionError, match="no NAV_WAYPOINT"):
        read_qgc_plan(bad, ZURICH)
    with pytest.raises(MissionError, match="expected LAT,LON"):
        parse_origin("47.3,east")
    with pytest.raises(MissionError, match=r"lat_deg: expected float <= 90\.0"):
        parse_origin("95,8")
    assert parse_origin("47.5, 8.5, 400") == Origin(lat_deg=47.5, lon_deg=8.5, alt_m=400.0)


# --- the commands -------------------------------------------------------------------------------------


def test_that_plan_prints_corners_and_totals() -> None:
    proc = cli("plan", str(ROUTE_A))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert out.count("90.0°") == 3 and "pair" in out
    assert "length 7.744 m, duration 26.41 s" in out
    assert "0.2669" in out and "0.0794" in out  # set-back T and corner cut E of each corner


def test_that_plan_json_and_csv_carry_the_figures(tmp_path: Path) -> None:
    out = tmp_path / "ref.csv"
    proc = cli("plan", str(ROUTE_A), "--json", "--csv", str(out), "--dt", "0.05")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    _, route = load_and_plan(ROUTE_A)
    assert summary["length_m"] == pytest.approx(route.length_m)
    assert summary["duration_s"] == pytest.approx(route.duration_s)
    c = summary["corners"][0]
    assert c["setback_m"] == pytest.approx(route.corners[0].setback_m)
    # The 2 m/s^3 jerk limit peaks each 90 deg pair at sqrt(D j V) = 1.12 m/s^2, under n = 0.3 g.
    assert c["peak_normal_accel_g"] == pytest.approx(math.sqrt(math.pi / 2 * 2.0 * 0.4) / 9.80665)
    header = out.read_text().splitlines()[0].split(",")
    assert header[:4] == ["t_s", "phase", "s_m", "p_x_m"] and header[-1] == "curvature_1_m"
    assert {"v_y_m_s", "a_x_m_s2", "jerk_y_m_s3"} <= set(header)
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert len(table) == math.floor(route.duration_s / 0.05 + 1e-9) + 2  # every 0.05 s, then the end
    k = 123
    ref = route.sample(float(table[k, 0]))
    np.testing.assert_allclose(table[k, 3:6], ref.position_m, atol=1e-8)
    np.testing.assert_allclose(table[k, 12:15], ref.jerk_m_s3, atol=1e-7)


PENTAGRAM = """\
version: 1
name: pentagram
altitude_m: 1.0
speed_m_s: 0.4
max_normal_g: 0.3
accel_m_s2: 0.5
hold_before_s: 0.0
hold_after_s: 0.0
points: [[0.0, 2.0], [1.1756, -1.618], [-1.9021, 0.618], [1.9021, 0.618], [-1.1756, -1.618], [0.0, 2.0]]
"""


@pytest.mark.parametrize("dt", ["0.01", "0.05", "0.3"])
def test_that_the_plan_csv_ends_on_the_routes_end_sample_when_the_route_ends_between_samples(
    tmp_path: Path, dt: str
) -> None:
    path = write(tmp_path, PENTAGRAM)
    out = tmp_path / "ref.csv"
    proc = cli("plan", str(path), "--csv", str(out), "--dt", dt)
    assert proc.returncode == 0, proc.stderr
    _, route = load_and_plan(path)
    assert route.duration_s / float(dt) % 1.0 > 1e-6  # the route really ends between two samples
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert table[-1, 0] == pytest.approx(route.duration_s, abs=1e-6)
    np.testing.assert_allclose(table[-1, 3:5], [0.0, 2.0], atol=1e-6)  # the last turning point
    np.testing.assert_allclose(table[-1, 6:8], 0.0, atol=1e-6)  # stopped there
    steps = np.diff(table[:, 0])
    np.testing.assert_allclose(steps[:-1], float(dt), atol=1e-6)
    assert 0.0 < steps[-1] <= float(dt) + 1e-9


def test_that_plan_refuses_an_infeasible_mission_in_one_line(tmp_path: Path) -> None:
    path = write(tmp_path, MINIMAL + "points: [[0, 0], [2, 0], [2, 0.1], [0, 0.1]]\n")
    proc = cli("plan", str(path))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "speed_m_s <=" in proc.stderr


def test_that_mission_validate_exits_0_or_1_with_the_reasons(tmp_path: Path) -> None:
    ok = cli("mission", "validate", str(ROUTE_A))
    assert ok.returncode == 0 and "ok" in ok.stdout and "3 corners" in ok.stdout
    bad = write(tmp_path, MINIMAL + "points: [[0, 0], [2, 0], [0, 0.001]]\n")
    proc = cli("mission", "validate", str(bad))
    assert proc.returncode == 1 and "reversal" in proc.stderr and "Traceback" not in proc.stderr


def test_that_mission_import_writes_a_mission_that_plans(tmp_path: Path) -> None:
    points = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    write_qgc_plan(tmp_path / "hall.plan", points, ZURICH, altitude_m=1.0)
    out = tmp_path / "hall.yaml"
    proc = cli(
        "mission", "import", str(tmp_path / "hall.plan"), "--origin", "47.397742,8.545594,488", "-o", str(out)
    )
    assert proc.returncode == 0, proc.stderr
    _, route = load_and_plan(out)
    np.testing.assert_allclose(route.points_m, points, atol=1e-4)


# --- scenarios ---------------------------------------------------------------------------------------

ROUTE_SCENARIOS = ["paper-fig3", "paper-fig4", "paper-fig4-step", "fast", "wind", "px4-like"]


def test_that_the_route_scenarios_plan_with_their_settings() -> None:
    assert set(ROUTE_SCENARIOS) <= set(available_scenarios())
    figures = {}
    for name in ROUTE_SCENARIOS:
        trajectory = load_scenario(name).trajectory()
        assert isinstance(trajectory, Route)
        figures[name] = trajectory.params
    assert (figures["paper-fig3"].speed_m_s, figures["paper-fig3"].max_normal_g) == (0.2, 0.08)
    assert (figures["paper-fig4"].speed_m_s, figures["paper-fig4"].max_normal_g) == (0.4, 0.3)
    assert (figures["fast"].speed_m_s, figures["fast"].max_normal_g) == (1.0, 0.5)
    assert figures["paper-fig4-step"].ramped is False and figures["paper-fig4"].accel_m_s2 == 0.5
    assert all(p.hold_before_s == 3.0 and p.hold_after_s == 3.0 for p in figures.values())
    assert load_scenario("wind").wind.mean_m_s2 == (0.5, 0.0, 0.0)
    px4 = load_scenario("px4-like")
    assert px4.vehicle.hover_thrust == 0.49 and px4.vehicle.attitude.delay_s == 0.05
    assert scenario_config(px4).vehicle.hover_thrust == 0.5


def test_that_a_scenario_can_carry_an_inline_mission_and_find_missions_beside_it(tmp_path: Path) -> None:
    inline = {
        "name": "inline",
        "reference": {
            "kind": "route",
            "mission": {"version": 1, "name": "i", "altitude_m": 1.5, "speed_m_s": 0.3, "max_normal_g": 0.2,
                        "points": [[0, 0], [1, 0], [1, 1]]},
            "set": ["speed_m_s=0.5"],
        },
    }  # fmt: skip
    path = tmp_path / "inline.yaml"
    path.write_text(json.dumps(inline))
    route = load_scenario(str(path)).trajectory()
    assert isinstance(route, Route) and route.params.speed_m_s == 0.5 and route.params.altitude_m == 1.5
    (tmp_path / "here.yaml").write_text(MINIMAL + "points: [[0, 0], [3, 0]]\n")
    (tmp_path / "beside.yaml").write_text("name: beside\nreference: {kind: route, mission: here.yaml}\n")
    beside = load_scenario(str(tmp_path / "beside.yaml"))
    assert isinstance(beside.reference, RouteSpec)
    assert beside.trajectory().duration_s == pytest.approx(3.0 / 0.4)


@pytest.mark.parametrize("name", ["paper-fig3", "paper-fig4"])
def test_that_the_full_order_law_tracks_route_a_within_two_centimetres_rms(name: str) -> None:
    scenario: Scenario = load_scenario(name)
    result = run_lockstep(scenario, scenario_config(scenario), seed=0)
    assert result.metrics.completed
    assert result.metrics.track_rms_m <= 0.02
