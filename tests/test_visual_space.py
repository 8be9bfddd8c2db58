"""Tests of the 6D visual space (method.md §1–§2): W_s, its Jacobians against finite differences,
invariances, the 10,000-pose conditioning study and the degeneracy policy."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import DegenerateGeometryError, ShapeError
from stereo6d.numdiff import numjac, numjac_pose
from stereo6d.stereo import StereoRig
from stereo6d.visual_space import (
    VirtualFrame,
    VisualSpace,
    convergence_margin,
    default_rho,
    euler_rate_matrix,
    euler_rate_matrix_inv,
    euler_zyx,
    exact_image_jacobian,
    image_jacobian,
    image_jacobian_cond,
    image_jacobian_inv,
    rig_orientation_errors,
    rig_orientation_from_marker,
    stereo_point_jacobian,
    conditioning_numbers,
    sample_marker_poses_in_view,
    validate_marker,
    visual_orientation,
    visual_points,
    visual_pose,
)

CAM = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
RIG = StereoRig.rectified(CAM, 0.12)
# a square marker, not centred on the EE origin (so the centroid twist differs from the origin's)
P_EE = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]]) + [0.01, -0.02, 0.03]
T_B_CL = se3.make_T(se3.exp_so3([2.0, 0.1, 0.2]), [0.5, -0.2, 0.9])
T_CL_B = se3.inv(T_B_CL)
# a general (non-rectified) true rig and a miscalibrated nominal one
RIG_GENERAL = StereoRig(CAM, PinholeCamera(810.0, 790.0, 330.0, 250.0, 640, 480),
                        se3.make_T(se3.exp_so3([0.01, -0.1, 0.02]), [0.12, 0.01, 0.0]))


def nominal_rectified(f_scale=1.2, dc=(25.0, -20.0), baseline=0.1):
    cam = PinholeCamera(CAM.fx * f_scale, CAM.fy * f_scale, CAM.cx + dc[0], CAM.cy + dc[1], 640, 480)
    return StereoRig.rectified(cam, baseline)


def random_pose_in_view(rng):
    """A marker pose (T_b_ee) in front of the left camera, facing it within 50 deg."""
    p_cl = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.6, 1.2)])
    R_cl_ee = se3.exp_so3([np.pi, 0.0, 0.0]) @ se3.random_rotation(rng, math.radians(50.0))
    return T_B_CL @ se3.make_T(R_cl_ee, p_cl)


def perturb_centroid(T_b_ee, delta):
    """The EE pose after the command convention of FreeFlyingEndEffector: the marker centroid moves by
    delta[:3] and the EE rotates by exp(delta[3:]) about it, both in the base frame."""
    c = P_EE.mean(axis=0)
    R = se3.exp_so3(delta[3:]) @ T_b_ee[:3, :3]
    p_c = T_b_ee[:3, :3] @ c + T_b_ee[:3, 3] + delta[:3]
    return se3.make_T(R, p_c - R @ c)


def measured(space, rig_true, T_cl_b, T_b_ee):
    P_cl = se3.transform_points(T_cl_b @ T_b_ee, P_EE)
    return space.pose(*rig_true.project(P_cl))


# --------------------------------------------------------------------------------- Euler angles
def test_euler_zyx_matches_scipy_scalar_and_batched():
    R = Rotation.random(500, random_state=3)
    gamma, beta, alpha = R.as_euler("ZYX").T
    expected = np.column_stack([alpha, beta, gamma])
    np.testing.assert_allclose(euler_zyx(R.as_matrix()), expected, atol=1e-12)
    for k in range(0, 500, 50):
        np.testing.assert_allclose(euler_zyx(R[k].as_matrix()), expected[k], atol=1e-12)


@pytest.mark.parametrize("beta", [np.pi / 2, -np.pi / 2])
def test_euler_zyx_at_gimbal_lock_reproduces_the_matrix(beta):
    R = se3.from_euler_zyx([0.7, beta, -0.4])
    for angles in (euler_zyx(R), euler_zyx(R[None])[0]):
        assert angles[2] == 0.0
        np.testing.assert_allclose(se3.from_euler_zyx(angles), R, atol=1e-12)


def test_euler_rate_matrix_maps_angle_rates_to_angular_velocity():
    rng = np.random.default_rng(0)
    for _ in range(20):
        theta = rng.uniform(-1.4, 1.4, 3)
        # omega (spatial) from the rotation's change along theta_dot
        rate = rng.normal(size=3)
        omega = numjac(lambda s: se3.log_so3(se3.from_euler_zyx(theta + s[0] * rate) @ se3.from_euler_zyx(theta).T),
                       np.zeros(1))[:, 0]
        np.testing.assert_allclose(euler_rate_matrix(theta) @ rate, omega, atol=1e-8)
        np.testing.assert_allclose(euler_rate_matrix_inv(theta), np.linalg.inv(euler_rate_matrix(theta)), atol=1e-12)


# ---------------------------------------------------------------------------------- visual pose
def test_visual_points_rectified_closed_form_matches_scaled_triangulation():
    rng = np.random.default_rng(1)
    P_cl = np.column_stack([rng.uniform(-0.2, 0.2, 10), rng.uniform(-0.2, 0.2, 10), rng.uniform(0.5, 2.0, 10)])
    uv_l, uv_r = RIG.project(P_cl)
    rho = default_rho(RIG)
    assert rho == pytest.approx(800.0 / 0.12)
    np.testing.assert_allclose(visual_points(uv_l, uv_r, RIG), rho * P_cl, rtol=1e-12)
    # method.md §1: x_s = f (u_l - c_u)/d, y_s = f (v_l - c_v)/d, z_s = f^2/d
    d = uv_l[:, 0] - uv_r[:, 0]
    np.testing.assert_allclose(visual_points(uv_l, uv_r, RIG)[:, 2], 800.0**2 / d, rtol=1e-12)
    # the general path (DLT) on a rig that is rectified gives the same points
    space = VisualSpace(RIG)
    space.rectified = False
    np.testing.assert_allclose(space.points(uv_l, uv_r), rho * P_cl, rtol=1e-9)


def test_visual_orientation_calibrated_equals_virtual_frame_times_marker_frame():
    rng = np.random.default_rng(2)
    frame = VirtualFrame(se3.exp_so3([0.3, -0.2, 0.5]), np.array([0.1, 0.0, 0.5]))
    space = VisualSpace(RIG, frame)
    R_ee_m = visual_orientation(P_EE)
    for _ in range(20):
        T_b_ee = random_pose_in_view(rng)
        m = space.measure(*RIG.project(se3.transform_points(T_CL_B @ T_b_ee, P_EE)))
        R_expected = frame.R_V_cl @ (T_CL_B @ T_b_ee)[:3, :3] @ R_ee_m
        np.testing.assert_allclose(m.R_s, R_expected, atol=1e-9)
        np.testing.assert_allclose(m.W_s[3:], euler_zyx(R_expected), atol=1e-9)
        assert m.cos_beta == pytest.approx(math.cos(m.W_s[4]))
        c_cl = se3.transform_points(T_CL_B @ T_b_ee, P_EE).mean(axis=0)
        np.testing.assert_allclose(m.W_s[:3], space.rho * frame.R_V_cl @ (c_cl - frame.t_cl_V), rtol=1e-9)


def test_visual_orientation_does_not_depend_on_rho():
    T_b_ee = random_pose_in_view(np.random.default_rng(3))
    uv = RIG.project(se3.transform_points(T_CL_B @ T_b_ee, P_EE))
    W1, W2 = visual_pose(*uv, RIG, rho=1.0), visual_pose(*uv, RIG, rho=5e4)
    np.testing.assert_allclose(W1[3:], W2[3:], atol=1e-12)
    np.testing.assert_allclose(W2[:3], 5e4 * W1[:3], rtol=1e-12)


def test_a_rig_translation_only_offsets_the_visual_points():
    rng = np.random.default_rng(4)
    shift_b = np.array([0.05, -0.03, 0.02])
    T_b_cl_moved = T_B_CL.copy()
    T_b_cl_moved[:3, 3] += shift_b
    T_cl_b_moved = se3.inv(T_b_cl_moved)
    space = VisualSpace(RIG)
    offsets = []
    for _ in range(10):
        T_b_ee = random_pose_in_view(rng)
        X0 = space.points(*RIG.project(se3.transform_points(T_CL_B @ T_b_ee, P_EE)))
        X1 = space.points(*RIG.project(se3.transform_points(T_cl_b_moved @ T_b_ee, P_EE)))
        offsets.append(X1 - X0)
        np.testing.assert_allclose(measured(space, RIG, T_cl_b_moved, T_b_ee)[3:], measured(space, RIG, T_CL_B, T_b_ee)[3:], atol=1e-12)
    offsets = np.concatenate(offsets)
    # the same offset for every point of every pose: -rho R_V_b shift
    np.testing.assert_allclose(offsets, np.broadcast_to(-space.rho * T_CL_B[:3, :3] @ shift_b, offsets.shape), atol=1e-7)


def test_wrong_intrinsics_distort_the_measured_orientation():
    """Triangulating with wrong intrinsics is affine, not metric: R_s != R_V_cl R_cl_marker."""
    T_b_ee = random_pose_in_view(np.random.default_rng(5))
    uv = RIG.project(se3.transform_points(T_CL_B @ T_b_ee, P_EE))
    R_true = (T_CL_B @ T_b_ee)[:3, :3] @ visual_orientation(P_EE)
    R_s = VisualSpace(nominal_rectified()).measure(*uv).R_s
    err = math.degrees(se3.pose_error(se3.make_T(R_s, np.zeros(3)), se3.make_T(R_true, np.zeros(3)))[1])
    assert 0.1 < err < 30.0
    # a baseline or focal-only error scales depth: the orientation changes too, unless only B is wrong
    R_b_only = VisualSpace(StereoRig.rectified(CAM, 0.08)).measure(*uv).R_s
    np.testing.assert_allclose(R_b_only, R_true, atol=1e-9)


# ------------------------------------------------------------------------------- Jacobians vs FD
@pytest.mark.parametrize("seed", range(5))
def test_image_jacobian_matches_finite_differences_when_calibrated(seed):
    T_b_ee = random_pose_in_view(np.random.default_rng(10 + seed))
    space = VisualSpace(RIG)
    W = measured(space, RIG, T_CL_B, T_b_ee)
    J_fd = numjac(lambda d: measured(space, RIG, T_CL_B, perturb_centroid(T_b_ee, d)), np.zeros(6), 1e-6)
    J = image_jacobian(W[3:], T_CL_B[:3, :3], space.rho)
    np.testing.assert_allclose(J, J_fd, atol=1e-6 * np.abs(J).max())
    np.testing.assert_allclose(exact_image_jacobian(space, RIG, T_CL_B, se3.transform_points(T_b_ee, P_EE)), J, atol=1e-6)
    assert np.linalg.det(J) == pytest.approx(space.rho**3 / math.cos(W[4]), rel=1e-9)
    np.testing.assert_allclose(image_jacobian_inv(W[3:], T_CL_B[:3, :3], space.rho), np.linalg.inv(J), atol=1e-12)


def test_image_jacobian_with_a_centred_marker_is_the_mixed_pose_jacobian():
    P_c = P_EE - P_EE.mean(axis=0)
    T_b_ee = random_pose_in_view(np.random.default_rng(20))
    space = VisualSpace(RIG)

    def W(T):
        return space.pose(*RIG.project(se3.transform_points(T_CL_B @ T, P_c)))

    J_fd = numjac_pose(W, T_b_ee, 1e-6, side="mixed")
    np.testing.assert_allclose(image_jacobian(W(T_b_ee)[3:], T_CL_B[:3, :3], space.rho), J_fd, atol=2e-3)


@pytest.mark.parametrize("case", ["rectified_nominal", "general_true_general_nominal"])
def test_exact_image_jacobian_matches_finite_differences_under_miscalibration(case):
    if case == "rectified_nominal":
        rig_true, rig_nominal = RIG, nominal_rectified()
    else:
        rig_true = RIG_GENERAL
        cam_n = PinholeCamera(900.0, 900.0, 340.0, 230.0, 640, 480)
        rig_nominal = StereoRig(cam_n, cam_n, se3.make_T(se3.exp_so3([0.0, -0.08, 0.0]), [0.11, 0.0, 0.01]))
    space = VisualSpace(rig_nominal)
    rng = np.random.default_rng(30)
    for _ in range(3):
        T_b_ee = random_pose_in_view(rng)
        J_fd = numjac(lambda d: measured(space, rig_true, T_CL_B, perturb_centroid(T_b_ee, d)), np.zeros(6), 1e-6)
        J = exact_image_jacobian(space, rig_true, T_CL_B, se3.transform_points(T_b_ee, P_EE))
        np.testing.assert_allclose(J, J_fd, atol=1e-6 * np.abs(J).max())
        # method.md's J_img with the true rotation is NOT the true map here
        W = measured(space, rig_true, T_CL_B, T_b_ee)
        J_md = image_jacobian(W[3:], T_CL_B[:3, :3], space.rho)
        assert np.abs(J_md - J).max() > 0.05 * np.abs(J).max()


def test_measurement_jacobian_matches_finite_differences_of_pixels():
    T_b_ee = random_pose_in_view(np.random.default_rng(40))
    uv_l, uv_r = RIG.project(se3.transform_points(T_CL_B @ T_b_ee, P_EE))
    for rig in (nominal_rectified(), RIG_GENERAL):
        space = VisualSpace(rig)
        s0 = np.concatenate([uv_l.ravel(), uv_r.ravel()])
        J_fd = numjac(lambda s: space.pose(s[:8].reshape(4, 2), s[8:].reshape(4, 2)), s0, 1e-5)
        np.testing.assert_allclose(space.measurement_jacobian(uv_l, uv_r), J_fd, atol=1e-6 * np.abs(J_fd).max())


def test_stereo_point_jacobian_matches_finite_differences_and_batches():
    rng = np.random.default_rng(50)
    poses = [random_pose_in_view(rng) for _ in range(3)]
    P_b = np.stack([se3.transform_points(T, P_EE) for T in poses])
    J_batch = stereo_point_jacobian(RIG_GENERAL, T_CL_B, P_b)
    assert J_batch.shape == (3, 16, 6)
    for T, J in zip(poses, J_batch):
        def s(d, T=T):
            uv_l, uv_r = RIG_GENERAL.project(se3.transform_points(T_CL_B @ perturb_centroid(T, d), P_EE))
            return np.concatenate([uv_l.ravel(), uv_r.ravel()])

        np.testing.assert_allclose(J, numjac(s, np.zeros(6), 1e-6), atol=1e-4)
        np.testing.assert_allclose(stereo_point_jacobian(RIG_GENERAL, T_CL_B, se3.transform_points(T, P_EE)), J)


# --------------------------------------------------------------------------- conditioning study
def test_conditioning_over_10000_random_poses():
    T_cl_ee = sample_marker_poses_in_view(RIG, P_EE, np.random.default_rng(2024), 10_000)
    assert T_cl_ee.shape == (10_000, 4, 4)
    c = conditioning_numbers(RIG, T_cl_ee, P_EE)
    theta, s_img, cond_img, cond_x = c["theta_s"], c["sv_img"], c["cond_img"], c["cond_stacked"]
    # full rank everywhere, and the closed form of the condition number holds
    assert np.all(s_img[:, -1] > 0.5)
    np.testing.assert_allclose(cond_img, image_jacobian_cond(theta[:, 1]), rtol=1e-9)
    # bounded: with the marker facing the camera within 60 deg, |beta| <= 60 deg
    assert np.max(np.abs(theta[:, 1])) <= math.radians(60.0) + 1e-9
    assert cond_img.max() <= image_jacobian_cond(math.radians(60.0)) + 1e-9
    # the stacked point Jacobian: full rank here too, but far worse conditioned, and spread over
    # orders of magnitude (it depends on depth and marker size, J_img does not)
    assert np.all(np.isfinite(cond_x)) and np.all(c["sv_stacked"][:, -1] > 0)
    assert np.median(cond_x) > 10 * np.median(cond_img)
    assert np.percentile(cond_x, 99) / np.percentile(cond_x, 1) > 5.0


def test_convergence_margin_is_the_cosine_of_a_rig_rotation_error():
    theta = np.array([0.0, 0.0, 0.3])
    R = T_CL_B[:3, :3]
    for deg in (0.0, 45.0, 80.0, 100.0, 180.0):
        R_hat = se3.exp_so3([0.0, 0.0, math.radians(deg)]) @ R
        margin = convergence_margin(image_jacobian(theta, R, 100.0), image_jacobian_inv(theta, R_hat, 100.0))
        assert margin == pytest.approx(math.cos(math.radians(deg)), abs=1e-9)


# ------------------------------------------------------------------------------- degeneracies
def test_zero_or_negative_disparity_raises():
    uv_l = np.array([[300.0, 200.0], [340.0, 200.0], [340.0, 240.0], [300.0, 240.0]])
    space = VisualSpace(RIG)
    for shift in (0.0, 5.0):  # d = u_l - u_r = -shift
        with pytest.raises(DegenerateGeometryError, match="disparit"):
            space.measure(uv_l, uv_l + [shift, 0.0])


def test_point_behind_a_camera_and_unmeasured_points_raise():
    space = VisualSpace(RIG_GENERAL)
    uv_l = np.array([[300.0, 200.0], [340.0, 200.0], [340.0, 240.0], [300.0, 240.0]])
    with pytest.raises(DegenerateGeometryError):
        space.measure(uv_l, uv_l + [300.0, 0.0])  # rays meet behind the cameras
    bad = uv_l.copy()
    bad[2] = np.nan
    for s in (VisualSpace(RIG), space):
        with pytest.raises(DegenerateGeometryError, match="not measured"):
            s.measure(bad, uv_l - [50.0, 0.0])
    with pytest.raises(ShapeError):
        VisualSpace(RIG).measure(uv_l[:3], uv_l[:3] - [50.0, 0.0])


@pytest.mark.parametrize("size", [1e-3, 0.05, 2.0])
def test_marker_of_any_size_is_accepted(size):
    P = size * np.array([[1.0, 1.0, 0.0], [-1.0, 1.2, 0.0], [-0.8, -1.0, 0.0], [1.0, -1.0, 0.0]])
    np.testing.assert_allclose(validate_marker(P), P)


@pytest.mark.parametrize(
    "P, match",
    [
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], "collinear"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]], "collinear"),
        ([[0, 0, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]], "coincide"),
        ([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]], "coincident"),
        ([[1, 1, 0], [-1, 1, 0], [-1, -1, 0.3], [1, -1, 0]], "coplanar"),
        ([[1, 1, 0], [-1, -1, 0], [-1, 1, 0], [1, -1, 0]], "cyclic"),
    ],
)
def test_degenerate_markers_raise(P, match):
    with pytest.raises(DegenerateGeometryError, match=match):
        validate_marker(np.array(P, float))


def test_collinear_visual_points_raise():
    X = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0], [3.0, 0.0, 1.0]])
    with pytest.raises(DegenerateGeometryError):
        visual_orientation(X)


def test_euler_singularity_policy():
    """cos beta -> 0: W_s stays defined, J_img raises, its inverse stays finite, cond -> inf."""
    # marker turned so that e1 points along the optical axis: beta_s = -90 deg
    R_cl_m = se3.from_euler_zyx([0.3, -np.pi / 2, 0.0])
    R_ee_m = visual_orientation(P_EE)
    T_cl_ee = se3.make_T(R_cl_m @ R_ee_m.T, [0.0, 0.0, 1.0])
    m = VisualSpace(RIG).measure(*RIG.project(se3.transform_points(T_cl_ee, P_EE)))
    assert np.all(np.isfinite(m.W_s))
    assert abs(m.cos_beta) < 1e-6
    np.testing.assert_allclose(se3.from_euler_zyx(m.W_s[3:]), R_cl_m, atol=1e-6)
    assert image_jacobian_cond(-np.pi / 2) == math.inf
    assert image_jacobian_cond(m.W_s[4]) > 1e5
    assert np.all(np.isfinite(image_jacobian_inv(m.W_s[3:], np.eye(3), 100.0)))
    with pytest.raises(DegenerateGeometryError, match="singularity"):
        image_jacobian(np.array([0.0, np.pi / 2, 0.0]), np.eye(3), 100.0)


def test_documented_shapes():
    space = VisualSpace(RIG)
    uv = RIG.project(se3.transform_points(T_CL_B @ random_pose_in_view(np.random.default_rng(6)), P_EE))
    m = space.measure(*uv)
    assert m.W_s.shape == (6,) and m.X_s.shape == (4, 3) and m.R_s.shape == (3, 3)
    assert space.measurement_jacobian(*uv).shape == (6, 16)
    assert image_jacobian(np.zeros((7, 3)), np.eye(3), 1.0).shape == (7, 6, 6)
    assert euler_zyx(np.tile(np.eye(3), (2, 5, 1, 1))).shape == (2, 5, 3)


def test_closed_form_inverse_and_cond_on_random_inputs():
    # image_jacobian_inv (Python floats) against the numerical inverse; the scalar path of
    # image_jacobian_cond against its array path and the singular values
    rng = np.random.default_rng(21)
    for _ in range(50):
        theta = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        R = Rotation.random(random_state=rng).as_matrix()
        rho = rng.uniform(10.0, 2000.0)
        J = image_jacobian(theta, R, rho)
        np.testing.assert_allclose(image_jacobian_inv(theta, R, rho) @ J, np.eye(6), rtol=0, atol=1e-9)
        cond = image_jacobian_cond(float(theta[1]))
        assert isinstance(cond, float) and cond == image_jacobian_cond(np.array([theta[1]]))[0]
        J[:3] /= rho
        sv = np.linalg.svd(J, compute_uv=False)
        assert cond == pytest.approx(sv[0] / sv[-1], rel=1e-9)


@pytest.mark.parametrize("rectified", [True, False])
def test_measure_matches_triangulation_in_a_rotated_virtual_frame(rectified):
    # the float path of measure() against the array formula X_s = rho R_V_cl (P_cl - t_cl_V) on the
    # rig's own triangulation, with a rotated and shifted virtual frame
    rig = RIG if rectified else StereoRig(CAM, CAM, se3.make_T(se3.exp_so3([0.0, -0.1, 0.02]), [0.12, 0.01, 0.0]))
    frame = VirtualFrame(se3.exp_so3([0.3, -0.2, 0.5]), np.array([0.05, -0.02, 0.9]))
    space = VisualSpace(rig, frame, rho=700.0)
    P_cl = se3.transform_points(se3.make_T(se3.exp_so3([2.9, 0.2, 0.1]), [0.02, -0.01, 0.8]), P_EE)
    uv_l, uv_r = rig.project(P_cl)
    m = space.measure(uv_l, uv_r)
    P_tri = rig.triangulate_rectified(uv_l, uv_r) if rectified else rig.triangulate_dlt(uv_l, uv_r)
    X_s = 700.0 * (P_tri - frame.t_cl_V) @ frame.R_V_cl.T
    np.testing.assert_allclose(m.X_s, X_s, rtol=0, atol=1e-9 * np.abs(X_s).max())
    np.testing.assert_allclose(m.W_s[:3], X_s.mean(axis=0), rtol=0, atol=1e-9 * np.abs(X_s).max())
    np.testing.assert_allclose(m.R_s, visual_orientation(X_s), rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.W_s[3:], euler_zyx(m.R_s), rtol=0, atol=1e-12)
    assert m.cos_beta == pytest.approx(math.cos(m.W_s[4]), abs=1e-15)
    np.testing.assert_array_equal(space.points(uv_l, uv_r), m.X_s)


def test_rig_orientation_from_marker_recovers_the_rig_from_projections():
    # a marker whose points define its own frame (centred, axes along the square's sides), measured
    # on exact projections; the implied R_V_b is the true one, for any rig pose
    P = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
    space = VisualSpace(RIG)
    rng = np.random.default_rng(11)
    for _ in range(20):
        T_b_cl = se3.make_T(se3.random_rotation(rng, math.pi), rng.normal(size=3))
        T_b_m = T_b_cl @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]) @ se3.random_rotation(rng, math.radians(50.0)),
                                    [rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.6, 1.2)])
        P_cl = se3.transform_points(se3.inv(T_b_cl) @ T_b_m, P)
        W = space.pose(RIG.left.project(P_cl), RIG.right.project(se3.transform_points(RIG.T_cr_cl, P_cl)))
        R_V_b = rig_orientation_from_marker(W[3:], T_b_m[:3, :3])
        R_true = space.frame.R_V_cl @ T_b_cl[:3, :3].T
        assert Rotation.from_matrix(R_true.T @ R_V_b).magnitude() < 1e-9
    with pytest.raises(ShapeError):
        rig_orientation_from_marker(np.zeros(2), np.eye(3))


def test_rig_orientation_errors_are_the_angles_to_the_moving_rig():
    T = 5
    R_b_cl = np.stack([se3.exp_so3([0.0, 0.0, 0.1 * k]) for k in range(T)])
    R_V_cl = se3.exp_so3([0.3, -0.2, 0.1])
    # an estimate that lags the rig by one step about the same axis: 0.1 rad from the second step on
    R_hat = np.stack([R_V_cl @ R_b_cl[max(k - 1, 0)].T for k in range(T)])
    np.testing.assert_allclose(rig_orientation_errors(R_V_cl, R_b_cl, R_hat), [0.0, 0.1, 0.1, 0.1, 0.1], atol=1e-12)
    with pytest.raises(ShapeError):
        rig_orientation_errors(R_V_cl, R_b_cl, R_hat[:3])
