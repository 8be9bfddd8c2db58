"""Tests of stereo6d.control.two_half_d (2 1/2-D visual servoing, stereo): the interaction matrix
against central finite differences, the reference point against OpenCV's projection of the marker
centre, batch shapes, and closed loops (the pi rotation, calibration errors)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from test_partitioned import MARKER, _pose_in_view, half_turn_set

from stereo6d import se3
from stereo6d.control.pbvs import rigid_align
from stereo6d.control.two_half_d import (
    TwoHalfDStereo,
    diagonal_intersection_batch,
    interaction_matrix,
    measure_batch,
    rotation_rate_matrix,
    two_half_d_commands,
    two_half_d_twist,
)
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.numdiff import numjac_pose
from stereo6d.runner import Status
from stereo6d.trials import build_controller, corke_ibvs_example, make_plant, parse_trial_set, run_trial


def _task_error(ts, T_cl_ee: np.ndarray, T_cl_ee_desired: np.ndarray) -> np.ndarray:
    """e = (x - x*, y - y*, ln Z/Z*, theta u) from the marker poses directly (the oracle)."""
    c, c_d = se3.transform_points(T_cl_ee, MARKER.mean(0)[None])[0], se3.transform_points(T_cl_ee_desired, MARKER.mean(0)[None])[0]
    R_e = T_cl_ee_desired[:3, :3] @ T_cl_ee[:3, :3].T
    return np.concatenate([c[:2] / c[2] - c_d[:2] / c_d[2], [math.log(c[2] / c_d[2])], se3.log_so3(R_e)])


def test_interaction_matrix_matches_finite_differences():
    """d e / d xi for the marker's twist about the left camera origin (its frame), at random poses
    and rotation errors up to 170 deg."""
    ts = parse_trial_set(half_turn_set(0.3))
    rng = np.random.default_rng(11)
    for _ in range(10):
        T, T_d = _pose_in_view(rng), _pose_in_view(rng)
        T = T_d @ se3.make_T(se3.random_rotation(rng, np.radians(170.0)), np.zeros(3)) if rng.uniform() < 0.5 else T
        c = se3.transform_points(T, MARKER.mean(0)[None])[0]
        e = _task_error(ts, T, T_d)
        L = interaction_matrix(c[:2] / c[2], np.asarray(c[2]), e[3:])
        np.testing.assert_allclose(L, numjac_pose(lambda T_new, T_d=T_d: _task_error(ts, T_new, T_d), T, side="world"), rtol=1e-5, atol=1e-7)


def test_rotation_rate_matrix_and_law_decouple():
    rng = np.random.default_rng(12)
    tu = rng.normal(size=(5, 3))
    tu *= (rng.uniform(0, np.pi, 5) / np.linalg.norm(tu, axis=1))[:, None]
    np.testing.assert_allclose(np.einsum("bij,bj->bi", rotation_rate_matrix(tu), tu), -tu, atol=1e-12)
    np.testing.assert_allclose(rotation_rate_matrix(np.zeros(3)), -np.eye(3))
    # the law makes every component decay at the rate lambda: L xi = -lambda e
    e, xy, Z = np.concatenate([rng.normal(size=(5, 3)) * 0.1, tu], axis=1), rng.normal(size=(5, 2)) * 0.2, rng.uniform(0.5, 2, 5)
    xi = two_half_d_twist(e, xy, Z, 2.0)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", interaction_matrix(xy, Z, e[:, 3:]), xi), -2.0 * e, atol=1e-12)
    np.testing.assert_allclose(xi[2], two_half_d_twist(e[2], xy[2], Z[2], 2.0), atol=1e-15)


def test_reference_point_is_the_projected_marker_centre():
    rng = np.random.default_rng(13)
    ts = parse_trial_set(half_turn_set(0.3))
    K = ts.rig.left.K
    for _ in range(10):
        T = _pose_in_view(rng)
        uv = ts.rig.left.project(se3.transform_points(T, MARKER))
        oracle, _ = cv2.projectPoints(se3.transform_points(T, MARKER.mean(0)[None]), np.zeros(3), np.zeros(3), K, None)
        point, ok = diagonal_intersection_batch(uv)
        assert ok
        np.testing.assert_allclose(point, oracle.reshape(2), atol=1e-9)
    point, ok = diagonal_intersection_batch(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]))
    assert not ok and np.isnan(point).all()


@pytest.mark.parametrize("calibrated", [True, False])
def test_pi_rotation_turns_in_place_and_converges(calibrated):
    ts = parse_trial_set(half_turn_set(np.pi, calibrated))
    out = run_trial(ts, 0, "2.5d")
    assert out.result.status is Status.CONVERGED and out.row["success"], out.row
    # the reference point (the marker centre, on the optical axis) stays put while the marker turns
    assert out.row["max_distance_m"] - out.row["initial_distance_m"] < 1e-3


def test_refuses_monocular_sets_and_bad_gain():
    ts = corke_ibvs_example()
    with pytest.raises(ConfigError, match="eye_to_hand_stereo"):
        build_controller("2.5d", ts, ts.trials[0], make_plant(ts, ts.trials[0]), {})
    st = parse_trial_set(half_turn_set(0.3))
    uv = make_plant(st, st.trials[0]).features_at(st.trials[0].T_desired)
    with pytest.raises(ConfigError, match="gain"):
        TwoHalfDStereo(st.nominal_rig, st.T_b_cl_nominal, uv.views[0].uv, uv.views[1].uv, gain=0.0)


@pytest.mark.parametrize("calibrated", [True, False])
def test_batched_measurements_are_masked_where_the_controller_raises(calibrated):
    """measure_batch over pairs (a good one, parallel diagonals, a lost pixel, a negative disparity)
    is False exactly where TwoHalfDStereo.measure raises, and equal to it elsewhere; collinear points
    are masked by two_half_d_commands where rigid_align raises."""
    st = parse_trial_set(half_turn_set(0.3, calibrated))
    plant = make_plant(st, st.trials[0])
    desired = plant.features_at(st.trials[0].T_desired)
    controller = TwoHalfDStereo(st.nominal_rig, st.T_b_cl_nominal, desired.views[0].uv, desired.views[1].uv)
    good = plant.features_at(st.trials[0].T_initial)
    uv_l, uv_r = np.stack([good.views[0].uv] * 4), np.stack([good.views[1].uv] * 4)
    uv_l[1] = uv_r[1] = [[100.0, 100.0], [200.0, 100.0], [300.0, 100.0], [400.0, 100.0]]  # collinear: parallel diagonals
    uv_l[2, 3] = np.nan
    uv_r[3] = uv_l[3] + [60.0, 0.0]  # the rays meet behind the cameras
    rigs = controller._rigs
    xy, Z, P_cl, ok = measure_batch(rigs, np.zeros(4, int), uv_l, uv_r)
    assert ok.tolist() == [True, False, False, False]
    xy_0, Z_0, P_0 = controller.measure(uv_l[0], uv_r[0])
    np.testing.assert_array_equal(xy[0], xy_0)
    np.testing.assert_array_equal(P_cl[0], P_0)
    assert Z[0] == Z_0
    for i in (1, 2, 3):
        with pytest.raises(DegenerateGeometryError):
            controller.measure(uv_l[i], uv_r[i])
    _, ok_points = diagonal_intersection_batch(uv_l)
    assert ok_points.tolist() == [True, False, False, True]
    # points collinear in space (not reachable through images with defined diagonals)
    line = np.outer([0.0, 1.0, 2.0, 3.0], [0.01, 0.02, 0.0]) + [0.0, 0.0, 1.0]
    with pytest.raises(DegenerateGeometryError):
        rigid_align(line, controller._goal[2][0])
    goal = tuple(np.concatenate([g, g]) for g in controller._goal)
    u, log, ok = two_half_d_commands(np.zeros((2, 2)), np.ones(2), np.stack([P_0, line]), np.array([True, True]), goal,
                                     np.ones(2), np.stack([st.T_b_cl_nominal[:3, :3]] * 2))
    assert ok.tolist() == [True, False] and np.isfinite(u).all()
