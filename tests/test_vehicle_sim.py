"""The simulated vehicle's PX4 behaviour, sans-IO: modes, offboard rules, failsafes, streams, truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from link_helpers import sih_quad_scenario

from companion import frames
from companion.link import px4
from companion.link.codec import MavlinkCodec, dialect
from companion.link.telemetry import GeodeticOrigin, LandedState, project_to_local
from companion.sim.failsafe import NavState, offboard_loss_state
from companion.sim.vehicle import SimulatedVehicle, VehicleSimConfig

DT = 1.0 / 250.0


def vehicle(**options: object) -> SimulatedVehicle:
    return SimulatedVehicle(sih_quad_scenario(), VehicleSimConfig(**options))  # type: ignore[arg-type]


def command(v: SimulatedVehicle, cmd: px4.CommandLong) -> int:
    replies = v.handle(_with_source(cmd.message(1, 1)))
    ack = replies[0]
    assert ack.get_type() == "COMMAND_ACK" and ack.command == cmd.command
    return int(ack.result)


def _with_source(msg: object) -> object:
    # Round-trip through a codec so the message carries a real header (source ids).
    tx, rx = MavlinkCodec(1, 191), MavlinkCodec(1, 1)
    (out,) = rx.feed(tx.pack(msg))
    return out


def setpoint(
    v: SimulatedVehicle, thrust: float, euler_ned: tuple[float, float, float] = (0.0, 0.0, 0.0), mask: int = 7
) -> None:
    q = frames.quaternion_from_euler(euler_ned)
    v.handle(
        _with_source(
            dialect.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), 0.0, 0.0, 0.0, thrust)
        )
    )


def run(
    v: SimulatedVehicle,
    seconds: float,
    thrust: float | None = None,
    euler_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> None:
    """Step for ``seconds``, sending a setpoint every 10 ms when thrust is given."""
    n = round(seconds / DT)
    for k in range(n):
        if thrust is not None and k % 2 == 0:
            setpoint(v, thrust, euler_ned)
        v.step(DT)


def takeoff(v: SimulatedVehicle, seconds: float = 2.0) -> None:
    run(v, 1.2, thrust=0.6, euler_ned=(0.0, 0.0, v.x[8]))
    assert command(v, px4.arm_command()) == dialect.MAV_RESULT_ACCEPTED
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == dialect.MAV_RESULT_ACCEPTED
    run(v, seconds, thrust=0.6, euler_ned=(0.0, 0.0, v.x[8]))


def test_that_it_boots_disarmed_and_landed_in_auto_loiter() -> None:
    v = vehicle()
    run(v, 1.1)
    hb = v.heartbeat()
    assert px4.mode_of_heartbeat(hb) == px4.AUTO_LOITER
    assert not px4.armed_of_heartbeat(hb)
    assert (hb.type, hb.autopilot) == (dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4)
    assert v.landed_state() is LandedState.ON_GROUND


def test_that_offboard_without_a_setpoint_stream_is_temporarily_rejected() -> None:
    v = vehicle()
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == dialect.MAV_RESULT_TEMPORARILY_REJECTED
    run(v, 0.3, thrust=0.5)  # streaming, but not yet for the 1 s pre-stream
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == dialect.MAV_RESULT_TEMPORARILY_REJECTED
    run(v, 0.8, thrust=0.5)
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == dialect.MAV_RESULT_ACCEPTED


def test_that_with_no_prestream_rule_it_is_exactly_px4s_recency_check() -> None:
    v = vehicle(offboard_prestream_s=0.0)
    setpoint(v, 0.5)
    v.step(DT)
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == dialect.MAV_RESULT_ACCEPTED


def test_that_setpoints_act_only_in_offboard() -> None:
    v = vehicle()
    assert command(v, px4.arm_command()) == dialect.MAV_RESULT_ACCEPTED
    run(v, 1.5, thrust=0.8)  # armed in AUTO.LOITER on the ground: the vehicle idles
    assert v.x[2] == 0.0 and v.setpoints_applied == 0 and v.setpoints_received > 0
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == dialect.MAV_RESULT_ACCEPTED
    run(v, 1.0, thrust=0.8)
    assert v.x[2] < -0.3  # climbing (NED down negative)


def test_that_at_the_true_hover_thrust_only_drag_acts_on_the_climb_rate() -> None:
    v = vehicle()
    takeoff(v, 1.0)
    run(v, 0.5, thrust=0.49, euler_ned=(0.0, 0.0, v.x[8]))
    vz = v.x[5]
    run(v, 1.0, thrust=0.49, euler_ned=(0.0, 0.0, v.x[8]))
    # u1 = 0.49 / 0.49 * m g cancels gravity; drag 1 N/(m/s) on 1 kg decays the climb rate as exp(-t / 1 s).
    assert v.x[5] / vz == pytest.approx(math.exp(-1.0), rel=0.02)


def test_that_attitude_is_used_whenever_the_attitude_bit_is_clear_even_with_a_yaw_rate() -> None:
    v = vehicle()
    takeoff(v, 0.5)
    before = v.setpoints_applied
    setpoint(v, 0.6, (0.1, 0.0, v.x[8]), mask=0)  # nothing ignored: PX4 v1.16 still takes the attitude
    assert v.setpoints_applied == before + 1
    assert v._setpoint is not None and v._setpoint.type_mask == 0


def test_that_a_body_rate_setpoint_keeps_offboard_alive_but_is_not_flown() -> None:
    v = vehicle()
    takeoff(v, 0.5)
    applied = v.setpoints_applied
    for _ in range(200):
        setpoint(v, 0.6, mask=dialect.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
        v.step(DT)
    assert v.nav_state is NavState.OFFBOARD
    assert v.setpoints_applied == applied and v.rate_setpoints_ignored == 200


def test_that_setpoints_are_ignored_when_mav_fwdextsp_is_off() -> None:
    v = vehicle(mav_fwdextsp=False)
    run(v, 1.2, thrust=0.5)
    assert v.setpoints_received == 0
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == dialect.MAV_RESULT_TEMPORARILY_REJECTED


def test_that_offboard_loss_after_com_of_loss_t_takes_hold_with_a_position_estimate() -> None:
    v = vehicle()
    takeoff(v)
    run(v, 0.9)
    assert v.nav_state is NavState.OFFBOARD  # not yet: COM_OF_LOSS_T is 1 s
    run(v, 0.2)
    assert v.nav_state is NavState.AUTO_LOITER
    assert px4.mode_of_heartbeat(v.heartbeat()) == px4.AUTO_LOITER
    assert v.failsafe_events[-1] == "offboard loss -> AUTO.LOITER"
    z = v.x[2]
    run(v, 2.0)
    assert abs(v.x[2] - z) < 0.3 and v.armed  # holds


def test_that_offboard_loss_without_a_position_estimate_lands() -> None:
    v = vehicle(position_estimate=False)
    takeoff(v, 1.0)
    run(v, 1.1)
    assert v.nav_state is NavState.DESCEND
    assert px4.mode_of_heartbeat(v.heartbeat()) == px4.AUTO_LAND  # PX4 reports Descend as AUTO.LAND
    assert v.landed_state() is LandedState.LANDING
    run(v, 11.0)
    assert v.landed and not v.armed  # landed, then COM_DISARM_LAND later disarmed
    assert v.failsafe_events[-1] == "disarmed: landing"


@pytest.mark.parametrize(
    ("act", "rc", "pos", "expected"),
    [
        (0, False, True, NavState.AUTO_LOITER),
        (0, False, False, NavState.DESCEND),
        (0, True, True, NavState.POSCTL),
        (0, True, False, NavState.ALTCTL),
        (1, False, True, NavState.AUTO_LOITER),
        (3, False, True, NavState.AUTO_RTL),
        (3, False, False, NavState.DESCEND),
        (4, False, True, NavState.AUTO_LAND),
        (5, False, False, NavState.DESCEND),
        (6, False, True, NavState.TERMINATION),
        (7, False, True, None),
    ],
)
def test_that_the_offboard_loss_action_falls_through_px4s_chain(
    act: int, rc: bool, pos: bool, expected: NavState | None
) -> None:
    assert offboard_loss_state(act, rc_available=rc, position_estimate=pos) is expected


def test_that_land_descends_at_mpc_land_speed_and_disarms_after_landing() -> None:
    v = vehicle()
    takeoff(v, 2.0)
    assert command(v, px4.land_command()) == dialect.MAV_RESULT_ACCEPTED
    run(v, 2.0)
    assert v.x[5] == pytest.approx(0.7, abs=0.05)  # NED down speed
    run(v, 10.0)
    assert not v.armed and v.landed


def test_that_an_armed_vehicle_that_never_takes_off_disarms_after_com_disarm_prflt() -> None:
    v = vehicle(com_disarm_prflt=2.0)
    assert command(v, px4.arm_command()) == dialect.MAV_RESULT_ACCEPTED
    run(v, 1.9)
    assert v.armed
    run(v, 0.2)
    assert not v.armed


def test_that_stick_modes_are_refused_without_rc_and_disarm_is_refused_in_the_air() -> None:
    v = vehicle()
    for mode in (px4.POSCTL, px4.MANUAL, px4.ALTCTL, px4.STABILIZED):
        assert command(v, px4.set_mode_command(mode)) == dialect.MAV_RESULT_TEMPORARILY_REJECTED
    takeoff(v, 1.0)
    assert command(v, px4.arm_command(False)) == dialect.MAV_RESULT_TEMPORARILY_REJECTED
    assert command(v, px4.arm_command(False, force=True)) == dialect.MAV_RESULT_ACCEPTED


def test_that_unknown_commands_get_an_unsupported_ack() -> None:
    v = vehicle()
    assert command(v, px4.CommandLong(31000, (0.0,) * 7)) == dialect.MAV_RESULT_UNSUPPORTED


def _count_streams(v: SimulatedVehicle, seconds: float) -> dict[str, int]:
    counts: dict[str, int] = {}
    for _ in range(round(seconds / DT)):
        v.step(DT)
        for m in v.due_messages():
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_that_it_streams_at_px4s_onboard_rates() -> None:
    counts = _count_streams(vehicle(), 4.0)
    expected = {
        "ATTITUDE": 400,
        "ATTITUDE_QUATERNION": 200,
        "HIGHRES_IMU": 200,
        "LOCAL_POSITION_NED": 120,
        "ODOMETRY": 120,
        "TIMESYNC": 40,
        "SYS_STATUS": 20,
        "EXTENDED_SYS_STATE": 20,
        "HEARTBEAT": 4,
    }
    for name, n in expected.items():
        assert abs(counts[name] - n) <= 2, (name, counts[name])


def test_that_set_message_interval_changes_and_stops_a_stream() -> None:
    v = vehicle()
    assert command(v, px4.set_message_interval_command(dialect.MAVLINK_MSG_ID_ATTITUDE, 50.0)) == 0
    assert command(v, px4.set_message_interval_command(dialect.MAVLINK_MSG_ID_ODOMETRY, 0.0)) == 0
    counts = _count_streams(v, 2.0)
    assert abs(counts["ATTITUDE"] - 100) <= 2 and "ODOMETRY" not in counts


def test_that_autopilot_version_and_params_answer_like_px4() -> None:
    v = vehicle()
    msg = _with_source(px4.request_message_command(dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION).message(1, 1))
    ack, version = v.handle(msg)
    assert ack.result == 0 and version.get_type() == "AUTOPILOT_VERSION"
    assert version.capabilities & dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    values = v.handle(_with_source(dialect.MAVLink_param_request_list_message(1, 1)))
    names = {p.param_id for p in values}
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER"} <= names
    (p,) = v.handle(_with_source(dialect.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.5, 9)))
    assert p.param_value == pytest.approx(2.5) and v._param("COM_OF_LOSS_T") == pytest.approx(2.5)


def test_that_timesync_requests_are_answered_with_the_vehicle_clock() -> None:
    v = vehicle()
    run(v, 0.5)
    (reply,) = v.handle(_with_source(dialect.MAVLink_timesync_message(0, 42)))
    assert reply.ts1 == 42 and reply.tc1 == pytest.approx(0.5e9, rel=0.01)


def test_that_truth_is_sih_shaped_no_timestamp_quantised_lat_lon() -> None:
    v = vehicle()
    takeoff(v, 2.0)
    msg = v.truth_message()
    assert msg.time_usec == 0
    assert isinstance(msg.lat, int) and isinstance(msg.lon, int)
    north, east = project_to_local(msg.lat * 1e-7, msg.lon * 1e-7, GeodeticOrigin())
    assert north == pytest.approx(v.x[0], abs=0.012) and east == pytest.approx(v.x[1], abs=0.012)
    assert msg.alt == int((489.4 - v.x[2]) * 1e3)
    q = np.asarray(msg.attitude_quaternion)
    assert frames.quaternion_angle_between(q, frames.quaternion_from_euler(v.x[6:9])) < 1e-6
    assert v.set_truth_interval(1e6 / 400.0) == 0 and v.truth_interval_s == pytest.approx(
        0.01
    )  # capped at 100 Hz


def test_that_wind_from_the_scenario_pushes_the_ned_vehicle_the_enu_way() -> None:
    from companion.sim.scenarios import WindSpec

    scenario = sih_quad_scenario()
    import msgspec

    windy = msgspec.structs.replace(scenario, wind=WindSpec(mean_m_s2=(0.5, 0.0, 0.0)))  # east
    v = SimulatedVehicle(windy, VehicleSimConfig())
    takeoff(v, 2.0)
    assert v.x[1] > 0.3 and abs(v.x[0]) < 0.05  # drifted east (NED y), not north


def test_that_the_plant_is_the_configured_one_with_its_delay() -> None:
    v = vehicle()
    assert v.plant.mass_kg == 1.0 and v.plant.attitude.delay_s == pytest.approx(0.05)
    takeoff(v, 1.0)
    yaw = v.x[8]
    setpoint(v, 0.49, (0.2, 0.0, yaw))
    v.step(DT)
    for _ in range(11):  # 48 ms: inside the 50 ms delay the roll has not started
        setpoint(v, 0.49, (0.2, 0.0, yaw))
        v.step(DT)
    assert abs(v.x[6]) < 1e-3
    run(v, 0.4, thrust=0.49, euler_ned=(0.2, 0.0, yaw))
    assert v.x[6] == pytest.approx(0.2, abs=0.04)
    assert math.isfinite(v.x[0])
