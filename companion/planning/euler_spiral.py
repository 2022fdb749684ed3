"""Euler-spiral (clothoid) geometry of one corner, from the Fresnel integrals (DESIGN.md section 2).

A clothoid is the curve whose curvature grows linearly with arc length: ``kappa(s) = kappa0 + sigma s``, so
its heading is quadratic in s and its position is a Fresnel integral. Flown at constant speed V the normal
acceleration ``V^2 kappa`` then changes linearly in time: the paper's "smooth change of g-force on turns".

A corner of deflection D joins two straight lines by a symmetric curve: a clothoid from curvature 0 up to
``kappa_peak``, optionally a circular arc at ``kappa_peak``, and the mirrored clothoid back down to 0.
In the corner's local frame (entry tangent point at the origin, entry direction +x, turning left):

* no normal-jerk limit: a pure pair at the curvature limit, each clothoid turning D/2:
  ``L = D / kappa_lim``, ``sigma = kappa_lim / L``;
* a normal-jerk limit j (curvature rate ``sigma_lim = j / V^3`` per metre): a pure pair
  ``L = sqrt(D / sigma_lim)`` while its peak ``sqrt(D sigma_lim) <= kappa_lim``; otherwise
  clothoid-arc-clothoid, spirals of length ``kappa_lim / sigma_lim`` and an arc of radius ``1 / kappa_lim``.

Set-back (tangent length from the vertex) and corner cut (distance from the vertex to the curve's midpoint):
pure pair ``T = X + Y tan(D/2)``, ``E = Y / cos(D/2)`` with (X, Y) the clothoid's end point; for
clothoid-arc-clothoid the shifted-arc formulas ``T = k + (R + p) tan(D/2)``, ``E = (R + p) / cos(D/2) - R``
with ``R = 1/kappa_peak``, the shift ``p = Y - R (1 - cos theta_s)`` and ``k = X - R sin theta_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.special import fresnel

FloatArray = npt.NDArray[np.float64]

#: Deflections below this are straight through (no curve is planned), rad.
STRAIGHT_THROUGH_RAD = 1e-9


def clothoid_point(s_m: npt.ArrayLike, sigma_1_m2: float) -> tuple[FloatArray, FloatArray]:
    """Return (x, y) in m of the standard clothoid (start at 0, heading 0, curvature sigma s) at arc length s.

    ``x = a C(s/a)``, ``y = a S(s/a)`` with ``a = sqrt(pi / sigma)`` (scipy's normalised Fresnel integrals
    ``C(z) = int_0^z cos(pi t^2 / 2) dt``); negative sigma mirrors the curve (turns right).
    """
    s = np.asarray(s_m, dtype=np.float64)
    if sigma_1_m2 == 0.0:
        return s.copy(), np.zeros_like(s)
    a = math.sqrt(math.pi / abs(sigma_1_m2))
    S, C = fresnel(s / a)
    return a * C, math.copysign(1.0, sigma_1_m2) * a * S


@dataclass(frozen=True)
class CornerShape:
    """The curve of each corner (arrays of shape (K,), one entry per deflection), turning left.

    Lengths in m, curvature in 1/m, sharpness (curvature per metre) in 1/m^2. A straight-through corner
    (D below :data:`STRAIGHT_THROUGH_RAD`) has every entry 0.
    """

    deflection_rad: FloatArray
    spiral_length_m: FloatArray
    arc_length_m: FloatArray
    peak_curvature_1_m: FloatArray
    sharpness_1_m2: FloatArray
    #: End point of the entry clothoid in the corner's local frame, m.
    spiral_end_x_m: FloatArray
    spiral_end_y_m: FloatArray
    setback_m: FloatArray
    corner_cut_m: FloatArray

    @property
    def has_arc(self) -> npt.NDArray[np.bool_]:
        """Return True where the corner is clothoid-arc-clothoid rather than a pure pair."""
        return np.asarray(self.arc_length_m > 0.0)

    @property
    def length_m(self) -> FloatArray:
        """Return the curve length of each corner, m."""
        return np.asarray(2.0 * self.spiral_length_m + self.arc_length_m)


def corner_shape(
    deflection_rad: npt.ArrayLike, curvature_limit_1_m: float, sharpness_limit_1_m2: float | None = None
) -> CornerShape:
    """Return the symmetric corner curve for each deflection D in [0, pi) (array, rad).

    ``curvature_limit_1_m`` is kappa_lim = n g / V^2; ``sharpness_limit_1_m2`` is sigma_lim = j / V^3, or None
    for no normal-jerk limit.
    """
    D = np.atleast_1d(np.asarray(deflection_rad, dtype=np.float64))
    kappa_lim = float(curvature_limit_1_m)
    turning = D >= STRAIGHT_THROUGH_RAD
    Dt = np.where(turning, D, 1.0)  # a safe stand-in where there is no curve
    if sharpness_limit_1_m2 is None:
        spiral = Dt / kappa_lim
        peak = np.full_like(Dt, kappa_lim)
        arc = np.zeros_like(Dt)
    else:
        sigma_lim = float(sharpness_limit_1_m2)
        pair_peak = np.sqrt(Dt * sigma_lim)
        pair = pair_peak <= kappa_lim
        spiral = np.where(pair, np.sqrt(Dt / sigma_lim), kappa_lim / sigma_lim)
        peak = np.where(pair, pair_peak, kappa_lim)
        # The arc turns what the two spirals leave: D - kappa_lim^2 / sigma_lim, at curvature kappa_lim.
        arc = np.where(pair, 0.0, np.maximum(Dt - kappa_lim * kappa_lim / sigma_lim, 0.0) / kappa_lim)
    sharpness = peak / spiral
    a = np.sqrt(np.pi / sharpness)
    S, C = fresnel(spiral / a)
    X, Y = a * C, a * S
    half = 0.5 * Dt
    tan_half, cos_half = np.tan(half), np.cos(half)
    # Pure pair: the clothoid ends on the bisector with heading D/2.
    T_pair = X + Y * tan_half
    E_pair = Y / cos_half
    # Clothoid-arc-clothoid: the arc of radius R is shifted inwards by p and along the tangent by k.
    theta_s = 0.5 * peak * spiral
    R = 1.0 / peak
    p = Y - R * (1.0 - np.cos(theta_s))
    k = X - R * np.sin(theta_s)
    T_cac = k + (R + p) * tan_half
    E_cac = (R + p) / cos_half - R
    with_arc = arc > 0.0
    T = np.where(with_arc, T_cac, T_pair)
    E = np.where(with_arc, E_cac, E_pair)

    def only_turning(x: FloatArray) -> FloatArray:
        return np.where(turning, x, 0.0)

    return CornerShape(
        deflection_rad=np.where(turning, D, 0.0),
        spiral_length_m=only_turning(spiral),
        arc_length_m=only_turning(arc),
        peak_curvature_1_m=only_turning(peak),
        sharpness_1_m2=only_turning(sharpness),
        spiral_end_x_m=only_turning(X),
        spiral_end_y_m=only_turning(Y),
        setback_m=only_turning(T),
        corner_cut_m=only_turning(E),
    )
