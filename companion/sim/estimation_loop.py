"""The estimator in the lockstep loop: simulated sensors -> EKF -> the state the controller flies on.

The composition the daemon will have, on the simulated clock: sensors sample the truth on the physics
clock, their messages arrive late (camera) or at once (attitude), the EKF takes them in order of validity
time (so attitude samples never force a replay; a late camera fix does), predicts to the control tick, and
records the command actually sent (normalised thrust mapped back to newtons through the current
hover-thrust estimate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion.config import (
    Config,
    attitude_measurement_covariance,
    ekf_initial_covariance,
    ekf_settings,
)
from companion.estimation import DIST, EstimatorHealth, ExtendedKalmanFilter
from companion.frames import wrap_angle
from companion.messages import AttitudeSample, PositionFix
from companion.sim.scenarios import Scenario
from companion.sim.sensors import SensorSuite
from companion.state import EUL, EUL_RATE, N_STATE, POS, VEL, YAW, VehicleState

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class EstimationRecord:
    """How the estimator did in one run: per-tick NEES (when recorded), per-update NIS, final health."""

    t_s: FloatArray
    #: (x - x_true)^T P^-1 (x - x_true) at each control tick (NaN when not recorded).
    nees: FloatArray
    #: Length of the state the NEES is taken over.
    n_state: int
    #: NIS of each position fix / attitude sample as it arrived (rejected ones included).
    position_nis: FloatArray
    attitude_nis: FloatArray
    #: Position estimate error |p_est - p_true| per tick, m, and the filter's claim (largest axis sigma).
    position_error_m: FloatArray
    position_sigma_m: FloatArray
    health: EstimatorHealth
    camera_dropped: int
    camera_outliers: int


def _validity_time(message: PositionFix | AttitudeSample) -> float:
    return message.t_s


class SimulatedEstimation:
    """Sensors + EKF for one lockstep run."""

    def __init__(
        self,
        scenario: Scenario,
        config: Config,
        rng: np.random.Generator,
        x_true0: FloatArray,
        u0: FloatArray,
        n_ticks: int,
        record_nees: bool = False,
    ) -> None:
        self.sensors = SensorSuite(scenario.sensors.camera, scenario.sensors.attitude, rng)
        settings = ekf_settings(config)
        P0 = ekf_initial_covariance(config)
        n = P0.shape[0]
        x0 = np.zeros(n)
        x0[:N_STATE] = x_true0
        # The initial estimate is off by a draw from P0, so the filter's initial claim is honest.
        x0 += np.linalg.cholesky(P0) @ rng.standard_normal(n)
        self.ekf = ExtendedKalmanFilter(settings, 0.0, x0, P0, u0)
        self.R_attitude = attitude_measurement_covariance(config)
        self.record_nees = record_nees
        #: The 12-element vector of the last estimate (eq. 10 layout).
        self.last_vector = x0[:N_STATE].copy()
        self._k = 0
        self._t = np.zeros(n_ticks)
        self._nees = np.full(n_ticks, math.nan)
        self._pos_err = np.full(n_ticks, math.nan)
        self._pos_sigma = np.full(n_ticks, math.nan)
        self._position_nis: list[float] = []
        self._attitude_nis: list[float] = []

    def sense(self, t_s: float, x_true: FloatArray) -> None:
        """Let the sensors sample the truth at t_s (a physics step)."""
        self.sensors.sample(t_s, x_true)

    def estimate(self, t_s: float, x_true: FloatArray, w_true: FloatArray | None = None) -> VehicleState:
        """Return the estimate at the control tick t_s after fusing everything that has arrived.

        ``w_true`` (the true external acceleration, m/s^2) is needed when NEES is recorded. The estimate's
        12-element vector is left in ``last_vector``.
        """
        ekf = self.ekf
        arrived = self.sensors.arrived(t_s)
        if len(arrived) > 1:
            arrived.sort(key=_validity_time)
        for message in arrived:
            if isinstance(message, AttitudeSample):
                ekf.update_attitude(message.t_s, message.euler_rad, message.body_rates_rad_s, self.R_attitude)
                self._attitude_nis.append(ekf.last_nis)
            else:
                ekf.update_position(message.t_s, message.position_m, message.covariance_m2)
                self._position_nis.append(ekf.last_nis)
        ekf.predict(t_s)
        x = ekf.x  # one copy; the state's vectors are views on it
        disturbance = x[DIST] if ekf.n > N_STATE else np.zeros(3)
        state = VehicleState(t_s, x[POS], x[VEL], x[EUL], x[EUL_RATE], disturbance)
        self.last_vector = x[:N_STATE]
        k = self._k
        if k < len(self._t):
            self._t[k] = t_s
            self._pos_err[k] = math.dist(x[:3].tolist(), x_true[:3].tolist())
            self._pos_sigma[k] = ekf.position_sigma_m()
            if self.record_nees:
                if w_true is None:
                    raise ValueError("recording NEES needs the true disturbance w_true")
                e = x.copy()
                e[:N_STATE] -= x_true
                if ekf.n > N_STATE:
                    e[DIST] -= w_true
                e[EUL.start + YAW] = float(wrap_angle(e[EUL.start + YAW]))
                self._nees[k] = float(e @ np.linalg.solve(ekf.P, e))
            self._k += 1
        return state

    def command_sent(self, t_s: float, u: FloatArray) -> None:
        """Record the input U (u1 in N as the filter believes it, angles in rad) issued at t_s."""
        self.ekf.set_input(t_s, u)

    def record(self) -> EstimationRecord:
        """Return the estimation record of the run so far."""
        k = self._k
        return EstimationRecord(
            t_s=self._t[:k].copy(),
            nees=self._nees[:k].copy(),
            n_state=self.ekf.n,
            position_nis=np.asarray(self._position_nis),
            attitude_nis=np.asarray(self._attitude_nis),
            position_error_m=self._pos_err[:k].copy(),
            position_sigma_m=self._pos_sigma[:k].copy(),
            health=self.ekf.health(),
            camera_dropped=self.sensors.camera.dropped,
            camera_outliers=self.sensors.camera.outliers,
        )
