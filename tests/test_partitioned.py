"""Tests of stereo6d.control.partitioned (Corke & Hutchinson's XY/Z-partitioned IBVS): the feature
rows against central finite differences, mono and stereo; batch shapes; the pi rotation about the
optical axis, where IBVS retreats and the partitioned scheme turns in place."""

from __future__ import annotations

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.ibvs import stereo_twist_map
from stereo6d.control.partitioned import (
    log_sigma_jacobian,
    longest_pair,
    polygon_area,
    segment_angle,
    segment_angle_jacobian,
    twist_map_inv,
)
from stereo6d.errors import ConfigError
from stereo6d.features import point_interaction_matrix
from stereo6d.numdiff import numjac_pose
from stereo6d.runner import Status
from stereo6d.trials import build_controller, make_plant, parse_trial_set, run_trial

CAM = PinholeCamera(800.0, 780.0, 320.0, 240.0, 640, 480)
CAMERA = {"fx": 800, "fy": 800, "cx": 320, "cy": 240, "width": 640, "height": 480}
MARKER = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])


def half_turn_set(angle: float = np.pi, calibrated: bool = True) -> dict:
    """Stereo eye-to-hand: the marker facing the left camera 1 m down its optical axis, initially
    turned ``angle`` about that axis (about the marker centre)."""
    T_b_cl = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
    T_d = T_b_cl @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])
    R = T_b_cl[:3, :3] @ se3.exp_so3([0.0, 0.0, angle]) @ T_b_cl[:3, :3].T
    c = T_d[:3, 3]
    T_0 = se3.make_T(R, c - R @ c) @ T_d
    rig = {"left": CAMERA, "right": CAMERA, "T_b_cl": T_b_cl.tolist(), "T_cl_cr": se3.make_T(np.eye(3), [0.12, 0, 0]).tolist()}
    d = {"setup": "eye_to_hand_stereo", "rig": rig, "marker_points": MARKER.tolist(),
         "controller": {"gain": 3.0, "dt": 0.01, "max_steps": 1500, "feature_tolerance_px": 0.01, "on_features_lost": "continue"},
         "trials": [{"id": "half", "T_b_ee_initial": T_0.tolist(), "T_b_ee_desired": T_d.tolist()}]}
    if not calibrated:
        cam_n = {**CAMERA, "fx": 880.0, "fy": 880.0, "cx": 335.0}
        T_n = se3.make_T(T_b_cl[:3, :3] @ se3.exp_so3([0.3, -0.2, 0.25]), T_b_cl[:3, 3])
        d["nominal_rig"] = {"left": cam_n, "right": cam_n, "T_b_cl": T_n.tolist(),
                            "T_cl_cr": se3.make_T(np.eye(3), [0.1, 0, 0]).tolist()}
    return d


def _pose_in_view(rng) -> np.ndarray:
    """A marker pose T_cl_ee about 0.8 m in front of the camera, tilted up to ~30 deg."""
    R = se3.exp_so3([np.pi, 0.0, 0.0]) @ se3.random_rotation(rng, np.radians(30.0))
    return se3.make_T(R, [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.6, 1.0)])


def test_feature_rows_match_finite_differences_eye_in_hand():
    """theta_z and ln sigma of one camera: rows from the point interaction matrix (fx != fy) against
    central differences along the camera's body twist."""
    rng = np.random.default_rng(3)
    for _ in range(10):
        T_c_t = _pose_in_view(rng)
        T_t_c = se3.inv(T_c_t)
        P_c = se3.transform_points(T_c_t, MARKER)
        uv = CAM.project(P_c)
        L = point_interaction_matrix(uv, P_c[:, 2], CAM)
        pair = longest_pair(uv)

        def features(T_t_c_new, pair=pair):
            uv_new = CAM.project(se3.inv_transform_points(T_t_c_new, MARKER))
            return np.array([segment_angle(uv_new, pair), 0.5 * np.log(abs(polygon_area(uv_new)))])

        num = numjac_pose(features, T_t_c, side="body")
        np.testing.assert_allclose(segment_angle_jacobian(uv, L, pair), num[0], rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(log_sigma_jacobian(uv, L), num[1], rtol=1e-5, atol=1e-8)


def test_stacked_stereo_jacobian_in_left_camera_coordinates_matches_finite_differences():
    """J = J_x M_l^-1: both cameras' pixels against central differences of the marker's twist about
    the left camera's origin (its frame); the controller's rows, exact rig, true depths."""
    ts = parse_trial_set(half_turn_set(0.7))
    trial = ts.trials[0]
    plant = make_plant(ts, trial)
    ctrl = build_controller("ibvs-partitioned", ts, trial, plant, {})
    obs = plant.observe()
    uvs = [v.uv for v in obs.views]
    J_x, _, depths = ctrl.point.interaction_at(uvs)
    M_inv = twist_map_inv(ts.T_b_cl[:3, :3].T, depths[1][0].mean(axis=0) if depths[1] is not None
                          else ts.rig.left.back_project(uvs[0], depths[0][0]).mean(axis=0))
    T_cl_ee = se3.inv(ts.T_b_cl) @ trial.T_initial

    def pixels(T_cl_ee_new):
        o = plant.features_at(ts.T_b_cl @ T_cl_ee_new)
        return np.concatenate([v.uv.ravel() for v in o.views])

    np.testing.assert_allclose(J_x @ M_inv, numjac_pose(pixels, T_cl_ee, side="world"), rtol=1e-5, atol=1e-3)


def test_twist_map_inv_inverts_the_twist_map():
    rng = np.random.default_rng(4)
    R, c = se3.random_rotation(rng), rng.normal(size=3)
    np.testing.assert_allclose(twist_map_inv(R, c) @ stereo_twist_map(R, c), np.eye(6), atol=1e-12)
    Rs = np.stack([se3.random_rotation(rng) for _ in range(5)])
    cs = rng.normal(size=(5, 3))
    stack = twist_map_inv(Rs, cs)
    assert stack.shape == (5, 6, 6)
    for k in range(5):  # the stack is the one-by-one map
        np.testing.assert_array_equal(stack[k], twist_map_inv(Rs[k], cs[k]))


def test_features_take_batch_axes():
    rng = np.random.default_rng(5)
    uv = rng.uniform(0, 600, (3, 2, 4, 2))
    L = rng.normal(size=(3, 2, 8, 6))
    for f, args in ((segment_angle, (uv, (0, 2))), (polygon_area, (uv,)), (segment_angle_jacobian, (uv, L, (0, 2))),
                    (log_sigma_jacobian, (uv, L))):
        batched = f(*args)
        single = np.array([[f(*(a[i, j] if isinstance(a, np.ndarray) else a for a in args)) for j in range(2)] for i in range(3)])
        np.testing.assert_allclose(batched, single, rtol=1e-12)
    assert polygon_area(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 3.0], [0.0, 3.0]])) == pytest.approx(6.0)


def test_pi_rotation_mono_ibvs_retreats_partitioned_turns_in_place():
    from test_ibvs import rotation_set

    ts = parse_trial_set(rotation_set(np.pi))
    ibvs = run_trial(ts, 0, "ibvs")
    assert ibvs.result.status is not Status.CONVERGED and ibvs.row["max_distance_m"] > 3.0 * ibvs.row["initial_distance_m"]
    part = run_trial(ts, 0, "ibvs-partitioned")
    assert part.result.status is Status.CONVERGED and part.row["success"]
    assert part.row["max_distance_m"] < 1.001 * part.row["initial_distance_m"]


def test_pi_rotation_stereo_partitioned_turns_in_place_where_ibvs_retreats():
    ts = parse_trial_set(half_turn_set(np.pi))
    ibvs = run_trial(ts, 0, "ibvs").row
    part = run_trial(ts, 0, "ibvs-partitioned").row
    assert part["success"], part
    # stacked stereo IBVS converges here but by a retreat of tens of centimetres
    assert ibvs["max_distance_m"] - ibvs["initial_distance_m"] > 0.2
    assert part["max_distance_m"] - part["initial_distance_m"] < 0.01


def test_configuration_errors():
    ts = parse_trial_set(half_turn_set(0.5))
    trial = ts.trials[0]
    plant = make_plant(ts, trial)
    with pytest.raises(ConfigError, match="pair"):
        build_controller("ibvs-partitioned", ts, trial, plant, {"pair": [1, 1]})
    with pytest.raises(ConfigError, match="pair"):
        build_controller("ibvs-partitioned", ts, trial, plant, {"pair": "02"})
    with pytest.raises(ConfigError, match="depth"):
        build_controller("ibvs-partitioned", ts, trial, plant, {"depth": "guess"})
    with pytest.raises(ConfigError, match="interaction"):
        build_controller("ibvs-mean", ts, trial, plant, {"interaction": "current"})


def test_presets_match_ibvs_with_their_options():
    ts = parse_trial_set(half_turn_set(0.6, calibrated=False))
    for preset, options in (("ibvs-est", {"depth": "estimated"}), ("ibvs-mean", {"interaction": "mean"})):
        a, b = run_trial(ts, 0, preset).T_true, run_trial(ts, 0, "ibvs", options).T_true
        np.testing.assert_array_equal(a, b)
