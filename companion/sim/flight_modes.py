"""What the simulated vehicle flies in each mode: PX4's own controllers, simplified, and OFFBOARD's setpoint.

Returns the plant input ``[u1_N, roll_ref, pitch_ref, yaw_ref]`` (FRD in NED) with the normalised thrust
setpoint and the control flags the land detector reads. What follows PX4 (v1.16):

* OFFBOARD flies the last attitude + thrust setpoint received *in* OFFBOARD (the mavlink receiver
  publishes it only then); until the first one, the previous mode's command stays.
* Without sticks (no RC) PX4's Position/Altitude flight tasks cannot run and the flight mode manager
  flies its Descend task: level, straight down at MPC_LAND_SPEED (SITL after offboard loss: POSCTL
  reported, 0.58 m/s down after 1.4 s, no horizontal braking). With sticks (``rc_available``, centred)
  Position holds position, Altitude holds altitude, Manual/Stabilized hold level at hover throttle.
* Hold holds where it was entered; Land lands where it was commanded at MPC_LAND_SPEED, at MPC_LAND_CRWL
  below MPC_LAND_ALT3 while SIH's range sensor reads (SITL touched down at 0.27 m/s and said landed 4.0 s
  later); Descend descends level; Return flies home at its altitude, then lands.
* Vertical control is PX4's velocity loop (MPC_Z_P 1, MPC_Z_VEL_P_ACC 4, MPC_Z_VEL_I_ACC 2); on the
  ground (mc_pos_control): once flying, the land detector's ground contact cuts the thrust to MPC_THR_MIN
  and clears the integrator; landed, the thrust is zero (idle). Horizontal control is a PD with drag
  compensation (PX4's integrator does that job).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion import frames
from companion.dynamics import PlantParams
from companion.sim.failsafe import NavState
from companion.sim.land_detector import LandDetector
from companion.sim.px4_params import Px4Params
from companion.state import POS, VEL

FloatArray = npt.NDArray[np.float64]

_MAX_TILT_RAD = math.radians(35.0)
#: PX4 defaults: MPC_Z_P, MPC_Z_VEL_P_ACC, MPC_Z_VEL_I_ACC, MPC_Z_VEL_MAX_UP / DN.
_Z_P = 1.0
_Z_VEL_P = 4.0
_Z_VEL_I = 2.0
_Z_VEL_MAX_UP = 3.0
_Z_VEL_MAX_DN = 1.5
_RTL_ARRIVED_M = 0.5
_STICK_MODES = (NavState.MANUAL, NavState.STAB, NavState.ALTCTL, NavState.POSCTL)


@dataclass(frozen=True)
class OffboardSetpoint:
    """An attitude + thrust setpoint as PX4's mavlink receiver keeps it (FRD in NED, thrust in [0, 1])."""

    t_s: float
    q: tuple[float, float, float, float]
    thrust: float
    type_mask: int


@dataclass(frozen=True)
class ModeCommand:
    """The plant input of a mode and what the land detector reads of it."""

    u: FloatArray
    #: vehicle_thrust_setpoint, normalised [0, 1].
    thrust: float
    climb_rate_control: bool
    #: The commanded downward velocity, m/s (NaN where the mode commands none).
    velocity_setpoint_down_m_s: float


class FlightModes:
    """PX4's per-mode control of the simulated vehicle; ``command`` once per physics step."""

    def __init__(
        self,
        plant: PlantParams,
        hover_thrust: float,
        params: Px4Params,
        *,
        rc_available: bool,
        position_estimate: bool,
        x0: FloatArray,
    ) -> None:
        self.plant = plant
        self.hover_thrust = hover_thrust
        self.params = params
        self.rc_available = rc_available
        self.position_estimate = position_estimate
        self.hold_ned = x0[POS].copy()
        self.hold_yaw = float(x0[8])
        self._state: NavState | None = None
        self._z_integral = 0.0
        self._rtl_landing = False
        self._last = ModeCommand(np.array([0.0, 0.0, 0.0, float(x0[8])]), 0.0, False, math.nan)
        #: The setpoint OFFBOARD flies (received while in OFFBOARD).
        self.offboard_setpoint: OffboardSetpoint | None = None

    @property
    def rtl_landing(self) -> bool:
        """Return True while Return is in its landing phase (EXTENDED_SYS_STATE says LANDING)."""
        return self._state is NavState.AUTO_RTL and self._rtl_landing

    def _enter(self, state: NavState, x: FloatArray) -> None:
        self._state = state
        self.hold_ned = x[POS].copy()
        self.hold_yaw = float(x[8])
        self._z_integral = 0.0
        self._rtl_landing = False
        if state is NavState.OFFBOARD:
            self.offboard_setpoint = None

    def command(
        self,
        dt_s: float,
        state: NavState,
        armed: bool,
        x: FloatArray,
        land: LandDetector,
        home_ned: FloatArray,
    ) -> ModeCommand:
        """Return the command of ``state`` for the true state ``x`` (NED)."""
        if state is not self._state:
            self._enter(state, x)
        cmd = self._command(dt_s, state, armed, x, land, home_ned)
        self._last = cmd
        return cmd

    def _thrust_of(self, u1_n: float) -> float:
        return u1_n / (self.plant.mass_kg * self.plant.gravity_m_s2) * self.hover_thrust

    def _command(
        self,
        dt_s: float,
        state: NavState,
        armed: bool,
        x: FloatArray,
        land: LandDetector,
        home_ned: FloatArray,
    ) -> ModeCommand:
        m, g = self.plant.mass_kg, self.plant.gravity_m_s2
        yaw_now = float(x[8])
        idle = ModeCommand(np.array([0.0, 0.0, 0.0, yaw_now]), 0.0, True, math.nan)
        if not armed or state is NavState.TERMINATION:
            return ModeCommand(idle.u, 0.0, False, math.nan)
        if state is NavState.OFFBOARD:
            sp = self.offboard_setpoint
            if sp is None:
                return ModeCommand(self._last.u, self._last.thrust, False, math.nan)
            euler = frames.euler_from_quaternion(np.asarray(sp.q))
            thrust_n = sp.thrust / self.hover_thrust * m * g
            return ModeCommand(np.array([thrust_n, euler[0], euler[1], euler[2]]), sp.thrust, False, math.nan)
        if state in (NavState.MANUAL, NavState.STAB) and self.rc_available:
            # Centred sticks: level attitude, hover throttle (manual thrust: no climb-rate control).
            return ModeCommand(np.array([m * g, 0.0, 0.0, self.hold_yaw]), self.hover_thrust, False, math.nan)
        if land.landed:
            return idle  # mc_pos_control: not taken off, no thrust
        land_speed = self.params.value("MPC_LAND_SPEED")
        target = self.hold_ned.copy()
        v_down_sp: float | None = None
        hold_xy = self.position_estimate
        if state in _STICK_MODES and not self.rc_available:
            v_down_sp, hold_xy = land_speed, False  # the Descend flight task
        elif state is NavState.ALTCTL:
            hold_xy = False
        elif state is NavState.DESCEND:
            v_down_sp, hold_xy = land_speed, False
        elif state is NavState.AUTO_LAND:
            v_down_sp = self._land_speed(x)
        elif state is NavState.AUTO_RTL:
            target[0:2] = home_ned[0:2]
            if np.linalg.norm(x[0:2] - home_ned[0:2]) < _RTL_ARRIVED_M:
                self._rtl_landing = True
            if self._rtl_landing:
                v_down_sp = self._land_speed(x)
        u = self._position_control(dt_s, x, target, v_down_sp, hold_xy)
        if land.ground_contact:
            # Flying with ground contact: mc_pos_control commands minimum thrust and stops integrating.
            self._z_integral = 0.0
            u[0] = self.params.value("MPC_THR_MIN") / self.hover_thrust * m * g
        v_sp = v_down_sp if v_down_sp is not None else math.nan
        return ModeCommand(u, self._thrust_of(float(u[0])), True, v_sp)

    def _land_speed(self, x: FloatArray) -> float:
        # Crawl needs a valid range reading (FlightTaskAuto): SIH's sensor reads nothing valid at or below
        # the ground, so after touchdown the setpoint is MPC_LAND_SPEED again, which winds the thrust down.
        p = self.params
        height = -float(x[2])
        crawl = 0.0 < height <= p.value("MPC_LAND_ALT3")
        return p.value("MPC_LAND_CRWL") if crawl else p.value("MPC_LAND_SPEED")

    def _position_control(
        self, dt_s: float, x: FloatArray, target_ned: FloatArray, v_down_sp: float | None, hold_xy: bool
    ) -> FloatArray:
        m, g = self.plant.mass_kg, self.plant.gravity_m_s2
        p, v = x[POS], x[VEL]
        a = np.zeros(3)
        if hold_xy:
            a[0:2] = 1.5 * (target_ned[0:2] - p[0:2]) - 2.0 * v[0:2]
            n = float(np.linalg.norm(a[0:2]))
            if n > 3.0:
                a[0:2] *= 3.0 / n
            # Cancel the linear drag (PX4's velocity controller does it with its integrator).
            a[0:2] += (self.plant.drag_n_per_m_s / m) * v[0:2]
        # Otherwise level: Altitude with centred sticks and the Descend task do not brake a drift.
        if v_down_sp is None:
            v_down_sp = min(max(_Z_P * (target_ned[2] - p[2]), -_Z_VEL_MAX_UP), _Z_VEL_MAX_DN)
        err = v_down_sp - v[2]
        self._z_integral = min(max(self._z_integral + err * dt_s, -2.0), 2.0)
        a[2] = min(max(_Z_VEL_P * err + _Z_VEL_I * self._z_integral, -g), 4.0)
        # Body z (FRD, down) must oppose the specific force a - g e_down (eq. 1 in NED).
        b = -(a - np.array([0.0, 0.0, g]))
        u1 = m * float(np.linalg.norm(b))
        yaw = self.hold_yaw
        cy, sy = math.cos(yaw), math.sin(yaw)
        bx = cy * b[0] + sy * b[1]
        by = -sy * b[0] + cy * b[1]
        norm = max(float(np.linalg.norm(b)), 1e-9)
        roll = math.asin(min(max(-by / norm, -1.0), 1.0))
        pitch = math.atan2(bx, b[2])
        roll = min(max(roll, -_MAX_TILT_RAD), _MAX_TILT_RAD)
        pitch = min(max(pitch, -_MAX_TILT_RAD), _MAX_TILT_RAD)
        return np.array([u1, roll, pitch, yaw])
