"""The autopilot's tilt bias: how far its attitude estimate stands off the true attitude the camera sees.

PX4 flies the attitude *it estimates* to our setpoint, and the filter's Euler states follow that estimate
(the autopilot's ATTITUDE is what they fuse). On SIH, EKF2's roll and pitch stand off the truth by up to
1 deg on average over a flight and wander by 0.4-1.2 deg (std) with a 1/e time of 1.6-4 s (route A on PX4
v1.16, SIH truth), so the thrust points that far from where eq. 1 puts it: 0.1-0.2 m/s^2 of push that the
disturbance states could only follow with a random walk fast enough to chase the camera's noise as well.

The camera's marker pose carries the true attitude (0.16-0.45 deg per frame on the synthetic camera). The
autopilot's attitude at the frame's capture time less the camera's is a direct measurement of that bias.
Each axis is a scalar Kalman filter: the bias a first-order Gauss-Markov process (``wander_sigma_rad``,
``wander_correlation_s``: its variance grows towards that spread while nothing is seen, never beyond), the
camera's angle noisy by ``camera_sigma_rad``, measurements gated (a marker at the image's edge gave a pose
3.3 deg off). The estimate moves eq. 1's thrust axis to where the vehicle really points
(:func:`companion.estimation.models.transition`), and the control law cancels it like any other push
(:meth:`companion.estimation.ekf.ExtendedKalmanFilter.state`). A fixed tilt error of the camera's own
mounting reads as a bias too; the disturbance states then take up the push it leaves, as they did before.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

from companion.estimation.models import wrap


@dataclass(frozen=True)
class TiltBiasParams:
    """The bias's model, the camera's noise, and which measurements are believed."""

    #: Spread of the autopilot's tilt error (its stationary standard deviation per axis), rad.
    wander_sigma_rad: float = math.radians(1.0)
    #: Its correlation (1/e) time, s.
    wander_correlation_s: float = 3.0
    #: Noise of the camera's roll and pitch per frame (timing included), rad.
    camera_sigma_rad: float = math.radians(0.4)
    #: A measurement whose innovation exceeds this many standard deviations is refused.
    gate_sigma: float = 4.0
    #: After this many refused by the gate in a row that agree with each other (each within the gate of
    #: their mean), the estimate restarts at their mean (the bias really moved: EKF2 reset its attitude).
    restart_after: int = 10
    #: A measured bias beyond this is refused outright (a wrong pose, a decoy), rad.
    max_rad: float = math.radians(5.0)
    #: Autopilot attitude samples kept to interpolate at a frame's capture time, s.
    history_s: float = 0.5
    #: A capture time this far past the newest attitude sample still takes that sample, s.
    max_extrapolation_s: float = 0.02


class TiltBiasEstimator:
    """The autopilot's (roll, pitch) less the camera's, filtered over time (see the module docstring).

    Pure: times are passed in. Feed it the autopilot's attitude samples as they arrive and the camera's
    attitude of each fix the position filter accepted; :meth:`restart` at lift-off (on the ground the legs,
    not the thrust, hold the vehicle's tilt).
    """

    def __init__(self, params: TiltBiasParams) -> None:
        self.params = params
        self._times: deque[float] = deque()
        self._angles: deque[tuple[float, float]] = deque()
        self._bias = (0.0, 0.0)
        self._variance = params.wander_sigma_rad**2
        self._t_s = -math.inf
        #: Measurements refused by the gate in a row (roll, pitch bias each): a restart's evidence.
        self._gated: list[tuple[float, float]] = []
        #: Camera attitudes used / refused (no autopilot sample at their time, beyond max_rad or the gate),
        #: and restarts on a run of gated ones that agreed.
        self.accepted = 0
        self.refused = 0
        self.restarts = 0

    @property
    def bias_rad(self) -> tuple[float, float]:
        """Return the estimated bias (roll, pitch): the autopilot's attitude less the true one, rad."""
        return self._bias

    @property
    def sigma_rad(self) -> float:
        """Return the standard deviation of the estimate per axis, rad."""
        return math.sqrt(self._variance)

    def restart(self) -> None:
        """Forget the bias: zero, with the autopilot's whole spread as its uncertainty."""
        self._bias = (0.0, 0.0)
        self._variance = self.params.wander_sigma_rad**2
        self._t_s = -math.inf
        self._gated.clear()

    def add_attitude(self, t_s: float, roll_rad: float, pitch_rad: float) -> None:
        """Record an autopilot attitude sample valid at t_s (samples older than the newest are ignored)."""
        if not math.isfinite(t_s + roll_rad + pitch_rad) or (self._times and t_s <= self._times[-1]):
            return
        self._times.append(t_s)
        self._angles.append((roll_rad, pitch_rad))
        horizon = t_s - self.params.history_s
        while len(self._times) > 2 and self._times[1] <= horizon:
            self._times.popleft()
            self._angles.popleft()

    def autopilot_at(self, t_s: float) -> tuple[float, float] | None:
        """Return the autopilot's (roll, pitch) at t_s, rad, interpolated; None outside the samples kept."""
        times = self._times
        if not times or t_s < times[0] or t_s > times[-1] + self.params.max_extrapolation_s:
            return None
        i = bisect.bisect_right(times, t_s)
        if i >= len(times):
            return self._angles[-1]
        t0, t1 = times[i - 1], times[i]
        (r0, p0), (r1, p1) = self._angles[i - 1], self._angles[i]
        a = (t_s - t0) / (t1 - t0)
        return r0 + a * wrap(r1 - r0), p0 + a * (p1 - p0)

    def add_camera(self, t_s: float, roll_rad: float, pitch_rad: float) -> bool:
        """Fold in the camera's true (roll, pitch) at capture time t_s; return whether it was used."""
        ap = self.autopilot_at(t_s) if math.isfinite(t_s + roll_rad + pitch_rad) else None
        if ap is None:
            self.refused += 1
            return False
        br, bp = wrap(ap[0] - roll_rad), wrap(ap[1] - pitch_rad)
        p = self.params
        if abs(br) > p.max_rad or abs(bp) > p.max_rad:
            self.refused += 1
            return False
        # The Gauss-Markov prediction over the time since the last camera attitude: the variance relaxes to
        # the spread (an out-of-order frame adds nothing); the mean is kept (EKF2's error has a mean too).
        if self._t_s > -math.inf:
            a = math.exp(-max(t_s - self._t_s, 0.0) / p.wander_correlation_s)
            self._variance = a * a * self._variance + (1.0 - a * a) * p.wander_sigma_rad**2
        self._t_s = max(self._t_s, t_s)  # predicted to here whether or not the gate lets this one in
        r = p.camera_sigma_rad**2
        s = self._variance + r
        limit = p.gate_sigma * math.sqrt(s)
        if abs(br - self._bias[0]) > limit or abs(bp - self._bias[1]) > limit:
            self.refused += 1
            self._gated.append((br, bp))
            if not self._gated_agree():
                return False
            n = len(self._gated)
            self._bias = (sum(b[0] for b in self._gated) / n, sum(b[1] for b in self._gated) / n)
            self._variance = r / n
            self.restarts += 1
            self.refused -= 1  # this one is used after all
        else:
            k = self._variance / s
            self._bias = (self._bias[0] + k * (br - self._bias[0]), self._bias[1] + k * (bp - self._bias[1]))
            self._variance *= 1.0 - k
        self._gated.clear()
        self.accepted += 1
        return True

    def _gated_agree(self) -> bool:
        """Return whether the last ``restart_after`` gated measurements each lie within the gate (of one
        camera measurement) of their mean."""
        n = self.params.restart_after
        del self._gated[:-n]
        if len(self._gated) < n:
            return False
        limit = self.params.gate_sigma * self.params.camera_sigma_rad
        for axis in (0, 1):
            values = [b[axis] for b in self._gated]
            mean = sum(values) / n
            if max(abs(v - mean) for v in values) > limit:
                return False
        return True
