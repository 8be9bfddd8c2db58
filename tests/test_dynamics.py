"""Tests of stereo6d.dynamics: regressors against pinocchio's own algorithms, marker kinematics against
central finite differences, payload and limits against the URDF."""

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pybullet_data
import pytest

from stereo6d import numdiff, se3
from stereo6d.dynamics import Payload, default_xarm6_urdf, load_arm
from stereo6d.errors import ConfigError, ShapeError

URDF = pybullet_data.getDataPath() + "/xarm/xarm6_robot.urdf"


@pytest.fixture(scope="module")
def arm():
    return load_arm(URDF, se3.make_T(se3.from_euler_zyx([0.3, -0.2, 0.5]), [0.01, -0.02, 0.05]))


def random_states(rng, n=20):
    for _ in range(n):
        yield rng.uniform(-2.5, 2.5, 6), rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)


def test_default_urdf_is_the_pybullet_data_file():
    assert os.path.samefile(default_xarm6_urdf(), URDF)


def test_library_does_not_import_pybullet():
    code = (
        "import sys, stereo6d.dynamics, stereo6d.control.sliding_mode as s;"
        "stereo6d.dynamics.load_arm(stereo6d.dynamics.default_xarm6_urdf());"
        "sys.exit(int('pybullet' in sys.modules or 'pybullet_data' in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_regressor_is_linear_in_theta(arm):
    rng = np.random.default_rng(0)
    for q, v, a, _ in random_states(rng):
        model = pin.buildModelFromUrdf(URDF)
        data = model.createData()
        np.testing.assert_allclose(arm.regressor(q, v, a) @ arm.theta, pin.rnea(model, data, q, v, a), atol=1e-8)


def test_slotine_li_regressor_matches_pinocchio(arm):
    model = pin.buildModelFromUrdf(URDF)
    data = model.createData()
    rng = np.random.default_rng(1)
    zero = np.zeros(6)
    for q, v, v_r, a_r in random_states(rng):
        H = pin.crba(model, data, q)
        H = np.triu(H) + np.triu(H, 1).T
        C = pin.computeCoriolisMatrix(model, data, q, v).copy()
        g = pin.computeGeneralizedGravity(model, data, q).copy()
        Y_r = arm.slotine_li_regressor(q, v, v_r, a_r)
        np.testing.assert_allclose(Y_r @ arm.theta, H @ a_r + C @ v_r + g, atol=1e-8)
        # the four-call identity of method.md §3 is the same matrix
        Y = arm.regressor
        Y_r4 = 0.5 * (Y(q, v + v_r, 2 * a_r) - Y(q, v, zero) - Y(q, v_r, zero)) + 1.5 * Y(q, zero, zero)
        np.testing.assert_allclose(Y_r, Y_r4, atol=1e-9)


def test_dynamics_wrappers_match_pinocchio(arm):
    model = pin.buildModelFromUrdf(URDF)
    data = model.createData()
    q, v, a, tau = next(random_states(np.random.default_rng(2)))
    np.testing.assert_allclose(arm.inverse_dynamics(q, v, a), pin.rnea(model, data, q, v, a), atol=1e-10)
    np.testing.assert_allclose(arm.forward_dynamics(q, v, tau), pin.aba(model, data, q, v, tau), atol=1e-9)
    H = arm.mass_matrix(q)
    np.testing.assert_allclose(H, H.T)
    np.testing.assert_allclose(H @ arm.forward_dynamics(q, v, tau) + arm.coriolis_matrix(q, v) @ v + arm.gravity(q), tau, atol=1e-9)
    np.testing.assert_allclose(arm.mass_matrix_of(q, arm.theta), H, atol=1e-10)
    np.testing.assert_allclose(arm.mass_matrix_of(q, 0.5 * arm.theta), 0.5 * H, atol=1e-10)


def test_marker_pose_is_flange_pose_times_offset(arm):
    flange = load_arm(URDF)
    q = np.random.default_rng(3).uniform(-2, 2, 6)
    np.testing.assert_allclose(arm.marker_pose(q), flange.marker_pose(q) @ arm.T_flange_marker, atol=1e-12)


def test_marker_jacobian_against_finite_differences(arm):
    rng = np.random.default_rng(4)
    for _ in range(10):
        q = rng.uniform(-2.5, 2.5, 6)
        R0 = arm.marker_pose(q)[:3, :3]

        def pose_coords(x):
            T = arm.marker_pose(x)
            return np.concatenate([T[:3, 3], se3.log_so3(T[:3, :3] @ R0.T)])

        np.testing.assert_allclose(arm.marker_jacobian(q), numdiff.numjac(pose_coords, q, 1e-6), atol=1e-7)


def test_another_marker_frame_keeps_the_dynamics_and_moves_the_kinematics(arm):
    from stereo6d.visual_space import marker_points_frame

    # a square listed from its last corner first, off the origin: its frame turned -90 deg about z
    square = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
    np.testing.assert_allclose(marker_points_frame(square), np.eye(4), atol=1e-15)
    T_m_s = marker_points_frame(np.roll(square, 1, axis=0) + [0.03, -0.02, 0.01])
    np.testing.assert_allclose(T_m_s, se3.make_T(se3.exp_so3([0.0, 0.0, -np.pi / 2]), [0.03, -0.02, 0.01]), atol=1e-12)
    moved = arm.with_marker_frame(arm.T_flange_marker @ T_m_s)
    q = np.random.default_rng(6).uniform(-2, 2, 6)
    np.testing.assert_allclose(moved.marker_pose(q), arm.marker_pose(q) @ T_m_s, atol=1e-12)
    np.testing.assert_array_equal(moved.theta, arm.theta)
    np.testing.assert_allclose(moved.regressor(q, q, q), arm.regressor(q, q, q), atol=1e-12)
    # the new origin's velocity: v + omega x r, r the offset in the base frame
    J, r = arm.marker_jacobian(q), arm.marker_pose(q)[:3, :3] @ T_m_s[:3, 3]
    np.testing.assert_allclose(moved.marker_jacobian(q), np.vstack([J[:3] - se3.skew(r) @ J[3:], J[3:]]), atol=1e-12)


def test_marker_jacobian_rate_against_finite_differences(arm):
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, v = rng.uniform(-2.5, 2.5, 6), rng.normal(size=6)
        J, J_dot = arm.marker_jacobian_and_rate(q, v)
        np.testing.assert_allclose(J, arm.marker_jacobian(q), atol=1e-12)
        eps = 1e-6
        J_dot_num = (arm.marker_jacobian(q + eps * v) - arm.marker_jacobian(q - eps * v)) / (2 * eps)
        np.testing.assert_allclose(J_dot, J_dot_num, atol=1e-7)


def test_payload_adds_point_mass_gravity():
    p_flange_com = np.array([0.02, -0.01, 0.06])
    arm = load_arm(URDF, se3.make_T(np.eye(3), p_flange_com))
    heavy = arm.with_payload(Payload(2.0, p_flange_com))
    q = np.random.default_rng(6).uniform(-2, 2, 6)
    # a point mass m at the marker origin loads the joints with J_v^T (m * 9.81 * e_z)
    expected = arm.marker_jacobian(q)[:3].T @ np.array([0.0, 0.0, 2.0 * 9.81])
    np.testing.assert_allclose(heavy.gravity(q) - arm.gravity(q), expected, atol=1e-10)
    assert heavy.theta[-10] == pytest.approx(arm.theta[-10] + 2.0)
    np.testing.assert_array_equal(heavy.theta[:-10], arm.theta[:-10])
    np.testing.assert_allclose(heavy.marker_pose(q), arm.marker_pose(q))
    same = load_arm(URDF, se3.make_T(np.eye(3), p_flange_com), payload=Payload(2.0, p_flange_com))
    np.testing.assert_allclose(same.theta, heavy.theta)


def test_limits_come_from_the_urdf(arm):
    joints = [j for j in ET.parse(URDF).getroot().iter("joint") if j.get("type") == "revolute"]
    limits = [j.find("limit") for j in joints]
    assert arm.joint_names == tuple(j.get("name") for j in joints)
    np.testing.assert_allclose(arm.tau_max, [float(lim.get("effort")) for lim in limits])
    np.testing.assert_allclose(arm.q_lower, [float(lim.get("lower")) for lim in limits])
    np.testing.assert_allclose(arm.q_upper, [float(lim.get("upper")) for lim in limits])
    np.testing.assert_allclose(arm.v_max, [float(lim.get("velocity")) for lim in limits])
    assert arm.n_params == 60 and arm.theta.shape == (60,)


def test_boundary_errors(arm, tmp_path):
    with pytest.raises(ConfigError):
        load_arm(str(tmp_path / "missing.urdf"))
    with pytest.raises(ConfigError):
        load_arm(URDF, flange_frame="no_such_link")
    with pytest.raises(ShapeError):
        arm.regressor(np.zeros(5), np.zeros(6), np.zeros(6))
    with pytest.raises(ShapeError):
        arm.marker_jacobian(np.full(6, np.nan))
    with pytest.raises(ShapeError):
        load_arm(URDF, np.eye(3))
    with pytest.raises(ConfigError):
        Payload(-1.0)
    with pytest.raises(ConfigError):
        Payload(1.0, np.zeros(3), -np.eye(3))


def test_inverse_kinematics_round_trips_and_refuses_the_unreachable(arm):
    rng = np.random.default_rng(21)
    q0 = np.zeros(arm.n_joints)
    for _ in range(5):
        q = np.clip(rng.uniform(-1.0, 1.0, arm.n_joints), arm.q_lower, arm.q_upper)
        T = arm.marker_pose(q)
        q_ik = arm.inverse_kinematics(T, np.clip(q + rng.normal(0, 0.2, arm.n_joints), arm.q_lower, arm.q_upper))
        np.testing.assert_allclose(arm.marker_pose(q_ik), T, atol=1e-5)
        assert np.all(q_ik >= arm.q_lower) and np.all(q_ik <= arm.q_upper)
    from stereo6d.errors import DegenerateGeometryError

    with pytest.raises(DegenerateGeometryError, match="inverse_kinematics"):
        arm.inverse_kinematics(se3.make_T(np.eye(3), [5.0, 0.0, 0.0]), q0)
