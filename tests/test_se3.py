"""se3 and conventions against scipy's Rotation (the independent oracle)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from stereo6d import se3
from stereo6d.conventions import R_GL_CV, T_GL_CV, wrap_angle
from stereo6d.errors import ShapeError

vec3 = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)


@given(vec3)
def test_exp_log_so3_match_scipy(w):
    assert np.allclose(se3.exp_so3(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    R = Rotation.from_rotvec(w)
    assert np.allclose(se3.exp_so3(se3.log_so3(R.as_matrix())), R.as_matrix(), atol=1e-9)
    assert np.linalg.norm(se3.log_so3(R.as_matrix())) <= np.pi + 1e-9


@given(vec3, vec3)
def test_exp_log_twist_roundtrip_and_constant_velocity_motion(v, w):
    xi = np.r_[v, w]
    T = se3.exp_twist(xi)
    if np.linalg.norm(w) < np.pi - 1e-3:
        assert np.allclose(se3.log_twist(T), xi, atol=1e-8)
    # the exponential is the flow of a constant twist: two half steps equal one full step
    assert np.allclose(se3.exp_twist(xi / 2) @ se3.exp_twist(xi / 2), T, atol=1e-9)


def test_exp_twist_pure_translation_and_rotation():
    assert np.allclose(se3.exp_twist([1, 2, 3, 0, 0, 0]), se3.make_T(np.eye(3), [1, 2, 3]))
    T = se3.exp_twist([0, 0, 0, 0, 0, np.pi / 2])
    assert np.allclose(T[:3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix())
    assert np.allclose(T[:3, 3], 0)


def test_inverse_transform_points_and_pose_error():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = se3.make_T(se3.random_rotation(rng), rng.normal(size=3))
        assert np.allclose(se3.inv(T) @ T, np.eye(4), atol=1e-12)
        P = rng.normal(size=(5, 3))
        assert np.allclose(se3.transform_points(se3.inv(T), se3.transform_points(T, P)), P, atol=1e-12)
        angle = rng.uniform(0, np.pi)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        T2 = T @ se3.make_T(se3.exp_so3(angle * axis), [0.3, 0.0, 0.4])
        dp, dr = se3.pose_error(T, T2)
        assert dp == pytest.approx(np.linalg.norm(T[:3, :3] @ [0.3, 0, 0.4]))
        assert dr == pytest.approx(angle, abs=1e-7)


def test_interpolate_fraction_of_translation_and_rotation():
    T = se3.make_T(Rotation.from_rotvec([0, 0, 2.0]).as_matrix(), [1.0, -2.0, 4.0])
    assert np.allclose(se3.interpolate(T, 0.0), np.eye(4))
    assert np.allclose(se3.interpolate(T, 1.0), T)
    half = se3.interpolate(T, 0.25)
    assert np.allclose(half[:3, 3], [0.25, -0.5, 1.0])
    assert np.allclose(half[:3, :3], Rotation.from_rotvec([0, 0, 0.5]).as_matrix())


def test_euler_zyx_matches_scipy_and_round_trips():
    rng = np.random.default_rng(1)
    for _ in range(50):
        abg = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        R = se3.from_euler_zyx(abg)
        a, b, g = abg
        Rz, Ry, Rx = (Rotation.from_euler(ax, x).as_matrix() for ax, x in (("z", g), ("y", b), ("x", a)))
        assert np.allclose(R, Rz @ Ry @ Rx, atol=1e-12)
        np.testing.assert_allclose(se3.euler_zyx(R), abg, rtol=0, atol=1e-12)


def test_from_euler_zyx_names_a_malformed_input():
    with pytest.raises(ShapeError, match="alpha_beta_gamma"):
        se3.from_euler_zyx([0.1, 0.2])


def test_quaternion_order_is_xyzw():
    R = se3.from_quaternion_xyzw([0, 0, np.sin(0.5), np.cos(0.5)])
    assert np.allclose(R, Rotation.from_rotvec([0, 0, 1.0]).as_matrix())
    assert np.allclose(se3.to_quaternion_xyzw(R), [0, 0, np.sin(0.5), np.cos(0.5)])


def test_look_at_points_optical_axis_at_target():
    T = se3.look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    z = T[:3, 2]
    assert np.allclose(z, -np.array([1, 2, 3]) / np.linalg.norm([1, 2, 3]))
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12) and np.linalg.det(T[:3, :3]) > 0
    # image "down" (+y) points away from world up
    assert T[:3, 1] @ [0, 0, 1] < 0


@settings(max_examples=200)
@given(st.floats(-50, 50))
def test_wrap_angle_interval_and_equivalence(a):
    w = float(wrap_angle(a))
    assert -np.pi < w <= np.pi
    assert np.isclose(np.cos(w), np.cos(a), atol=1e-9) and np.isclose(np.sin(w), np.sin(a), atol=1e-9)


def test_wrap_angle_closed_at_plus_pi():
    assert float(wrap_angle(np.pi)) == pytest.approx(np.pi)
    assert float(wrap_angle(-np.pi)) == pytest.approx(np.pi)


def test_opengl_flip_is_an_involution():
    assert np.allclose(R_GL_CV @ R_GL_CV, np.eye(3))
    assert np.allclose(T_GL_CV @ T_GL_CV, np.eye(4))
    # OpenCV's forward (+z) is OpenGL's -z
    assert np.allclose(R_GL_CV @ [0, 0, 1], [0, 0, -1])


@given(st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3))
def test_exp_so3_floats_matches_pinocchio_and_scipy(w):
    R = np.array(se3.exp_so3_floats(*w)).reshape(3, 3)
    np.testing.assert_allclose(R, se3.exp_so3(w), rtol=0, atol=1e-15)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), rtol=0, atol=1e-15)


def test_exp_so3_floats_small_and_zero_angles():
    for w in ([0.0, 0.0, 0.0], [1e-13, -2e-13, 0.0], [1e-7, 3e-8, -2e-7], [4e-3, -1e-3, 2e-3]):
        np.testing.assert_allclose(np.reshape(se3.exp_so3_floats(*w), (3, 3)), Rotation.from_rotvec(w).as_matrix(), rtol=0, atol=2.3e-16)


def test_pose_errors_is_pose_error_in_a_batch():
    rng = np.random.default_rng(3)
    T_a_c = se3.make_T(se3.random_rotation(rng), rng.normal(size=3))
    # rotations from far (up to pi) to tiny (1e-9 rad, where arccos amplifies rounding) and none
    angles = np.concatenate([rng.uniform(0.0, np.pi, 20), 10.0 ** -rng.uniform(3, 9, 20), [0.0, np.pi]])
    T_a_b = np.array([T_a_c @ se3.make_T(se3.random_rotation(rng, a) if a < np.pi else se3.exp_so3([0, 0, np.pi]), rng.normal(size=3) * a)
                      for a in angles])
    dp, dr = se3.pose_errors(T_a_b, T_a_c)
    one_by_one = np.array([se3.pose_error(T, T_a_c) for T in T_a_b])
    np.testing.assert_allclose(dp, one_by_one[:, 0], rtol=1e-15, atol=0)
    # the same trace to the last bit; numpy's arccos and libm's acos may then differ by an ulp, while
    # another summation order would differ by ~1e-7 relative at the 1e-9 rad angles
    np.testing.assert_allclose(dr, one_by_one[:, 1], rtol=1e-15, atol=0)
    # an independent oracle: the angle of the relative rotation, by scipy
    relative = Rotation.from_matrix(np.swapaxes(T_a_b[:, :3, :3], 1, 2) @ T_a_c[:3, :3])
    np.testing.assert_allclose(dr[angles > 1e-3], relative.magnitude()[angles > 1e-3], atol=1e-9)



def test_rotation_angles_match_scipy_and_stay_accurate_near_zero_and_pi():
    R_a = Rotation.random(200, random_state=1).as_matrix()
    rotvec = Rotation.random(200, random_state=2).as_rotvec()
    rotvec[:5] *= 1e-9 / np.linalg.norm(rotvec[:5], axis=1, keepdims=True)  # tiny angles
    rotvec[5:10] *= (np.pi - 1e-7) / np.linalg.norm(rotvec[5:10], axis=1, keepdims=True)  # near pi
    R_b = R_a @ Rotation.from_rotvec(rotvec).as_matrix()
    angles = se3.rotation_angles(R_a, R_b)
    np.testing.assert_allclose(angles, np.linalg.norm(rotvec, axis=1), rtol=1e-6, atol=1e-12)
    assert np.isnan(se3.rotation_angles(np.full((3, 3), np.nan), np.eye(3)))
