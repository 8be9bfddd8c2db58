"""Tests of stereo6d.metrics."""

import numpy as np

from stereo6d.metrics import camera_marker_distance, time_to_converge


def test_time_to_converge():
    t = np.arange(6.0)
    err = np.array([5.0, np.nan, 0.1, 2.0, 0.1, 0.1])
    assert time_to_converge(t, err, 1.0, 0.5) == 3.0  # below for good from t = 4
    assert time_to_converge(t, err, 4.5, 0.5) == 0.0
    assert time_to_converge(t, np.append(err[:-1], 1.0), 0.0, 0.5) is None


def test_camera_marker_distance_in_both_setups():
    from stereo6d import se3

    P = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])  # centroid at the origin
    # eye-in-hand: the camera 2 m from the target's origin, then 1 m
    T = np.stack([se3.make_T(np.eye(3), [0.0, 0.0, 2.0]), se3.make_T(np.eye(3), [0.0, 0.6, 0.8])])
    np.testing.assert_allclose(camera_marker_distance(T, P, None), [2.0, 1.0])
    # eye-to-hand: the camera at (1, 0, 0); the marker's centroid 0.5 m along its z axis, the marker
    # turned a quarter turn about y at the base origin (centroid at (0.5, 0, 0)), then at (1, 0, 3)
    T_b_cl = se3.make_T(np.eye(3), [1.0, 0.0, 0.0])
    T = np.stack([se3.make_T(se3.exp_so3([0.0, np.pi / 2, 0.0]), [0.0, 0.0, 0.0]), se3.make_T(np.eye(3), [1.0, 0.0, 3.0])])
    np.testing.assert_allclose(camera_marker_distance(T, P + [0.0, 0.0, 0.5], T_b_cl), [0.5, 3.5], atol=1e-12)
