"""The simulated vehicle's PX4 behaviour, sans-IO, against what PX4 v1.16 SITL (SIH quad) does.

Each expectation is PX4's, from its source and measured on SITL (see the modules of companion.sim).
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from link_helpers import sih_quad_scenario

from companion import frames
from companion.link import px4
from companion.link.codec import MavlinkCodec, dialect
from companion.link.telemetry import GeodeticOrigin, LandedState, ground_truth_from_hil, project_to_local
from companion.sim.failsafe import NavState, offboard_loss_state
from companion.sim.scenarios import AttitudeSensorSpec, WindSpec
from companion.sim.sensors import AttitudeEstimateError
from companion.sim.vehicle import SimulatedVehicle, VehicleSimConfig
from companion.state import EUL

DT = 1.0 / 250.0
ACCEPTED = dialect.MAV_RESULT_ACCEPTED
REJECTED = dialect.MAV_RESULT_TEMPORARILY_REJECTED


def vehicle(**options: object) -> SimulatedVehicle:
    return SimulatedVehicle(sih_quad_scenario(), VehicleSimConfig(**options))  # type: ignore[arg-type]


def acks(v: SimulatedVehicle, cmd: px4.CommandLong) -> list[int]:
    """Return the results of every COMMAND_ACK the vehicle answers ``cmd`` with, in order."""
    replies = v.handle(_with_source(cmd.message(1, 1)))
    out = [int(r.result) for r in replies if r.get_type() == "COMMAND_ACK"]
    assert all(r.command == cmd.command for r in replies if r.get_type() == "COMMAND_ACK")
    return out


def command(v: SimulatedVehicle, cmd: px4.CommandLong) -> int:
    """Return the vehicle's verdict on ``cmd`` (its last ACK: the commander's)."""
    return acks(v, cmd)[-1]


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
    """Step for ``seconds``, sending a setpoint every 8 ms when thrust is given."""
    n = round(seconds / DT)
    for k in range(n):
        if thrust is not None and k % 2 == 0:
            setpoint(v, thrust, euler_ned)
        v.step(DT)


def boot(v: SimulatedVehicle) -> None:
    """Step until PX4's preflight checks pass (MAV_STATE_STANDBY)."""
    while v.t_s < v.config.preflight_ready_s + DT:
        v.step(DT)


def takeoff(v: SimulatedVehicle, seconds: float = 2.0, thrust: float = 0.6) -> None:
    """Switch to OFFBOARD with a setpoint, arm, climb for ``seconds`` (the daemon's way on PX4)."""
    boot(v)
    setpoint(v, thrust, (0.0, 0.0, v.x[8]))
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == ACCEPTED
    assert command(v, px4.arm_command()) == ACCEPTED
    run(v, seconds, thrust=thrust, euler_ned=(0.0, 0.0, v.x[8]))


def hover(v: SimulatedVehicle, seconds: float) -> None:
    """Climb briefly, then hold the climb off with the true hover thrust for ``seconds`` (drag stops it)."""
    takeoff(v, 1.5)
    run(v, seconds, thrust=0.49, euler_ned=(0.0, 0.0, v.x[8]))


# --- boot, modes and arming -------------------------------------------------------------------------------


def test_that_it_boots_disarmed_and_landed_in_auto_loiter_and_is_uninit_until_its_checks_pass() -> None:
    v = vehicle()
    run(v, 1.0)
    hb = v.heartbeat()
    assert px4.mode_of_heartbeat(hb) == px4.AUTO_LOITER and not px4.armed_of_heartbeat(hb)
    assert (hb.type, hb.autopilot) == (dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4)
    assert v.landed_state() is LandedState.ON_GROUND
    assert hb.system_status == dialect.MAV_STATE_UNINIT
    assert command(v, px4.arm_command()) == REJECTED  # SITL: arming at its first heartbeat is refused
    boot(v)
    assert v.heartbeat().system_status == dialect.MAV_STATE_STANDBY
    assert command(v, px4.arm_command()) == ACCEPTED
    assert v.heartbeat().system_status == dialect.MAV_STATE_ACTIVE


def test_that_a_disarmed_vehicle_accepts_any_mode_and_refuses_to_arm_where_the_mode_cannot_run() -> None:
    v = vehicle()
    boot(v)
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == ACCEPTED  # no setpoint ever: still accepted
    assert px4.mode_of_heartbeat(v.heartbeat()) == px4.OFFBOARD
    assert v.heartbeat().system_status == dialect.MAV_STATE_UNINIT  # the checks fail in this mode
    assert v.heartbeat().base_mode == dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # (SITL: base 1)
    assert command(v, px4.arm_command()) == REJECTED
    assert command(v, px4.arm_command(force=True)) == REJECTED  # an external force does not skip the checks
    for mode in (px4.POSCTL, px4.MANUAL, px4.ALTCTL, px4.AUTO_LAND):
        assert command(v, px4.set_mode_command(mode)) == ACCEPTED
        assert command(v, px4.arm_command()) == REJECTED  # no RC; Land prevents arming
    assert command(v, px4.set_mode_command(px4.AUTO_LOITER)) == ACCEPTED
    assert command(v, px4.arm_command()) == ACCEPTED


def test_that_a_mode_switch_gets_px4s_two_acks_the_receivers_accepted_then_the_commanders_verdict() -> None:
    v = vehicle()
    boot(v)
    assert command(v, px4.arm_command()) == ACCEPTED
    assert acks(v, px4.set_mode_command(px4.OFFBOARD)) == [ACCEPTED, REJECTED]
    assert acks(v, px4.set_mode_command(px4.POSCTL)) == [ACCEPTED, REJECTED]  # armed, no RC
    assert acks(v, px4.set_mode_command(px4.AUTO_LOITER)) == [ACCEPTED, ACCEPTED]
    assert acks(v, px4.arm_command()) == [ACCEPTED]  # other commands: one ACK
    assert acks(v, px4.land_command()) == [ACCEPTED]
    custom = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    set_mode = dialect.MAVLink_set_mode_message(1, custom, px4.POSCTL.custom_mode)
    (ack,) = v.handle(_with_source(set_mode))  # SET_MODE: the commander's ACK only
    assert (ack.command, ack.result) == (dialect.MAV_CMD_DO_SET_MODE, REJECTED)


def test_that_offboard_is_accepted_while_the_last_setpoint_is_younger_than_com_of_loss_t() -> None:
    v = vehicle()
    boot(v)
    assert command(v, px4.arm_command()) == ACCEPTED  # armed in Hold on the ground
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == REJECTED  # never a setpoint
    # The commander re-checks the signal at 10 Hz: it is lost at most 0.1 s after COM_OF_LOSS_T (1 s).
    for age_s, expected in ((0.0, ACCEPTED), (0.5, ACCEPTED), (0.95, ACCEPTED), (1.15, REJECTED)):
        assert command(v, px4.set_mode_command(px4.AUTO_LOITER)) == ACCEPTED
        setpoint(v, 0.0)  # one setpoint, no stream
        run(v, age_s)
        assert command(v, px4.set_mode_command(px4.OFFBOARD)) == expected, age_s


def test_that_setpoints_before_offboard_are_not_flown_and_the_first_one_in_offboard_is() -> None:
    v = vehicle()
    boot(v)
    assert command(v, px4.arm_command()) == ACCEPTED
    run(v, 1.0, thrust=0.8)  # armed in Hold on the ground: the vehicle idles, the signal is there
    assert v.x[2] > 0.0 and v.setpoints_applied == 0 and v.setpoints_received > 0
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == ACCEPTED
    assert v.offboard_setpoint is None  # PX4 publishes attitude setpoints only in OFFBOARD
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
    assert v.offboard_setpoint is not None and v.offboard_setpoint.type_mask == 0


def test_that_throttle_ignore_leaves_px4s_thrust_at_zero() -> None:
    v = vehicle()
    takeoff(v, 0.5)
    setpoint(v, 0.7, (0.0, 0.0, v.x[8]), mask=7 | dialect.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)
    assert v.offboard_setpoint is not None and v.offboard_setpoint.thrust == 0.0


def test_that_a_body_rate_setpoint_keeps_offboard_alive_but_is_not_flown() -> None:
    v = vehicle()
    takeoff(v, 0.5)
    applied = v.setpoints_applied
    for _ in range(500):
        setpoint(v, 0.6, mask=dialect.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
        v.step(DT)
    assert v.nav_state is NavState.OFFBOARD
    assert v.setpoints_applied == applied and v.rate_setpoints_ignored == 500


def test_that_setpoints_are_ignored_when_mav_fwdextsp_is_off() -> None:
    v = vehicle(mav_fwdextsp=False)
    boot(v)
    assert command(v, px4.arm_command()) == ACCEPTED
    run(v, 0.5, thrust=0.5)
    assert v.setpoints_received == 0
    assert command(v, px4.set_mode_command(px4.OFFBOARD)) == REJECTED


# --- failsafes --------------------------------------------------------------------------------------------


def test_that_offboard_loss_reports_position_mode_in_failsafe_and_descends_without_sticks() -> None:
    v = vehicle()
    hover(v, 3.0)
    z = v.x[2]
    run(v, 0.95)
    assert v.nav_state is NavState.OFFBOARD  # not yet: COM_OF_LOSS_T is 1 s
    run(v, 0.2)
    assert v.nav_state is NavState.POSCTL
    hb = v.heartbeat()
    assert px4.mode_of_heartbeat(hb) == px4.POSCTL and hb.system_status == dialect.MAV_STATE_CRITICAL
    assert hb.base_mode & dialect.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    assert v.failsafe_events[-1] == "offboard loss -> POSCTL"
    run(v, 1.5)
    assert 0.45 < v.x[5] < 0.85  # PX4's Descend task: MPC_LAND_SPEED (0.7) down, level (SITL: 0.58 at 1.4 s)
    assert v.x[2] > z and abs(v.x[6]) < 0.02 and abs(v.x[7]) < 0.02 and v.armed


def test_that_offboard_comes_back_by_itself_when_setpoints_return_after_a_loss() -> None:
    v = vehicle()
    takeoff(v, 2.0)
    run(v, 1.5)
    assert v.nav_state is NavState.POSCTL
    run(v, 0.2, thrust=0.6, euler_ned=(0.0, 0.0, v.x[8]))
    assert v.nav_state is NavState.OFFBOARD  # the user's intended mode never stopped being OFFBOARD
    assert v.failsafe_events[-1] == "failsafe cleared -> OFFBOARD"
    assert v.heartbeat().system_status == dialect.MAV_STATE_ACTIVE


def test_that_offboard_loss_with_sticks_holds_position() -> None:
    v = vehicle(rc_available=True)
    takeoff(v, 2.0)
    run(v, 2.0, thrust=0.49, euler_ned=(0.0, 0.0, v.x[8]))
    p = v.x[0:3].copy()
    run(v, 5.0)
    assert v.nav_state is NavState.POSCTL
    assert np.linalg.norm(v.x[0:3] - p) < 0.5 and abs(v.x[5]) < 0.1


def test_that_offboard_loss_without_a_position_estimate_takes_altitude_mode_and_descends() -> None:
    v = vehicle(position_estimate=False)
    takeoff(v, 1.0)
    run(v, 1.2)
    assert v.nav_state is NavState.ALTCTL
    assert v.landed_state() is LandedState.IN_AIR
    run(v, 12.0)
    assert v.landed and not v.armed  # descended, landed, then COM_DISARM_LAND later disarmed
    assert v.failsafe_events[-1] == "disarmed: landing"


@pytest.mark.parametrize(
    ("act", "pos", "expected"),
    [
        (0, True, NavState.POSCTL),
        (0, False, NavState.ALTCTL),
        (1, True, NavState.ALTCTL),
        (2, True, NavState.STAB),
        (3, True, NavState.AUTO_RTL),
        (3, False, NavState.DESCEND),
        (4, True, NavState.AUTO_LAND),
        (4, False, NavState.DESCEND),
        (5, True, NavState.AUTO_LOITER),
        (5, False, NavState.DESCEND),
        (6, True, NavState.TERMINATION),
        (7, True, None),
        (9, True, NavState.POSCTL),
    ],
)
def test_that_the_offboard_loss_action_falls_through_px4s_chain(
    act: int, pos: bool, expected: NavState | None
) -> None:
    assert offboard_loss_state(act, position_estimate=pos) is expected


def test_that_land_descends_at_land_speed_crawls_near_the_ground_and_disarms_into_the_previous_mode() -> None:
    v = vehicle()
    hover(v, 3.0)
    assert -v.x[2] > 1.8
    assert command(v, px4.land_command()) == ACCEPTED
    assert v.landed_state() is LandedState.LANDING
    run(v, 2.0)
    assert v.x[5] == pytest.approx(0.7, abs=0.1)  # NED down speed
    while -v.x[2] > 0.5:
        v.step(DT)
    run(v, 0.5)
    assert v.x[5] == pytest.approx(0.3, abs=0.05)  # MPC_LAND_CRWL below MPC_LAND_ALT3
    run(v, 12.0)
    assert not v.armed and v.landed
    assert px4.mode_of_heartbeat(v.heartbeat()) == px4.OFFBOARD  # SITL: back to the mode before Land
    assert v.heartbeat().system_status == dialect.MAV_STATE_UNINIT  # (and no setpoints for it)


def test_that_an_armed_vehicle_that_never_takes_off_disarms_after_spoolup_plus_com_disarm_prflt() -> None:
    v = vehicle(com_disarm_prflt=2.0)
    boot(v)
    assert command(v, px4.arm_command()) == ACCEPTED
    run(v, 2.9)
    assert v.armed
    run(v, 0.2)
    assert not v.armed and v.failsafe_events[-1] == "disarmed: auto preflight disarming"


def test_that_stick_modes_are_refused_armed_without_rc_and_disarm_is_refused_until_landed() -> None:
    v = vehicle()
    takeoff(v, 1.0)
    for mode in (px4.POSCTL, px4.MANUAL, px4.ALTCTL, px4.STABILIZED):
        assert command(v, px4.set_mode_command(mode)) == REJECTED
    assert command(v, px4.arm_command(False)) == REJECTED
    assert command(v, px4.arm_command(False, force=True)) == ACCEPTED


def test_that_unknown_commands_get_an_unsupported_ack_and_the_heartbeat_rate_cannot_be_changed() -> None:
    v = vehicle()
    assert command(v, px4.CommandLong(31000, (0.0,) * 7)) == dialect.MAV_RESULT_UNSUPPORTED
    hb = px4.set_message_interval_command(dialect.MAVLINK_MSG_ID_HEARTBEAT, 20.0)
    assert command(v, hb) == dialect.MAV_RESULT_FAILED
    assert command(v, px4.CommandLong(dialect.MAV_CMD_COMPONENT_ARM_DISARM, (3.0,) + (0.0,) * 6)) == (
        dialect.MAV_RESULT_UNSUPPORTED
    )


# --- ground, take-off and landing (SIH's ground, PX4's land detector) ---------------------------------------


def test_that_it_boots_a_fraction_of_a_millimetre_below_the_ground_as_sih_does() -> None:
    v = vehicle()
    run(v, 0.5)
    assert 0.0 < v.x[2] < 0.001 and v.grounded  # fell one step, then the ground held it
    assert np.all(v.x[3:6] == 0.0)
    assert v.truth_message().alt == 489399  # SITL at rest: 489399 mm for SIH_LOC_H0 = 489.4


def test_that_the_land_detector_says_in_air_once_offboard_thrust_exceeds_0_09_lifted_off_or_not() -> None:
    v = vehicle()
    takeoff(v, 0.1, thrust=0.0)
    run(v, 1.0, thrust=0.0)
    assert v.landed_state() is LandedState.ON_GROUND
    run(v, 0.1, thrust=0.3)  # below the hover thrust: still sitting on the ground
    assert v.grounded and v.landed_state() is LandedState.IN_AIR
    assert command(v, px4.arm_command(False)) == REJECTED  # not landed, not maybe landed


def test_that_the_land_detector_says_on_ground_2_s_after_the_thrust_drops_to_zero_on_the_ground() -> None:
    v = vehicle()
    takeoff(v, 0.1, thrust=0.3)
    run(v, 2.0, thrust=0.3)
    assert v.landed_state() is LandedState.IN_AIR
    run(v, 1.9, thrust=0.0)
    assert v.landed_state() is LandedState.IN_AIR  # maybe landed, then landed: 1 s each on the ground
    run(v, 0.2, thrust=0.0)
    assert v.landed_state() is LandedState.ON_GROUND
    run(v, 1.9, thrust=0.0)
    assert v.armed
    run(v, 0.2, thrust=0.0)
    assert not v.armed and v.failsafe_events[-1] == "disarmed: landing"  # COM_DISARM_LAND 2 s


def test_that_a_grounded_vehicle_tilts_with_the_attitude_loop_and_does_not_slide() -> None:
    v = vehicle()
    takeoff(v, 0.1, thrust=0.3)
    roll = math.radians(10.0)
    run(v, 1.0, thrust=0.3, euler_ned=(roll, 0.0, v.x[8]))
    assert v.grounded
    assert v.x[6] == pytest.approx(roll, abs=math.radians(1.0))  # SITL: 11.3 deg for 10 deg at 0.3
    assert np.all(v.x[3:6] == 0.0) and abs(v.x[1]) < 1e-9  # no sliding: the ground cancels all forces
    q = np.asarray(v.truth_message().attitude_quaternion)
    assert frames.quaternion_angle_between(q, frames.quaternion_from_euler(v.x[6:9])) < 1e-6


def test_that_without_thrust_there_is_no_torque_the_attitude_stays_and_the_rates_decay() -> None:
    v = vehicle()
    takeoff(v, 0.1, thrust=0.3)
    run(v, 1.0, thrust=0.3, euler_ned=(math.radians(10.0), 0.0, v.x[8]))
    run(v, 0.06, thrust=0.0, euler_ned=(0.0, 0.0, v.x[8]))  # the command reaches the plant after 50 ms
    roll, rate = v.x[6], v.x[9]
    run(v, 1.0, thrust=0.0, euler_ned=(0.0, 0.0, v.x[8]))  # a level setpoint, but no thrust to turn
    assert abs(v.x[6]) > 0.8 * abs(roll)  # does not level itself
    assert abs(v.x[9]) <= abs(rate) * math.exp(-1.0) + 1e-6  # SIH's angular damper: 1 s


def test_that_a_braking_descent_sinks_below_the_ground_stops_in_one_step_and_stays_there() -> None:
    v = vehicle()
    takeoff(v, 0.6, thrust=0.75)
    run(v, 0.5, thrust=0.2)  # fall back
    vz = v.x[5]
    while not v.grounded:
        vz = v.x[5]
        thrust = 0.6 if v.x[2] > -0.05 else 0.2  # brake just above the ground, like a controller would
        run(v, DT, thrust=thrust)
    assert v.x[2] > 0.0  # below the ground (SITL: 14-22 mm)
    assert v.physics.accel_ned[2] == pytest.approx(-vz / DT, rel=0.05)  # stopped in one step
    assert int(v.truth_message().zacc) == int(v.physics.accel_ned[2])  # the spike is in SIH's truth
    run(v, 0.2, thrust=0.2)  # the brake's thrust still in the 50 ms delay may lift it once more
    depth = v.x[2]
    run(v, 1.0, thrust=0.2)
    assert v.grounded and v.x[2] == depth > 0.0  # rests where it stopped: never pushed back up


# --- streams, parameters, truth -----------------------------------------------------------------------------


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
    # The daemon stops PX4 streams this vehicle never sends: accepted, as PX4 has them.
    assert command(v, px4.set_message_interval_command(dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.0)) == 0


def test_that_autopilot_version_and_params_answer_like_px4() -> None:
    v = vehicle()
    msg = _with_source(px4.request_message_command(dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION).message(1, 1))
    ack, version = v.handle(msg)
    assert ack.result == 0 and version.get_type() == "AUTOPILOT_VERSION"
    assert version.capabilities & dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    values = v.handle(_with_source(dialect.MAVLink_param_request_list_message(1, 1)))
    names = {p.param_id for p in values}
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER", "COM_SPOOLUP_TIME"} <= names
    (p,) = v.handle(_with_source(dialect.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.5, 9)))
    assert p.param_value == pytest.approx(2.5) and v.params.value("COM_OF_LOSS_T") == pytest.approx(2.5)


def test_that_timesync_requests_are_answered_with_the_vehicle_clock() -> None:
    v = vehicle()
    run(v, 0.5)
    (reply,) = v.handle(_with_source(dialect.MAVLink_timesync_message(0, 42)))
    assert reply.ts1 == 42 and reply.tc1 == pytest.approx(0.5e9, rel=0.01)


def test_that_truth_is_sih_shaped_no_timestamp_quantised_float32_origin_and_the_other_hemisphere() -> None:
    v = vehicle()
    run(v, 1.0)
    rest = v.truth_message()
    assert rest.time_usec == 0 and isinstance(rest.lat, int) and isinstance(rest.lon, int)
    assert list(rest.attitude_quaternion) == [-1.0, 0.0, 0.0, 0.0]  # SITL, disarmed: exactly that
    decimal = GeodeticOrigin()  # the SIH_LOC_* defaults as written: SIH holds them as float32
    gt = ground_truth_from_hil(rest, 0.0, decimal)
    np.testing.assert_allclose(gt.position_m, [0.015, 0.133, -0.001], atol=0.0015)  # SITL: 0.015, 0.133
    takeoff(v, 2.0)
    msg = v.truth_message()
    north, east = project_to_local(msg.lat * 1e-7, msg.lon * 1e-7, v.origin)
    assert north == pytest.approx(v.x[0], abs=0.012) and east == pytest.approx(v.x[1], abs=0.012)
    q = np.asarray(msg.attitude_quaternion)
    assert q[0] < 0.0
    assert frames.quaternion_angle_between(q, frames.quaternion_from_euler(v.x[6:9])) < 1e-6
    assert v.set_truth_interval(1e6 / 400.0) == 0 and v.truth_interval_s == pytest.approx(0.01)  # 100 Hz cap


def test_that_wind_from_the_scenario_pushes_the_ned_vehicle_the_enu_way() -> None:
    windy = msgspec.structs.replace(sih_quad_scenario(), wind=WindSpec(mean_m_s2=(0.5, 0.0, 0.0)))  # east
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


def test_that_the_attitude_estimate_error_is_gauss_markov_with_its_sigma_and_correlation_time() -> None:
    spec = AttitudeSensorSpec(estimate_error_deg=(1.0, 0.5), estimate_error_correlation_s=2.0)
    error = AttitudeEstimateError(spec, np.random.default_rng(1))
    samples = []
    for _ in range(100_000):  # 1000 s at 10 ms: ~500 correlation times
        error.step(0.01)
        samples.append(error.value_rad.copy())
    b = np.degrees(np.array(samples))
    assert b.std(axis=0) == pytest.approx([1.0, 0.5], rel=0.1)
    lag = 200  # 2 s: one correlation time
    rho = [float(np.corrcoef(b[:-lag, i], b[lag:, i])[0, 1]) for i in range(2)]
    assert rho == pytest.approx([math.exp(-1.0)] * 2, abs=0.08)


def test_that_the_autopilot_flies_its_attitude_estimate_and_reports_the_estimate_not_the_truth() -> None:
    # PX4's attitude controller drives its EKF2 estimate to the setpoint: with a tilt error b, a level
    # command leaves the vehicle tilted by -b while ATTITUDE (the estimate) says level. (A slow error here:
    # the attitude loop follows it with its lag.)
    base = sih_quad_scenario()
    attitude = msgspec.structs.replace(
        base.sensors.attitude, sigma_deg=0.0, estimate_error_deg=(1.5, 1.0), estimate_error_correlation_s=60.0
    )
    scenario = msgspec.structs.replace(base, sensors=msgspec.structs.replace(base.sensors, attitude=attitude))
    v = SimulatedVehicle(scenario, VehicleSimConfig(seed=2))
    hover(v, 1.0)
    tilts, reported, errors = [], [], []
    for _ in range(100):
        run(v, 0.05, thrust=0.49, euler_ned=(0.0, 0.0, v.x[8]))
        msg = v.surface._stream_message(dialect.MAVLINK_MSG_ID_ATTITUDE)
        assert msg is not None
        tilts.append(v.x[EUL][0:2].copy())
        reported.append((msg.roll, msg.pitch))
        errors.append(v.attitude_error.value_rad.copy())
    tilt, rep, err = (np.degrees(np.array(a)) for a in (tilts, reported, errors))
    assert float(np.abs(err).max()) > 0.5  # the error is there ...
    assert float(np.abs(tilt + err).max()) < 0.3  # ... the truth flies minus it (the loop lags a little)
    assert float(np.abs(rep).max()) < 0.3  # ... and the autopilot reports what it flew: level
