"""The point-to-point transfer used for take-off and the move to a route's start."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.planning.transfer import ReferenceSequence, TransferReference

coord = st.floats(-5.0, 5.0)
point = st.tuples(coord, coord, st.floats(0.0, 3.0))


@given(point, point, st.floats(0.1, 2.0), st.floats(0.1, 2.0))
def test_that_a_transfer_stays_within_its_speed_and_acceleration_limits(a, b, v_max, a_max) -> None:  # type: ignore[no-untyped-def]
    ref = TransferReference.within_limits(a, b, v_max, a_max)
    t = np.linspace(0.0, ref.duration_s, 400)
    v = np.array([np.linalg.norm(ref.sample(x).velocity_m_s) for x in t])
    acc = np.array([np.linalg.norm(ref.sample(x).acceleration_m_s2) for x in t])
    assert v.max() <= v_max * (1 + 1e-6) and acc.max() <= a_max * (1 + 1e-6)
    assert np.allclose(ref.sample(0.0).position_m, a) and np.allclose(
        ref.sample(ref.duration_s).position_m, b
    )


def test_that_transfer_derivatives_are_consistent_and_vanish_at_both_ends() -> None:
    ref = TransferReference.within_limits((0, 0, 0), (1.0, -2.0, 1.5), 0.5, 0.5, 0.0, 1.0, 0.5)
    h = 1e-4
    for t in np.linspace(0.1, ref.duration_s - 0.1, 17):
        s0, sp, sm = ref.sample(t), ref.sample(t + h), ref.sample(t - h)
        assert np.allclose((sp.position_m - sm.position_m) / (2 * h), s0.velocity_m_s, atol=1e-6)
        assert np.allclose((sp.velocity_m_s - sm.velocity_m_s) / (2 * h), s0.acceleration_m_s2, atol=1e-6)
        assert np.allclose((sp.acceleration_m_s2 - sm.acceleration_m_s2) / (2 * h), s0.jerk_m_s3, atol=1e-5)
        assert np.allclose((sp.jerk_m_s3 - sm.jerk_m_s3) / (2 * h), s0.snap_m_s4, atol=1e-4)
        assert math.isclose((sp.yaw_rad - sm.yaw_rad) / (2 * h), s0.yaw_rate_rad_s, abs_tol=1e-6)
    for end in (ref.sample(0.0), ref.sample(ref.duration_s)):
        assert np.allclose(end.velocity_m_s, 0) and np.allclose(end.acceleration_m_s2, 0)
        assert np.allclose(end.jerk_m_s3, 0)


def test_that_yaw_turns_the_short_way() -> None:
    ref = TransferReference.within_limits(
        (0, 0, 1), (0, 0, 1), 1.0, 1.0, math.radians(170), math.radians(-170)
    )
    mid = ref.sample(ref.duration_s / 2)
    assert abs(abs(mid.yaw_rad) - math.pi) < 1e-9
    assert ref.sample(ref.duration_s / 4).yaw_rate_rad_s > 0


def test_that_a_sequence_flies_its_parts_in_order() -> None:
    a = TransferReference.within_limits((0, 0, 0), (0, 0, 1), 0.5, 0.5)
    b = TransferReference.within_limits((0, 0, 1), (1, 0, 1), 0.5, 0.5)
    seq = ReferenceSequence((a, b))
    assert math.isclose(seq.duration_s, a.duration_s + b.duration_s)
    assert np.allclose(seq.sample(a.duration_s * 0.999).position_m, [0, 0, 1], atol=1e-3)
    assert np.allclose(seq.sample(seq.duration_s + 5).position_m, [1, 0, 1])
    assert seq.sample(1.0).t_s == 1.0
