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
    #: Noise of the camera's roll and pitch per frame, rad, when the fix carries no pose sigma (or
    #: ``pose_sigma_scale`` is 0).
    camera_sigma_rad: float = math.radians(0.4)
    #: Per frame, the camera's noise is this times the fix's pose sigma (``PositionFix.attitude_sigma_rad``),
    #: at least ``min_camera_sigma_rad``: the error of a marker's tilt varies 10x over the image (measured
    #: for each camera setup, see configs/sitl.yaml); 0 uses ``camera_sigma_rad`` for every frame.
    pose_sigma_scale: float = 0.0
    min_camera_sigma_rad: float = math.radians(0.05)
    #: Uncertainty of a frame's capture time against the autopilot's clock, s: while the vehicle rotates at
    #: w rad/s it adds w times this to the camera's noise on that axis.
    timing_sigma_s: float = 0.0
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
        self._variance = (params.wander_sigma_rad**2, params.wander_sigma_rad**2)
        self._t_s = -math.inf
        #: Measurements refused by the gate in a row ((roll, pitch) bias, (roll, pitch) sigma each): a
        #: restart's evidence.
        self._gated: list[tuple[tuple[float, float], tuple[float, float]]] = []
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
        """Return the standard deviation of the estimate, rad (the larger of the two axes')."""
        return math.sqrt(max(self._variance))

    def restart(self) -> None:
        """Forget the bias: zero, with the autopilot's whole spread as its uncertainty."""
        self._bias = (0.0, 0.0)
        self._variance = (self.params.wander_sigma_rad**2, self.params.wander_sigma_rad**2)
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
        found = self._segment(t_s)
        if found is None:
            return None
        (r0, p0), (dr, dp), a = found
        return r0 + a * dr, p0 + a * dp

    def autopilot_rates_at(self, t_s: float) -> tuple[float, float]:
        """Return |d roll/dt|, |d pitch/dt| of the autopilot's attitude around t_s, rad/s (0 if unknown)."""
        i = bisect.bisect_right(self._times, t_s)
        i = min(max(i, 1), len(self._times) - 1)
        if i < 1:
            return 0.0, 0.0
        dt = self._times[i] - self._times[i - 1]
        (r0, p0), (r1, p1) = self._angles[i - 1], self._angles[i]
        return abs(wrap(r1 - r0)) / dt, abs(p1 - p0) / dt

    def _segment(self, t_s: float) -> tuple[tuple[float, float], tuple[float, float], float] | None:
        """Return the samples' segment around t_s: start angles, their change, and t_s's fraction of it."""
        times = self._times
        if not times or t_s < times[0] or t_s > times[-1] + self.params.max_extrapolation_s:
            return None
        i = bisect.bisect_right(times, t_s)
        if i >= len(times):
            return self._angles[-1], (0.0, 0.0), 0.0
        t0, t1 = times[i - 1], times[i]
        (r0, p0), (r1, p1) = self._angles[i - 1], self._angles[i]
        return (r0, p0), (wrap(r1 - r0), p1 - p0), (t_s - t0) / (t1 - t0)

    def camera_sigma_rad(self, t_s: float, pose_sigma_rad: float = math.nan) -> tuple[float, float]:
        """Return the camera's (roll, pitch) noise for a frame at t_s with this pose sigma, rad."""
        p = self.params
        base = p.camera_sigma_rad
        if p.pose_sigma_scale > 0.0 and math.isfinite(pose_sigma_rad):
            base = max(p.min_camera_sigma_rad, p.pose_sigma_scale * pose_sigma_rad)
        if p.timing_sigma_s <= 0.0:
            return base, base
        wr, wp = self.autopilot_rates_at(t_s)
        return math.hypot(base, wr * p.timing_sigma_s), math.hypot(base, wp * p.timing_sigma_s)

    def add_camera(
        self, t_s: float, roll_rad: float, pitch_rad: float, pose_sigma_rad: float = math.nan
    ) -> bool:
        """Fold in the camera's true (roll, pitch) at capture time t_s; return whether it was used.

        ``pose_sigma_rad``: the fix's own attitude sigma (:attr:`PositionFix.attitude_sigma_rad`), which
        scales this frame's noise when ``pose_sigma_scale`` is set.
        """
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
            a2 = math.exp(-2.0 * max(t_s - self._t_s, 0.0) / p.wander_correlation_s)
            spread = (1.0 - a2) * p.wander_sigma_rad**2
            self._variance = (a2 * self._variance[0] + spread, a2 * self._variance[1] + spread)
        self._t_s = max(self._t_s, t_s)  # predicted to here whether or not the gate lets this one in
        sigma = self.camera_sigma_rad(t_s, pose_sigma_rad)
        measured = (br, bp)
        s = (self._variance[0] + sigma[0] ** 2, self._variance[1] + sigma[1] ** 2)
        if any(abs(measured[i] - self._bias[i]) > p.gate_sigma * math.sqrt(s[i]) for i in (0, 1)):
            self.refused += 1
            self._gated.append((measured, sigma))
            if not self._gated_agree():
                return False
            self._restart_on_gated()
            self.refused -= 1  # this one is used after all
        else:
            kr, kp = self._variance[0] / s[0], self._variance[1] / s[1]
            b0, b1 = self._bias
            self._bias = (b0 + kr * (br - b0), b1 + kp * (bp - b1))
            self._variance = (self._variance[0] * (1.0 - kr), self._variance[1] * (1.0 - kp))
        self._gated.clear()
        self.accepted += 1
        return True

    def _restart_on_gated(self) -> None:
        """Restart at the gated run's inverse-variance mean (the bias really moved)."""
        bias, variance = [], []
        for axis in (0, 1):
            weights = [1.0 / (g[1][axis] ** 2) for g in self._gated]
            total = sum(weights)
            bias.append(sum(w * g[0][axis] for w, g in zip(weights, self._gated, strict=True)) / total)
            variance.append(1.0 / total)
        self._bias = (bias[0], bias[1])
        self._variance = (variance[0], variance[1])
        self.restarts += 1

    def _gated_agree(self) -> bool:
        """Return whether the last ``restart_after`` gated measurements each lie within the gate (of one
        camera measurement) of their mean."""
        n = self.params.restart_after
        del self._gated[:-n]
        if len(self._gated) < n:
            return False
        gate = self.params.gate_sigma
        for axis in (0, 1):
            mean = sum(g[0][axis] for g in self._gated) / n
            if any(abs(g[0][axis] - mean) > gate * g[1][axis] for g in self._gated):
                return False
        return True
