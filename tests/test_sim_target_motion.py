"""Tests of sim.target_motion: scripted target trajectories."""

import numpy as np
import pytest

from sim.target_motion import CircleTarget, LineTarget, SmoothRandomTarget, StaticTarget
from stereo6d import se3
from stereo6d.errors import ConfigError

T0 = se3.make_T(se3.exp_so3([0.1, 0.2, 0.3]), [0.4, 0.2, 0.3])


def test_static_and_line():
    np.testing.assert_allclose(StaticTarget(T0)(5.0), T0)
    static = StaticTarget(T0)
    assert static(0.0) is static(5.0) and not static(0.0).flags.writeable  # one read-only pose
    assert T0.flags.writeable  # a copy: the caller's array is left alone
    line = LineTarget(T0, [0.4, 0.0, 0.3], t_start=1.0, duration=2.0)
    np.testing.assert_allclose(line(0.5), T0)
    np.testing.assert_allclose(line(2.0)[:3, 3], [0.4, 0.1, 0.3])
    np.testing.assert_allclose(line(9.0)[:3, 3], [0.4, 0.0, 0.3])
    np.testing.assert_allclose(line(2.0)[:3, :3], T0[:3, :3])
    with pytest.raises(ConfigError):
        LineTarget(T0, [0, 0, 0], duration=0.0)


def test_circle_radius_period_and_plane():
    c = CircleTarget(T0, radius_m=0.05, period_s=4.0, normal_b=[1.0, 0.0, 0.0])
    ts = np.linspace(0.0, 4.0, 41)
    P = np.array([c(t)[:3, 3] for t in ts])
    np.testing.assert_allclose(P[0], T0[:3, 3])
    np.testing.assert_allclose(P[-1], T0[:3, 3], atol=1e-12)
    centre = P[:-1].mean(axis=0)
    np.testing.assert_allclose(np.linalg.norm(P - centre, axis=1), 0.05, atol=1e-3)
    np.testing.assert_allclose(P[:, 0], T0[0, 3])  # in the plane normal to x
    with pytest.raises(ConfigError):
        CircleTarget(T0, normal_b=[0.0, 0.0, 0.0])


def test_smooth_random_is_seeded_bounded_and_starts_at_rest_pose():
    a = SmoothRandomTarget(T0, np.random.default_rng(4), amplitude_m=0.05, amplitude_rad=0.1)
    b = SmoothRandomTarget(T0, np.random.default_rng(4), amplitude_m=0.05, amplitude_rad=0.1)
    np.testing.assert_allclose(a(0.0), T0, atol=1e-12)
    for t in np.linspace(0.0, 30.0, 61):
        np.testing.assert_array_equal(a(t), b(t))
        dp, angle = se3.pose_error(a(t), T0)
        assert dp <= 2 * 0.05 * np.sqrt(3) and angle <= 2 * 0.1 * np.sqrt(3)
    assert se3.pose_error(a(5.0), T0)[0] > 1e-3
