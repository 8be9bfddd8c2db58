"""Tests of stereo6d.trajectories: target-relative desired poses, the smooth start and the synthetic
trajectories; derivatives against central finite differences in t."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from stereo6d import se3
from stereo6d.conventions import wrap_angle
from stereo6d.errors import ConfigError, DegenerateGeometryError, ShapeError
from stereo6d.numdiff import numjac
from stereo6d.trajectories import (
    CircleTrajectory,
    ConstantTrajectory,
    RelativeToTarget,
    SmoothStart,
    TargetOffset,
    quintic_blend,
    relative_to_target,
)

H = 1e-5


def _diff(W_a: np.ndarray, W_b: np.ndarray) -> np.ndarray:
    """W_a - W_b with the angle part wrapped, so differences across +-pi stay small."""
    d = W_a - W_b
    d[3:] = wrap_angle(d[3:])
    return d


def _assert_derivatives(trajectory, t: float, rtol: float = 1e-6, atol: float = 1e-5):
    """W_dot against the central difference of W, W_ddot against that of W_dot."""
    W_m, W_dot_m, _ = trajectory(t - H)
    W_p, W_dot_p, _ = trajectory(t + H)
    _, W_dot, W_ddot = trajectory(t)
    np.testing.assert_allclose(W_dot, _diff(W_p, W_m) / (2 * H), rtol=rtol, atol=atol)
    np.testing.assert_allclose(W_ddot, (W_dot_p - W_dot_m) / (2 * H), rtol=rtol, atol=atol)


def _random_target(rng) -> CircleTrajectory:
    return CircleTrajectory(
        W_center=np.concatenate([rng.uniform(-200, 200, 2), [rng.uniform(3000, 5000)],
                                 rng.uniform(-0.6, 0.6, 2), [rng.uniform(-math.pi, math.pi)]]),
        radius_px=rng.uniform(20, 150), frequency_hz=rng.uniform(-0.5, 0.5),
        angle_amplitude=rng.uniform(0.0, 0.4, 3), angle_frequency_hz=rng.uniform(0.1, 0.6),
        phase_rad=rng.uniform(-math.pi, math.pi),
    )


def test_pinocchio_rpy_matches_se3_and_method_T():
    """The per-step pinocchio helpers use the same ZYX convention as se3 (scipy) and method.md's T."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        theta = rng.uniform([-math.pi, -1.4, -math.pi], [math.pi, 1.4, math.pi])
        R = se3.from_euler_zyx(theta)
        np.testing.assert_allclose(pin.rpy.rpyToMatrix(theta), R, atol=1e-14)
        np.testing.assert_allclose(pin.rpy.matrixToRpy(R), se3.euler_zyx(R), atol=1e-12)
        a, b, g = theta
        T = np.array([[math.cos(g) * math.cos(b), -math.sin(g), 0.0],
                      [math.sin(g) * math.cos(b), math.cos(g), 0.0],
                      [-math.sin(b), 0.0, 1.0]])
        np.testing.assert_allclose(pin.rpy.computeRpyJacobian(theta, pin.WORLD), T, atol=1e-14)
        # omega = T(theta) theta_dot is the visual-frame angular velocity: skew(omega) = R_dot R^T
        theta_dot = rng.normal(size=3)
        R_dot = numjac(lambda s: se3.from_euler_zyx(theta + s[0] * theta_dot).ravel(), np.zeros(1))
        R_dot = R_dot.reshape(3, 3)
        np.testing.assert_allclose(se3.skew(T @ theta_dot), R_dot @ R.T, atol=1e-8)


def test_relative_to_target_pose():
    rng = np.random.default_rng(1)
    for _ in range(30):
        W_t = np.concatenate([rng.uniform(-300, 300, 3), rng.uniform(-0.7, 0.7, 3)])
        offset = TargetOffset.from_euler_zyx(rng.uniform(-80, 80, 3), rng.uniform(-0.5, 0.5, 3))
        W_sd, W_sd_dot, W_sd_ddot = relative_to_target(W_t, np.zeros(6), np.zeros(6), offset)
        # oracle: scipy Rotation composition
        R_t = Rotation.from_euler("ZYX", W_t[[5, 4, 3]])
        R_sd = R_t * Rotation.from_matrix(offset.R_target_sd)
        # (scipy's apply rejects read-only arrays, hence the copy)
        np.testing.assert_allclose(W_sd[:3], W_t[:3] + R_t.apply(np.array(offset.p_target_sd)), atol=1e-10)
        np.testing.assert_allclose(se3.from_euler_zyx(W_sd[3:]), R_sd.as_matrix(), atol=1e-12)
        assert np.all(np.abs(W_sd[3:]) <= math.pi)
        np.testing.assert_array_equal(W_sd_dot, np.zeros(6))
        np.testing.assert_array_equal(W_sd_ddot, np.zeros(6))
    # zero offset reproduces the target
    W_t = np.array([1.0, 2.0, 3000.0, 0.1, 0.2, 0.3])
    W_dot = np.array([5.0, -4.0, 3.0, 0.2, -0.1, 0.3])
    W_sd, W_sd_dot, _ = relative_to_target(W_t, W_dot, np.zeros(6), TargetOffset(np.zeros(3), np.eye(3)))
    np.testing.assert_allclose(W_sd, W_t, atol=1e-12)
    np.testing.assert_allclose(W_sd_dot, W_dot, atol=1e-12)


def test_relative_to_target_derivatives_against_finite_differences():
    rng = np.random.default_rng(2)
    for _ in range(20):
        offset = TargetOffset.from_euler_zyx(rng.uniform(-100, 100, 3), rng.uniform(-0.6, 0.6, 3))
        trajectory = RelativeToTarget(_random_target(rng), offset)
        _assert_derivatives(trajectory, t=rng.uniform(0.0, 5.0))


def test_relative_to_target_is_invariant_to_a_rig_rotation():
    """Rotating the rig (the visual frame) by R_V turns target and desired pose alike:
    W_sd(R_V W_target) = R_V W_sd(W_target) (method.md §4)."""
    rng = np.random.default_rng(3)
    offset = TargetOffset.from_euler_zyx(np.array([50.0, -20.0, 10.0]), np.array([0.2, -0.3, 0.4]))
    for _ in range(10):
        W_t = np.concatenate([rng.uniform(-300, 300, 3), rng.uniform(-0.5, 0.5, 3)])
        R_V = se3.random_rotation(rng, max_angle=0.6)
        W_t_rig = np.concatenate([R_V @ W_t[:3], se3.euler_zyx(R_V @ se3.from_euler_zyx(W_t[3:]))])
        W_sd = relative_to_target(W_t, np.zeros(6), np.zeros(6), offset)[0]
        W_sd_rig = relative_to_target(W_t_rig, np.zeros(6), np.zeros(6), offset)[0]
        np.testing.assert_allclose(W_sd_rig[:3], R_V @ W_sd[:3], atol=1e-9)
        np.testing.assert_allclose(se3.from_euler_zyx(W_sd_rig[3:]), R_V @ se3.from_euler_zyx(W_sd[3:]),
                                   atol=1e-12)


def test_relative_to_target_raises_at_the_euler_singularity():
    offset = TargetOffset.from_euler_zyx(np.zeros(3), np.array([0.0, math.pi / 2, 0.0]))
    with pytest.raises(DegenerateGeometryError, match="cos beta"):
        relative_to_target(np.zeros(6), np.zeros(6), np.zeros(6), offset)


def test_quintic_blend():
    assert quintic_blend(0.0) == (0.0, 0.0, 0.0)
    assert quintic_blend(1.0) == (1.0, 0.0, 0.0)
    assert quintic_blend(-1.0) == (0.0, 0.0, 0.0) and quintic_blend(2.0) == (1.0, 0.0, 0.0)
    assert quintic_blend(0.5)[0] == pytest.approx(0.5)
    for tau in (0.1, 0.37, 0.8):
        d = numjac(lambda x: np.array(quintic_blend(x[0])), np.array([tau]))[:, 0]
        np.testing.assert_allclose(d[:2], quintic_blend(tau)[1:], rtol=1e-8)


def test_smooth_start_starts_at_rest_and_joins_the_trajectory():
    rng = np.random.default_rng(4)
    target = _random_target(rng)
    W_start = np.array([300.0, -200.0, 3500.0, 0.5, -0.4, 3.0])
    start = SmoothStart(W_start, target, t0=0.5, duration=1.5)
    W, W_dot, W_ddot = start(0.5)
    np.testing.assert_allclose(W, W_start, atol=1e-12)
    np.testing.assert_array_equal(W_dot, np.zeros(6))
    np.testing.assert_array_equal(W_ddot, np.zeros(6))
    np.testing.assert_allclose(start(0.0)[0], W_start)  # holds before t0
    (W, W_dot, W_ddot), (W_d, W_d_dot, W_d_ddot) = start(2.0 - 1e-9), target(2.0 - 1e-9)
    np.testing.assert_allclose(_diff(W, W_d), 0.0, atol=1e-6)  # joins in pose, velocity, acceleration
    np.testing.assert_allclose(W_dot, W_d_dot, atol=1e-5)
    np.testing.assert_allclose(W_ddot, W_d_ddot, atol=1e-4)
    for t in (2.0, 3.1):
        for a, b in zip(start(t), target(t)):
            np.testing.assert_array_equal(a, b)
    for t in rng.uniform(0.5, 2.0, 10):
        _assert_derivatives(start, t)


def test_smooth_start_takes_the_short_way_round():
    start = SmoothStart(np.array([0.0, 0.0, 3000.0, 0.0, 0.0, 3.0]),
                        ConstantTrajectory(np.array([0.0, 0.0, 3000.0, 0.0, 0.0, -3.0])), duration=1.0)
    gammas = np.array([start(t)[0][5] for t in np.linspace(0.0, 1.0, 21)])
    # from 3.0 to -3.0 through +-pi (0.28 rad), not through 0 (6 rad)
    assert np.all(np.abs(gammas) >= 3.0 - 1e-12)
    assert start(0.5)[1][5] > 0  # increasing yaw, across +pi
    assert start(1.0)[0][5] == pytest.approx(-3.0)


def test_constant_and_circle():
    W = np.array([10.0, 20.0, 3000.0, 0.1, 0.2, 3.5])
    const = ConstantTrajectory(W)
    W_c, W_dot, W_ddot = const(12.3)
    np.testing.assert_allclose(W_c[3:], [0.1, 0.2, 3.5 - 2 * math.pi])
    np.testing.assert_array_equal(W_dot, np.zeros(6))
    np.testing.assert_array_equal(W_ddot, np.zeros(6))
    W_c[0] = 1e6  # a copy: the trajectory is unchanged
    assert const(0.0)[0][0] == 10.0

    center = np.array([10.0, -20.0, 3000.0, 0.1, -0.2, 3.0])
    circle = CircleTrajectory(center, radius_px=80.0, frequency_hz=0.4,
                              angle_amplitude=np.array([0.1, 0.2, 0.5]), angle_frequency_hz=0.3)
    for t in np.linspace(0.0, 3.0, 13):
        W_t = circle(t)[0]
        assert np.linalg.norm(W_t[:2] - center[:2]) == pytest.approx(80.0)
        assert W_t[2] == center[2]
        assert np.all(np.abs(W_t[3:]) <= math.pi)  # yaw 3.0 +- 0.5 crosses pi and is wrapped
        _assert_derivatives(circle, t)
    np.testing.assert_allclose(circle(10.0)[0], circle(0.0)[0], atol=1e-9)  # periods 2.5 s and 10/3 s
    assert all(a.shape == (6,) for a in circle(0.7))


def test_frozen_and_validated():
    offset = TargetOffset(np.array([1.0, 2.0, 3.0]), np.eye(3))
    with pytest.raises(dataclasses.FrozenInstanceError):
        offset.p_target_sd = np.zeros(3)
    with pytest.raises(ValueError):
        offset.p_target_sd[0] = 5.0
    with pytest.raises(ShapeError, match="rotation block"):
        TargetOffset(np.zeros(3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ShapeError, match="W_target"):
        relative_to_target(np.zeros(5), np.zeros(6), np.zeros(6), offset)
    with pytest.raises(ConfigError, match="duration"):
        SmoothStart(np.zeros(6), ConstantTrajectory(np.zeros(6)), duration=0.0)
    with pytest.raises(ConfigError, match="radius_px"):
        CircleTrajectory(np.zeros(6), radius_px=-1.0, frequency_hz=1.0)
    with pytest.raises(ShapeError, match="angle_amplitude"):
        CircleTrajectory(np.zeros(6), radius_px=1.0, frequency_hz=1.0, angle_amplitude=np.zeros(2))
