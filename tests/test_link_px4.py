"""PX4 semantics: custom modes, command retries, setpoint frames, telemetry conversion, connection strings."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion import frames
from companion.channels import LatestMailbox
from companion.config import load_config
from companion.control.command import AttitudeThrustCommand
from companion.errors import ConfigError, LinkError
from companion.link import px4
from companion.link.codec import dialect
from companion.link.telemetry import (
    GeodeticOrigin,
    RemoteClock,
    attitude_from_attitude,
    attitude_from_quaternion,
    ground_truth_from_hil,
    project_to_local,
    reproject_to_geodetic,
)
from companion.link.transport import parse_connection


@pytest.mark.parametrize(
    ("mode", "custom_mode", "name"),
    [
        (px4.OFFBOARD, 393216, "OFFBOARD"),  # the value every PX4 offboard example checks for
        (px4.AUTO_LOITER, (4 << 16) | (3 << 24), "AUTO.LOITER"),
        (px4.AUTO_LAND, (4 << 16) | (6 << 24), "AUTO.LAND"),
        (px4.POSCTL, 3 << 16, "POSCTL"),
        (px4.MANUAL, 1 << 16, "MANUAL"),
    ],
)
def test_that_px4_custom_modes_encode_as_px4_does(mode: px4.Px4Mode, custom_mode: int, name: str) -> None:
    assert mode.custom_mode == custom_mode
    assert px4.Px4Mode.from_custom_mode(custom_mode) == mode
    assert mode.name == name
    assert px4.MODES_BY_NAME[name] == mode


@given(st.integers(0, 255), st.integers(0, 255))
def test_that_custom_mode_decoding_round_trips(main: int, sub: int) -> None:
    m = px4.Px4Mode(main, sub)
    assert px4.Px4Mode.from_custom_mode(m.custom_mode) == m
    assert isinstance(m.name, str)


def test_that_set_mode_asks_for_a_custom_mode() -> None:
    cmd = px4.set_mode_command(px4.OFFBOARD)
    assert cmd.command == dialect.MAV_CMD_DO_SET_MODE
    assert cmd.params[:3] == (float(dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0)


def test_that_set_message_interval_takes_an_interval_in_microseconds() -> None:
    cmd = px4.set_message_interval_command(dialect.MAVLINK_MSG_ID_ATTITUDE, 50.0)
    assert cmd.params[:2] == (30.0, 20000.0)
    assert px4.set_message_interval_command(30, 0.0).params[1] == -1.0


def _ack(command: int, result: int) -> object:
    return dialect.MAVLink_command_ack_message(command, result)


def test_that_a_command_is_retransmitted_with_a_rising_confirmation_then_times_out() -> None:
    tracker = px4.CommandTracker(timeout_s=0.5, retries=2)
    first = tracker.start(px4.arm_command(), 1, 1, now_s=0.0)
    assert first.confirmation == 0
    assert tracker.poll(0.4) == ([], [])
    resend, expired = tracker.poll(0.5)
    assert [m.confirmation for m in resend] == [1] and expired == []
    resend, _ = tracker.poll(1.0)
    assert [m.confirmation for m in resend] == [2]
    resend, expired = tracker.poll(1.5)
    assert resend == [] and [c.command for c in expired] == [dialect.MAV_CMD_COMPONENT_ARM_DISARM]
    assert (tracker.sent, tracker.retransmitted, tracker.timeouts) == (1, 2, 1)


def test_that_an_ack_finishes_its_command_and_in_progress_extends_it() -> None:
    tracker = px4.CommandTracker(timeout_s=0.5, retries=0)
    tracker.start(px4.land_command(), 1, 1, now_s=0.0)
    assert tracker.on_ack(_ack(dialect.MAV_CMD_NAV_LAND, dialect.MAV_RESULT_IN_PROGRESS), 0.4) is None
    assert tracker.poll(0.6) == ([], [])  # deadline moved to 0.9
    done = tracker.on_ack(_ack(dialect.MAV_CMD_NAV_LAND, dialect.MAV_RESULT_TEMPORARILY_REJECTED), 0.7)
    assert done is not None and done[1] is px4.CommandResult.TEMPORARILY_REJECTED
    assert tracker.on_ack(_ack(dialect.MAV_CMD_NAV_LAND, 0), 0.8) is None  # nothing pending


def test_that_px4s_provisional_accepted_for_a_mode_switch_gives_way_to_the_commanders_verdict() -> None:
    tracker = px4.CommandTracker(timeout_s=0.5, retries=1, verdict_wait_s=0.15)
    offboard = px4.set_mode_command(px4.OFFBOARD)
    tracker.start(offboard, 1, 1, now_s=0.0)
    mode = dialect.MAV_CMD_DO_SET_MODE
    assert tracker.on_ack(_ack(mode, dialect.MAV_RESULT_ACCEPTED), 0.010) is None  # the mavlink receiver's
    assert tracker.settled(0.100) == []
    assert tracker.poll(0.6) == ([], [])  # acknowledged: not resent while the verdict is awaited
    done = tracker.on_ack(_ack(mode, dialect.MAV_RESULT_TEMPORARILY_REJECTED), 0.012)  # the commander's
    assert done is not None and done[1] is px4.CommandResult.TEMPORARILY_REJECTED
    # An autopilot that answers once: its ACCEPTED stands after the wait.
    tracker.start(offboard, 1, 1, now_s=1.0)
    assert tracker.on_ack(_ack(mode, dialect.MAV_RESULT_ACCEPTED), 1.01) is None
    assert tracker.settled(1.10) == []
    assert [(c.command, r) for c, r in tracker.settled(1.17)] == [(mode, px4.CommandResult.ACCEPTED)]
    # Other commands are final at their first ACK.
    tracker.start(px4.arm_command(), 1, 1, now_s=2.0)
    done = tracker.on_ack(_ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, dialect.MAV_RESULT_ACCEPTED), 2.01)
    assert done is not None and done[1] is px4.CommandResult.ACCEPTED


def _thrust_axis_ned(q_ned: np.ndarray) -> np.ndarray:
    # The thrust pushes along -z of FRD.
    return -frames.rotation_matrix_from_quaternion(q_ned)[:, 2]


def test_that_a_positive_enu_pitch_is_a_setpoint_that_pushes_east() -> None:
    cmd = AttitudeThrustCommand(t_s=0.0, roll_rad=0.0, pitch_rad=math.radians(10), yaw_rad=0.0, thrust_n=9.8)
    msg = px4.set_attitude_target(cmd, 0.55, 123, 1, 1)
    assert msg.type_mask == 7
    assert msg.thrust == pytest.approx(0.55)
    axis = _thrust_axis_ned(np.asarray(msg.q))
    assert axis[1] == pytest.approx(math.sin(math.radians(10)), abs=1e-6)  # east, NED y
    assert axis[2] < 0 and abs(axis[0]) < 1e-9  # up, and nothing north


@given(
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(-3.1, 3.1),
)
def test_that_the_setpoint_quaternion_is_the_command_converted_by_frames(
    roll: float, pitch: float, yaw: float
) -> None:
    cmd = AttitudeThrustCommand(t_s=0.0, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, thrust_n=1.0)
    q = np.asarray(px4.set_attitude_target(cmd, 0.5, 0, 1, 1).q)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-6)
    euler_ned = frames.euler_from_quaternion(q)
    back = frames.euler_ned_to_enu(euler_ned)
    assert np.allclose(frames.wrap_angle(back - [roll, pitch, yaw]), 0.0, atol=1e-6)


def test_that_thrust_is_clipped_to_the_unit_interval() -> None:
    cmd = AttitudeThrustCommand(0.0, 0.0, 0.0, 0.0, 1.0)
    assert px4.set_attitude_target(cmd, 1.7, 0, 1, 1).thrust == 1.0
    assert px4.set_attitude_target(cmd, -0.2, 0, 1, 1).thrust == 0.0


def test_that_attitude_telemetry_arrives_in_enu_flu() -> None:
    # Yaw 0 in NED faces north: in ENU that is yaw +pi/2. A right roll is the same sign in both.
    msg = dialect.MAVLink_attitude_message(10, 0.1, 0.2, 0.0, 0.3, 0.4, 0.5)
    a = attitude_from_attitude(msg, 1.0)
    assert np.allclose(a.euler_rad, [0.1, -0.2, math.pi / 2])
    assert np.allclose(a.body_rates_rad_s, [0.3, -0.4, -0.5])
    q = frames.quaternion_from_euler([0.1, 0.2, 0.0])
    b = attitude_from_quaternion(dialect.MAVLink_attitude_quaternion_message(10, *q, 0.3, 0.4, 0.5), 1.0)
    assert np.allclose(b.euler_rad, a.euler_rad, atol=1e-6)


@given(st.floats(-500, 500), st.floats(-500, 500))
def test_that_map_projection_round_trips_like_px4s(north: float, east: float) -> None:
    origin = GeodeticOrigin()
    lat, lon = reproject_to_geodetic(north, east, origin)
    n2, e2 = project_to_local(lat, lon, origin)
    assert n2 == pytest.approx(north, abs=1e-6) and e2 == pytest.approx(east, abs=1e-6)


def test_that_ground_truth_comes_back_in_enu_with_sih_quantisation() -> None:
    origin = GeodeticOrigin()
    lat, lon = reproject_to_geodetic(1.0, 2.0, origin)  # 1 m north, 2 m east
    q = frames.quaternion_from_euler([0.0, 0.0, math.pi / 2])  # facing east in NED
    msg = dialect.MAVLink_hil_state_quaternion_message(
        0,
        list(q),
        0.0,
        0.0,
        0.1,
        int(lat * 1e7),
        int(lon * 1e7),
        int((origin.altitude_m + 1.5) * 1e3),
        100,
        -50,
        0,
        0,
        0,
        0,
        0,
        0,
    )
    gt = ground_truth_from_hil(msg, 5.0, origin)
    assert np.allclose(gt.position_m, [2.0, 1.0, 1.5], atol=0.012)  # 1e-7 deg is ~1.1 cm
    assert np.allclose(gt.velocity_m_s, [-0.5, 1.0, 0.0])
    assert frames.quaternion_angle_between(gt.attitude_wxyz, [1.0, 0.0, 0.0, 0.0]) == pytest.approx(
        0.0, abs=1e-6
    )
    assert gt.time_usec == 0 and gt.t_s == 5.0


def test_that_the_remote_clock_follows_the_fastest_sample_and_resets_on_reboot() -> None:
    clock = RemoteClock(window_s=5.0)
    assert clock.to_local(10.0, 110.05) == pytest.approx(110.05)
    assert clock.to_local(10.01, 110.09) == pytest.approx(110.06)  # 30 ms late: mapped with the best offset
    assert clock.to_local(10.02, 110.065) == pytest.approx(110.065)  # a faster one lowers the offset
    assert clock.to_local(1.0, 200.0) == pytest.approx(200.0) and clock.resets == 1


def test_that_the_remote_clock_follows_a_vehicle_clock_that_slows_down_within_its_window() -> None:
    # PX4 SITL's clock is SIH's lockstep clock: under CPU load it ran ~10 % slow for seconds. Every message
    # still arrives 1-6 ms after it was stamped; the mapped stamps must say so, not drift 0.1 s per second
    # behind (a minimum held for 5 s reached 0.5 s: "autopilot attitude stale" landings on real PX4).
    rng = np.random.default_rng(2)
    clock = RemoteClock()
    worst_s = 0.0
    remote = 100.0
    for k in range(2000):  # 20 s of 100 Hz ATTITUDE; from 5 s on the vehicle's clock runs at 0.9
        arrival = 0.01 * k
        remote += 0.01 * (0.9 if arrival > 5.0 else 1.0)
        delay = 0.001 + 0.005 * rng.random()
        age = arrival + delay - clock.to_local(remote, arrival + delay)
        if arrival > 1.0:
            worst_s = max(worst_s, age)
    assert worst_s < 0.06, worst_s


@pytest.mark.parametrize(
    ("text", "kind", "where"),
    [
        ("udpin:0.0.0.0:14540", "udpin", ("0.0.0.0", 14540)),
        ("udp:127.0.0.1:14550", "udpin", ("127.0.0.1", 14550)),
        ("udpout:127.0.0.1:14580", "udpout", ("127.0.0.1", 14580)),
        ("/dev/serial0:921600", "serial", ("/dev/serial0", 921600)),
        ("serial:/dev/ttyAMA0:57600", "serial", ("/dev/ttyAMA0", 57600)),
    ],
)
def test_that_pymavlink_connection_strings_parse(text: str, kind: str, where: tuple[str, int]) -> None:
    spec = parse_connection(text)
    assert spec.kind == kind
    assert ((spec.device, spec.baud) if kind == "serial" else (spec.host, spec.port)) == where


@pytest.mark.parametrize(
    "text", ["tcp:1.2.3.4:5", "udpin:14540", "udpin:h:port", "udpout:h:70000", "/dev/x:fast"]
)
def test_that_bad_connection_strings_are_refused_naming_them(text: str) -> None:
    with pytest.raises(LinkError, match=repr(text).replace("[", r"\[")):
        parse_connection(text)


def test_that_a_bad_connection_in_the_config_is_a_config_error_with_the_key() -> None:
    with pytest.raises(ConfigError, match=r"link: connection: .*'tcp:x:1'"):
        load_config(overrides=["link.connection=tcp:x:1"])


@pytest.mark.asyncio
async def test_that_a_mailbox_keeps_the_latest_and_counts_what_it_dropped() -> None:
    box: LatestMailbox[int] = LatestMailbox("x")
    for i in range(5):
        box.put(i)
    assert await box.get() == 4
    assert box.drops == 4 and box.peek() == 4
    waiter = asyncio.create_task(box.get())
    await asyncio.sleep(0)
    assert not waiter.done()
    box.put(7)
    assert await waiter == 7 and box.drops == 4


@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-3.14, 3.14))
def test_that_the_fast_setpoint_conversion_is_the_quaternion_conversion(
    roll: float, pitch: float, yaw: float
) -> None:
    cmd = AttitudeThrustCommand(t_s=0.0, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, thrust_n=1.0)
    slow = frames.quaternion_enu_to_ned(frames.quaternion_from_euler([roll, pitch, yaw]))
    assert frames.quaternion_angle_between(px4.attitude_quaternion_ned(cmd), slow) < 1e-9


def test_that_a_vision_fix_is_forwarded_in_ned_with_its_covariance() -> None:
    from companion.link.mavlink_link import vision_message
    from companion.messages import PositionFix

    cov = np.diag([1e-4, 4e-4, 9e-4])  # ENU: x (east), y (north), z (up)
    fix = PositionFix(t_s=12.5, position_m=np.array([1.0, 2.0, 3.0]), covariance_m2=cov)
    vpe = vision_message(fix, "vision_position_estimate")
    assert (vpe.usec, vpe.x, vpe.y, vpe.z) == (12_500_000, 2.0, 1.0, -3.0)
    assert vpe.covariance[0] == pytest.approx(4e-4) and vpe.covariance[6] == pytest.approx(1e-4)
    assert math.isnan(vpe.yaw)  # no attitude from the marker: PX4 falls back to its parameters
    odom = vision_message(fix, "odometry")
    assert (odom.frame_id, odom.x, odom.y, odom.z) == (dialect.MAV_FRAME_LOCAL_NED, 2.0, 1.0, -3.0)
    assert math.isnan(odom.q[0])


@pytest.mark.parametrize(
    ("connection", "url"),
    [
        ("udpin:0.0.0.0:14540", "udpin://0.0.0.0:14540"),
        ("udpout:127.0.0.1:14580", "udpout://127.0.0.1:14580"),
        ("/dev/serial0:921600", "serial:///dev/serial0:921600"),
    ],
)
def test_that_connection_strings_become_mavsdk_urls(connection: str, url: str) -> None:
    from companion.link.mavsdk_link import mavsdk_url

    assert mavsdk_url(connection) == url
