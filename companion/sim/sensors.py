"""Simulated sensors for the lockstep simulation: camera marker fixes and the autopilot's attitude telemetry.

Each sensor samples the true state at its own rate (on the physics clock), adds seeded noise and delivers
its message when it *arrives* (capture time + latency), as the daemon would receive it. The camera also
produces dropout bursts (random and scheduled) and outliers (random and scheduled), so that the estimator's
gating and its riding through a dropout are exercised.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
import numpy.typing as npt

from companion.estimation.models import Z_BODY_RATES, Z_EULER, attitude_measurement
from companion.frames import wrap_angle
from companion.messages import AttitudeSample, PositionFix
from companion.sim.scenarios import AttitudeSensorSpec, CameraSensorSpec
from companion.state import POS

FloatArray = npt.NDArray[np.float64]

#: Samples due within this of a physics step are taken on it, s (float round-off of k h).
_EPS_S = 1e-9


class CameraSensor:
    """Marker position fixes: sigma per axis, a rate, a latency (+ jitter), dropout bursts and outliers."""

    def __init__(self, spec: CameraSensorSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        self.period_s = 1.0 / spec.rate_hz
        self.next_s = 0.0
        self._seq = 0
        self._dropout_until_s = -math.inf
        self._outliers_due = sorted(spec.outliers_at_s)
        self.covariance_m2 = np.eye(3) * spec.sigma_m**2
        #: Fixes not produced because of a dropout; fixes made outliers.
        self.dropped = 0
        self.outliers = 0

    def _in_dropout(self, t_s: float) -> bool:
        if any(start <= t_s < start + duration for start, duration in self.spec.dropouts_s):
            return True
        if self.spec.dropout_rate_hz > 0.0:
            if t_s < self._dropout_until_s:
                return True
            # A burst starts in this frame period with probability rate * period (Poisson bursts).
            if self.rng.random() < self.spec.dropout_rate_hz * self.period_s:
                self._dropout_until_s = t_s + self.spec.dropout_duration_s
                return True
        return False

    def sample(self, t_s: float, x_true: FloatArray) -> list[tuple[float, PositionFix]]:
        """Return the (arrival time, fix) pairs captured at t_s (none unless a frame is due and seen)."""
        if t_s + _EPS_S < self.next_s:
            return []
        self.next_s += self.period_s
        self._seq += 1
        if self._in_dropout(t_s):
            self.dropped += 1
            return []
        p = x_true[POS] + self.spec.sigma_m * self.rng.standard_normal(3)
        outlier = self.spec.outlier_probability > 0.0 and self.rng.random() < self.spec.outlier_probability
        if self._outliers_due and self._outliers_due[0] <= t_s + _EPS_S:
            self._outliers_due.pop(0)
            outlier = True
        if outlier:
            direction = self.rng.standard_normal(3)
            p = p + self.spec.outlier_m * direction / np.linalg.norm(direction)
            self.outliers += 1
        latency = self.spec.latency_s
        if self.spec.latency_jitter_s > 0.0:
            latency = max(
                0.0, latency + self.rng.uniform(-self.spec.latency_jitter_s, self.spec.latency_jitter_s)
            )
        fix = PositionFix(t_s=t_s, position_m=p, covariance_m2=self.covariance_m2, frame_seq=self._seq)
        return [(t_s + latency, fix)]


class AttitudeSensor:
    """The autopilot's attitude (Z-Y-X Euler, ENU/FLU) and body rates, with noise, at a fixed rate."""

    def __init__(self, spec: AttitudeSensorSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        self.period_s = 1.0 / spec.rate_hz
        self.next_s = 0.0
        self._sigmas = np.array([math.radians(spec.sigma_deg)] * 3 + [spec.rate_sigma_rad_s] * 3)

    def sample(self, t_s: float, x_true: FloatArray) -> list[tuple[float, AttitudeSample]]:
        """Return the (arrival time, sample) pairs taken at t_s (none unless one is due); no latency."""
        if t_s + _EPS_S < self.next_s:
            return []
        self.next_s += self.period_s
        z = attitude_measurement(x_true)  # [euler, body rates = frames.body_rates_from_euler_rates]
        z += self._sigmas * self.rng.standard_normal(6)
        sample = AttitudeSample(t_s=t_s, euler_rad=wrap_angle(z[Z_EULER]), body_rates_rad_s=z[Z_BODY_RATES])
        return [(t_s, sample)]


class AttitudeEstimateError:
    """The autopilot's attitude estimate error (roll, pitch; rad): first-order Gauss-Markov per axis.

    ``b' = -b / tau + sigma sqrt(2 / tau) w``, stepped exactly (its stationary standard deviation is sigma);
    it starts drawn from the stationary distribution, as a filter that has run since boot would be.
    """

    def __init__(self, spec: AttitudeSensorSpec, rng: np.random.Generator) -> None:
        self.sigma_rad = np.radians(np.asarray(spec.estimate_error_deg, dtype=np.float64))
        self.tau_s = spec.estimate_error_correlation_s
        self.rng = rng
        self.enabled = bool(np.any(self.sigma_rad > 0.0))
        self.value_rad = self.sigma_rad * rng.standard_normal(2) if self.enabled else np.zeros(2)

    def step(self, dt_s: float) -> None:
        """Advance the error by ``dt_s``."""
        if not self.enabled:
            return
        a = math.exp(-dt_s / self.tau_s)
        kick = self.sigma_rad * math.sqrt(1.0 - a * a) * self.rng.standard_normal(2)
        self.value_rad = a * self.value_rad + kick


class SensorSuite:
    """Both sensors and the messages in flight, delivered in arrival order."""

    def __init__(
        self, camera: CameraSensorSpec, attitude: AttitudeSensorSpec, rng: np.random.Generator
    ) -> None:
        self.camera = CameraSensor(camera, rng)
        self.attitude = AttitudeSensor(attitude, rng)
        # (arrival time, sequence number, message): plain tuples compare in C; the sequence number breaks ties
        # in sampling order and keeps the messages themselves out of the comparison.
        self._in_flight: list[tuple[float, int, PositionFix | AttitudeSample]] = []
        self._seq = 0

    def sample(self, t_s: float, x_true: FloatArray) -> None:
        """Let every sensor that is due sample the true state at t_s."""
        camera_due = t_s + _EPS_S >= self.camera.next_s
        attitude_due = t_s + _EPS_S >= self.attitude.next_s
        if not (camera_due or attitude_due):  # most physics steps
            return
        due: list[tuple[float, PositionFix | AttitudeSample]] = []
        if camera_due:
            due += self.camera.sample(t_s, x_true)
        if attitude_due:
            due += self.attitude.sample(t_s, x_true)
        for arrival, message in due:
            self._seq += 1
            heapq.heappush(self._in_flight, (arrival, self._seq, message))

    def arrived(self, t_s: float) -> list[PositionFix | AttitudeSample]:
        """Return the messages that have arrived by t_s, in arrival order."""
        out: list[PositionFix | AttitudeSample] = []
        in_flight = self._in_flight
        while in_flight and in_flight[0][0] <= t_s + _EPS_S:
            out.append(heapq.heappop(in_flight)[2])
        return out
