"""The pose resolution of a stereo-seen marker: against a Monte Carlo of noisy pixels fitted by an
independent least-squares solver (scipy), and the thresholds that follow from it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError
from stereo6d.resolution import pose_resolution, resolution_thresholds
from stereo6d.stereo import StereoRig

RIG = StereoRig.rectified(PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480), 0.12)
T_B_CL = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
P_EE = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
T_B_EE = T_B_CL @ se3.make_T(se3.exp_so3([np.pi - 0.3, 0.2, 0.1]), [0.05, -0.03, 1.0])


def _pixels(T_b_ee: np.ndarray) -> np.ndarray:
    P_cl = se3.transform_points(se3.inv(T_B_CL) @ T_b_ee, P_EE)
    uv_l, uv_r = RIG.project(P_cl)
    return np.concatenate([uv_l.ravel(), uv_r.ravel()])


def test_the_resolution_is_the_spread_of_a_least_squares_pose():
    sigma = 0.3
    res = pose_resolution(RIG, T_B_CL, P_EE, T_B_EE, sigma)
    rng = np.random.default_rng(4)
    s_true = _pixels(T_B_EE)
    c_true = se3.transform_points(T_B_EE, P_EE).mean(axis=0)
    errors = []
    for _ in range(300):
        s = s_true + rng.normal(0.0, sigma, s_true.shape)

        def residual(x):  # the twist of the centroid and the rotation, base frame
            R = se3.exp_so3(x[3:]) @ T_B_EE[:3, :3]
            T = se3.make_T(R, c_true + x[:3] - R @ P_EE.mean(axis=0))
            return _pixels(T) - s

        x = least_squares(residual, np.zeros(6), xtol=1e-12, ftol=1e-12).x
        errors.append(x)
    errors = np.array(errors)
    worst_position = math.sqrt(np.linalg.eigvalsh(np.cov(errors[:, :3].T))[-1])
    worst_rotation = math.sqrt(np.linalg.eigvalsh(np.cov(errors[:, 3:].T))[-1])
    # 300 samples estimate a standard deviation to about 4 % (1 sigma)
    assert worst_position == pytest.approx(res.position_m, rel=0.15)
    assert worst_rotation == pytest.approx(res.rotation_rad, rel=0.15)


def test_the_resolution_scales_with_the_noise_and_gives_thresholds():
    a = pose_resolution(RIG, T_B_CL, P_EE, T_B_EE, 0.1)
    b = pose_resolution(RIG, T_B_CL, P_EE, T_B_EE, 0.2)
    assert b.position_m == pytest.approx(2 * a.position_m) and b.rotation_rad == pytest.approx(2 * a.rotation_rad)
    position, rotation = resolution_thresholds(b, k=3.0, floor_m=1e-6, floor_rad=1e-6)
    assert (position, rotation) == pytest.approx((3 * b.position_m, 3 * b.rotation_rad))
    assert resolution_thresholds(a, floor_m=0.5, floor_rad=0.5) == (0.5, 0.5)
    with pytest.raises(ConfigError, match="sigma_px"):
        pose_resolution(RIG, T_B_CL, P_EE, T_B_EE, 0.0)
