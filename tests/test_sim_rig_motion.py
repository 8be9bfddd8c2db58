"""Tests of sim.rig_motion: smooth rig moves, drifts and tremors, one camera moved alone, zooms, and
moves drawn to keep the workspace in view; all unknown to the controller."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.rig_motion import (PairSchedule, RigMove, RigSchedule, RigTremor, Zoom, draw_right_camera_turn, draw_rig_move,
                            workspace_in_view)
from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig
from stereo6d.trajectories import quintic_blend

T0 = se3.look_at([1.4, 0.0, 0.6], [0.4, 0.0, 0.3])
PIVOT_CL = np.array([0.06, 0.0, 0.0])


def make():
    moves = [RigMove(3.5, 1.0, translation_b=[0.0, 0.3, 0.0]),
             RigMove(1.0, 2.0, rotvec_b=[0.0, 0.0, np.radians(35.0)])]
    return RigSchedule(T0, moves, p_cl_pivot=PIVOT_CL)


def pivot_b(T_b_cl):
    return se3.transform_points(T_b_cl, PIVOT_CL[None])[0]


def test_pose_before_between_and_after_moves():
    s = make()
    np.testing.assert_allclose(s(0.0), T0)
    # at rest: one read-only copy
    assert s(0.0) is s(0.5) and not s(0.0).flags.writeable and T0.flags.writeable
    np.testing.assert_allclose(s(0.99), T0)
    T_mid = s(3.2)  # after the rotation, before the translation
    dp, angle = se3.pose_error(T_mid, T0)
    assert angle == pytest.approx(np.radians(35.0), abs=1e-6)
    # a rotation about the pivot keeps the pivot where it was
    np.testing.assert_allclose(pivot_b(T_mid), pivot_b(T0), atol=1e-12)
    T_end = s(10.0)
    np.testing.assert_allclose(pivot_b(T_end) - pivot_b(T0), [0.0, 0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(T_end[:3, :3], T_mid[:3, :3], atol=1e-12)


def test_moves_start_and_end_at_rest():
    s = make()
    h = 1e-4
    for t in (1.0, 3.0, 3.5, 4.5):
        v = (s(t + h)[:3, 3] - s(t - h)[:3, 3]) / (2 * h)
        assert np.linalg.norm(v) < 1e-3
    v_mid = (s(2.0 + h)[:3, 3] - s(2.0 - h)[:3, 3]) / (2 * h)
    assert np.linalg.norm(v_mid) > 1e-3  # the rotation about the pivot moves the left camera


def test_overlapping_moves_and_bad_durations_raise():
    with pytest.raises(ConfigError):
        RigSchedule(T0, [RigMove(0.0, 2.0), RigMove(1.0, 1.0)])
    with pytest.raises(ConfigError):
        RigMove(0.0, 0.0)


# ---------------------------------------------------------------- drift, tremor, one camera, zoom
def test_linear_profile_drifts_at_a_constant_rate():
    rotvec = np.radians(20.0) * np.array([0.0, 0.6, 0.8])
    move = RigMove(1.0, 4.0, rotvec_b=rotvec, translation_b=[0.0, 0.1, 0.0], profile="linear")
    s = RigSchedule(T0, [move], p_cl_pivot=PIVOT_CL)
    for t in (1.5, 2.0, 3.7, 4.9):
        frac = (t - 1.0) / 4.0
        # the rotation so far is frac of the whole, about the same axis (scipy as the reference)
        R_rel = s(t)[:3, :3] @ T0[:3, :3].T
        np.testing.assert_allclose(Rotation.from_matrix(R_rel).as_rotvec(), frac * rotvec, atol=1e-12)
        np.testing.assert_allclose(pivot_b(s(t)) - pivot_b(T0), [0.0, 0.1 * frac, 0.0], atol=1e-12)
    np.testing.assert_allclose(s(5.0), s(9.0), atol=0)
    assert not s(9.0).flags.writeable  # at rest again after the drift


def test_tremor_is_the_analytic_sinusoid_on_top_of_the_schedule():
    amp = np.array([0.0, 0.003, -0.001])
    tremor = RigTremor(amp, 8.0, t_start=0.5, duration=2.0, ramp_s=0.25)
    s = RigSchedule(T0, make().moves, p_cl_pivot=PIVOT_CL, tremor=tremor)
    plain = make()
    for t in np.linspace(0.8, 2.2, 37):  # past the ramps
        d = s(t)[:3, 3] - plain(t)[:3, 3]
        np.testing.assert_allclose(d, np.sin(2 * np.pi * 8.0 * (t - 0.5)) * amp, atol=1e-15)
        np.testing.assert_allclose(s(t)[:3, :3], plain(t)[:3, :3], atol=0)
    # the envelope: nothing before or after, smooth onset, the peak amplitude reached in the middle
    for t in (0.0, 0.5, 2.5, 3.0):
        np.testing.assert_array_equal(s(t), plain(t))
    t_peak = 0.5 + (6 + 0.25) / 8.0  # sin = 1 at a quarter period
    np.testing.assert_allclose(tremor.offset(t_peak), amp, atol=1e-15)
    h = 1e-5
    v_start = (tremor.offset(0.5 + h) - tremor.offset(0.5)) / h
    assert np.linalg.norm(v_start) < 1e-6  # the undamped sine would start at 2 pi f |a| = 0.16 m/s
    with pytest.raises(ConfigError):
        RigTremor(amp, 8.0, 0.0, 1.0, ramp_s=0.6)


def test_right_camera_moved_alone_changes_T_cl_cr_about_its_pivot():
    rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480), 0.12)
    pivot_cr = np.array([0.0, 0.0, 1.0])
    rotvec_cl = np.radians(10.0) * np.array([0.0, 1.0, 0.0])
    pair = PairSchedule(rig, [RigMove(0.2, 0.5, rotvec_b=rotvec_cl)], p_cr_pivot=pivot_cr)
    assert pair(0.0) is rig and pair(0.1) is rig
    after = pair(1.0)
    assert after is pair(2.0)  # at rest: one object
    T = after.T_cl_cr
    np.testing.assert_allclose(Rotation.from_matrix(T[:3, :3]).as_rotvec(), rotvec_cl, atol=1e-12)
    # the pivot 1 m ahead of the right camera is where it was in the left camera frame
    np.testing.assert_allclose(se3.transform_points(T, pivot_cr[None]), se3.transform_points(rig.T_cl_cr, pivot_cr[None]),
                               atol=1e-12)
    # the right camera swung by 2 sin(5 deg) x 1 m; intrinsics kept
    assert np.linalg.norm(T[:3, 3] - rig.T_cl_cr[:3, 3]) == pytest.approx(2 * np.sin(np.radians(5.0)), rel=1e-12)
    assert after.left == rig.left and after.right == rig.right and not after.is_rectified


def test_zoom_scales_the_focal_lengths_by_the_quintic_profile():
    cam = PinholeCamera(800.0, 780.0, 319.5, 239.5, 640, 480)
    rig = StereoRig.rectified(cam, 0.12)
    pair = PairSchedule(rig, zooms=[Zoom("left", 1.0, 2.0, 1.25), Zoom("left", 4.0, 1.0, 0.8)])
    for t in (0.0, 1.0, 1.3, 2.0, 2.9, 3.5):
        s = quintic_blend((t - 1.0) / 2.0)[0]
        left = pair(t).left
        assert left.fx == pytest.approx(800.0 * (1 + 0.25 * s), rel=1e-14)
        assert left.fy == pytest.approx(780.0 * (1 + 0.25 * s), rel=1e-14)
        assert (left.cx, left.cy, left.width, left.height) == (cam.cx, cam.cy, cam.width, cam.height)
        assert pair(t).right == cam
        np.testing.assert_array_equal(pair(t).T_cl_cr, rig.T_cl_cr)
    assert pair(9.0).left.fx == pytest.approx(800.0, rel=1e-14)  # 1.25 x 0.8
    with pytest.raises(ConfigError):
        Zoom("middle", 0.0, 1.0, 2.0)
    with pytest.raises(ConfigError):
        PairSchedule("not a rig")


def workspace():
    """A board 1 m in front of the rig of T0, facing it: 4 points and their normals (base frame)."""
    T_b_board = T0 @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.06, 0.0, 1.0])
    P = se3.transform_points(T_b_board, 0.08 * np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]], float))
    return P, np.tile(T_b_board[:3, 2], (4, 1))


@pytest.mark.parametrize("rotation_deg, translation_m", [(0.0, 0.5), (40.0, 0.25), (150.0, 0.5)])
def test_drawn_moves_have_the_asked_size_and_keep_the_workspace_in_view(rotation_deg, translation_m):
    rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480), 0.12)
    P, n = workspace()
    pivot = [0.06, 0.0, 1.0]
    move = draw_rig_move(np.random.default_rng(3), rig, T0, pivot, P, np.radians(rotation_deg), translation_m, 1.0, 2.0,
                         normals_b=n)
    again = draw_rig_move(np.random.default_rng(3), rig, T0, pivot, P, np.radians(rotation_deg), translation_m, 1.0, 2.0,
                          normals_b=n)
    np.testing.assert_array_equal(move.rotvec_b, again.rotvec_b)  # seeded
    assert np.linalg.norm(move.rotvec_b) == pytest.approx(np.radians(rotation_deg), abs=1e-12)
    assert np.linalg.norm(move.translation_b) == pytest.approx(translation_m, abs=1e-12)
    s = RigSchedule(T0, [move], p_cl_pivot=pivot)
    assert se3.pose_error(s(3.0), T0)[1] == pytest.approx(np.radians(rotation_deg), abs=1e-9)
    for t in np.linspace(1.0, 3.0, 41):  # finer than the draw's checks
        T = s(t)
        for cam, T_b_c in ((rig.left, T), (rig.right, T @ rig.T_cl_cr)):
            uv, visible = cam.project_visible(se3.transform_points(se3.inv(T_b_c), P))
            assert visible.all()
            assert np.all((T_b_c[:3, 3] - P) @ n[0] > 0)  # the board's front


def test_a_drawn_turn_of_the_right_camera_has_the_asked_angle_and_keeps_the_workspace_in_its_view():
    rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480), 0.12)
    P, n = workspace()
    turn = draw_right_camera_turn(np.random.default_rng(5), rig, T0, [0.0, 0.0, 1.0], P, np.radians(15.0), 1.0, 1.0, normals_b=n)
    assert np.degrees(np.linalg.norm(turn.rotvec_b)) == pytest.approx(15.0)
    pair = PairSchedule(rig, [turn], p_cr_pivot=[0.0, 0.0, 1.0])
    for t in np.linspace(1.0, 2.0, 21):
        T_b_cr = T0 @ pair(t).T_cl_cr
        assert pair(t).right.project_visible(se3.transform_points(se3.inv(T_b_cr), P))[1].all()
    np.testing.assert_array_equal(pair(5.0).T_cl_cr[:3, :3], se3.exp_so3(turn.rotvec_b))  # T_cl_cr0 has R = I
    with pytest.raises(ConfigError, match="in view"):  # a turn about a point 1 m ahead keeps the board 1 m away
        draw_right_camera_turn(np.random.default_rng(0), rig, T0, [0.0, 0.0, 1.0], P, np.radians(15.0), 1.0, 1.0,
                               normals_b=n, max_attempts=50, depth_range_m=(0.4, 0.9))


def test_workspace_in_view_rejects_what_a_camera_cannot_see_and_impossible_moves_raise():
    rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480), 0.12)
    P, n = workspace()
    assert workspace_in_view(rig, T0, P, n)
    assert not workspace_in_view(rig, T0, P, -n)  # the board seen from behind
    assert not workspace_in_view(rig, T0, P + 0.5 * T0[:3, 0], n)  # off to the side
    assert not workspace_in_view(rig, T0, P, n, depth_range_m=(0.4, 0.9))
    with pytest.raises(ConfigError, match="in view"):
        draw_rig_move(np.random.default_rng(0), rig, T0, [0.06, 0.0, 1.0], P, 0.0, 3.0, 0.0, 1.0, normals_b=n,
                      max_attempts=50)
