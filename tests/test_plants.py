"""The ideal kinematic plants: exact integration of their commands and exact observations."""

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import DegenerateGeometryError, ShapeError
from stereo6d.plants import CommandKind, FreeFlyingCamera, FreeFlyingEndEffector, View, require_visible_pixels
from stereo6d.stereo import StereoRig

CAM = PinholeCamera(800, 800, 320, 240, 640, 480)
SQUARE = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])


def _eye_to_hand(**kw):
    rig = StereoRig.rectified(CAM, 0.12)
    T_b_cl = se3.make_T(se3.exp_so3([0.2, -0.1, 0.3]), [0.5, -0.2, 1.0])
    T_cl_ee = se3.make_T(se3.exp_so3([0.3, 0.2, 0.1]), [0.06, 0.0, 0.8])
    return FreeFlyingEndEffector(rig, T_b_cl, SQUARE + [0.01, 0.02, 0.0], T_b_cl @ T_cl_ee, **kw)


def test_free_flying_camera_integrates_body_twist_exactly():
    T0 = se3.make_T(np.eye(3), [0.0, 0.0, -1.0])
    plant = FreeFlyingCamera(CAM, SQUARE, T0)
    assert plant.command_kind is CommandKind.CAMERA_TWIST
    xi = np.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2])
    for _ in range(10):
        plant.apply(xi, 0.1)
    assert np.allclose(plant.true_pose(), T0 @ se3.exp_twist(xi), atol=1e-12)
    assert plant.time == pytest.approx(1.0)


def test_free_flying_camera_observation_is_the_projection():
    T = se3.make_T(se3.exp_so3([0.1, 0.2, 0.3]), [0.02, -0.03, -0.9])
    plant = FreeFlyingCamera(CAM, SQUARE, T)
    obs = plant.observe()
    expected = CAM.project(se3.transform_points(se3.inv(T), SQUARE))
    assert np.allclose(obs.views[0].uv, expected) and obs.all_visible
    assert np.allclose(plant.depths(), se3.transform_points(se3.inv(T), SQUARE)[:, 2])


def test_points_behind_the_camera_are_nan_and_not_visible():
    plant = FreeFlyingCamera(CAM, SQUARE, se3.make_T(np.eye(3), [0.0, 0.0, 1.0]))  # target behind
    view = plant.observe().views[0]
    assert not view.visible.any() and np.isnan(view.uv).all()
    with pytest.raises(DegenerateGeometryError, match="not measured"):
        require_visible_pixels(view)


def test_end_effector_twist_moves_the_marker_centroid_and_rotates_about_it():
    plant = _eye_to_hand()
    assert plant.command_kind is CommandKind.EE_TWIST
    T0 = plant.true_pose().copy()
    c0 = se3.transform_points(T0, SQUARE.mean(axis=0, keepdims=True) + [0.01, 0.02, 0.0])[0]
    v, w = np.array([0.05, -0.02, 0.03]), np.array([0.2, 0.1, -0.3])
    for _ in range(100):
        plant.apply(np.r_[v, w], 0.01)
    T1 = plant.true_pose()
    c1 = se3.transform_points(T1, SQUARE.mean(axis=0, keepdims=True) + [0.01, 0.02, 0.0])[0]
    assert np.allclose(c1, c0 + v, atol=1e-12)
    assert np.allclose(T1[:3, :3], se3.exp_so3(w) @ T0[:3, :3], atol=1e-12)


def test_end_effector_observation_matches_stereo_projection():
    plant = _eye_to_hand()
    obs = plant.observe()
    P_cl = se3.transform_points(se3.inv(plant.T_b_cl) @ plant.true_pose(), plant.P_ee)
    uv_l, uv_r = plant.rig.project(P_cl)
    assert np.allclose(obs.views[0].uv, uv_l) and np.allclose(obs.views[1].uv, uv_r)
    assert np.allclose(plant.depths(), P_cl[:, 2])


def test_pixel_noise_is_seeded_and_reproducible():
    a = _eye_to_hand(pixel_noise_px=0.5, rng=np.random.default_rng(3)).observe()
    b = _eye_to_hand(pixel_noise_px=0.5, rng=np.random.default_rng(3)).observe()
    exact = _eye_to_hand().observe()
    assert np.array_equal(a.views[0].uv, b.views[0].uv)
    d = a.views[0].uv - exact.views[0].uv
    assert 0 < np.abs(d).max() < 3.0


def test_rig_motion_is_applied_but_features_at_uses_the_current_rig():
    moved = se3.make_T(np.eye(3), [0.1, 0.0, 0.0])
    plant = _eye_to_hand(rig_motion=lambda t: moved @ se3.make_T(se3.exp_so3([0.2, -0.1, 0.3]), [0.5, -0.2, 1.0]))
    before = plant.observe()
    plant.apply(np.zeros(6), 0.01)
    after = plant.observe()
    assert not np.allclose(before.views[0].uv, after.views[0].uv)


def test_bad_inputs_are_named():
    with pytest.raises(ShapeError, match="P_target"):
        FreeFlyingCamera(CAM, np.zeros((4, 2)), np.eye(4))
    with pytest.raises(ShapeError, match="T_target_camera"):
        FreeFlyingCamera(CAM, SQUARE, np.ones((4, 4)))
    with pytest.raises(ShapeError, match="P_ee"):
        _ = FreeFlyingEndEffector(StereoRig.rectified(CAM, 0.1), np.eye(4), [[np.nan, 0, 0]], np.eye(4))


def test_view_all_visible():
    assert View(np.zeros((2, 2)), np.array([True, True])).all_visible
    assert not View(np.zeros((2, 2)), np.array([True, False])).all_visible


def test_end_effector_integration_follows_changing_commands_and_steps():
    # the increment exp(w dt) is kept while the command repeats: a new command or dt must replace it
    plant = _eye_to_hand()
    T = plant.true_pose().copy()
    c = se3.transform_points(T, plant.p_ee_control[None])[0]
    for command, dt in [((0.01, 0.0, 0.02, 0.3, -0.2, 0.1), 0.004)] * 3 + [((0.0, -0.03, 0.0, -0.1, 0.4, 0.0), 0.004),
                                                                           ((0.0, -0.03, 0.0, -0.1, 0.4, 0.0), 0.01)]:
        plant.apply(np.array(command), dt)
        R = se3.exp_so3(np.array(command[3:]) * dt) @ T[:3, :3]
        c = c + np.array(command[:3]) * dt
        T = se3.make_T(R, c - R @ plant.p_ee_control)
        np.testing.assert_allclose(plant.true_pose(), T, rtol=0, atol=1e-15)


def test_end_effector_observation_follows_in_place_changes_of_the_poses():
    plant = _eye_to_hand()
    before = plant.observe().views[0].uv.copy()
    plant.T_b_ee[:3, 3] += [0.01, 0.0, 0.0]  # same array, new pose
    moved = plant.observe().views[0].uv.copy()
    assert not np.allclose(moved, before)
    plant.T_b_cl[:3, 3] += [0.01, 0.0, 0.0]  # the rig follows: the image is back where it was
    np.testing.assert_allclose(plant.observe().views[0].uv, before, atol=1e-9)
    P_cl = se3.inv_transform_points(plant.T_b_cl, se3.transform_points(plant.T_b_ee, plant.P_ee))
    np.testing.assert_allclose(plant.depths(), P_cl[:, 2], atol=1e-15)


def test_end_effector_observation_and_depths_match_the_oracle_on_random_poses():
    # observe() projects cached float rows of the marker points: compare with the array transform and
    # PinholeCamera.project, also after the rig moved (the cache must follow it)
    rng = np.random.default_rng(11)
    plant = _eye_to_hand()
    for i in range(20):
        if i == 10:
            plant.bump_rig(se3.make_T(se3.exp_so3([0.05, -0.02, 0.03]), [0.02, 0.01, -0.03]))
        plant.T_b_ee = plant.T_b_cl @ se3.make_T(se3.exp_so3(rng.uniform(-0.5, 0.5, 3)), rng.uniform([-0.1, -0.1, 0.6], [0.1, 0.1, 1.2]))
        obs = plant.observe()
        P_cl = se3.inv_transform_points(plant.T_b_cl, se3.transform_points(plant.T_b_ee, plant.P_ee))
        for view, cam, P_c in ((obs.views[0], plant.rig.left, P_cl),
                               (obs.views[1], plant.rig.right, se3.transform_points(plant.rig.T_cr_cl, P_cl))):
            np.testing.assert_allclose(view.uv, cam.project(P_c), rtol=0, atol=1e-9)
            np.testing.assert_array_equal(view.visible, cam.inside(view.uv))
        np.testing.assert_allclose(plant.depths(), P_cl[:, 2], rtol=0, atol=1e-12)


def test_end_effector_pose_floats_follow_steps_and_in_place_changes():
    # apply() integrates on floats and builds the pose array on access: the floats the runner records,
    # the array and an in-place change of that array must agree
    plant = _eye_to_hand()
    command = np.array([0.01, -0.02, 0.03, 0.2, -0.1, 0.3])
    for _ in range(3):
        plant.apply(command, 0.004)
        np.testing.assert_array_equal(np.reshape(plant._true_pose_row(), (4, 4)), plant.true_pose())
    plant.T_b_ee[:3, 3] += [0.01, 0.0, 0.0]  # same array, new pose: the next step starts from it
    expected = plant.T_b_ee.copy()
    np.testing.assert_array_equal(np.reshape(plant._true_pose_row(), (4, 4)), expected)
    plant.apply(np.zeros(6), 0.004)
    np.testing.assert_array_equal(plant.true_pose(), expected)
