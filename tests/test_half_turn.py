"""A half turn has two equal ways round; the laws that measure an angle or a rotation take the same
one on every machine (stereo6d.conventions.angle_error, stereo6d.se3.log_so3), instead of the one
the last bit of a BLAS kernel leaves."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from stereo6d import se3
from stereo6d.conventions import HALF_TURN_AXIS_SIDE, HALF_TURN_TIE_RAD, angle_error, wrap_angle
from stereo6d.trials import parse_trial_set, run_trial, run_trials_batched


@pytest.mark.parametrize("e", [np.pi, -np.pi, np.pi + 1e-15, np.pi - 1e-15, -np.pi + 1e-12, 3 * np.pi, -5 * np.pi + 1e-9])
def test_a_half_turn_error_is_negative_whatever_rounding_left(e):
    assert angle_error(e) == pytest.approx(-np.pi, abs=1e-8) and angle_error(e) < 0


@given(st.floats(-20.0, 20.0))
def test_angle_error_is_the_wrapped_difference_away_from_the_tie(a):
    w = wrap_angle(a)
    assert -np.pi <= angle_error(a) < np.pi
    if abs(w) <= np.pi - HALF_TURN_TIE_RAD:
        assert angle_error(a) == w
    assert math.isclose(math.cos(angle_error(a)), math.cos(a), abs_tol=1e-9)


def _half_turns(axis: np.ndarray) -> list[np.ndarray]:
    """One half turn about ``axis`` computed along three paths that round differently."""
    u = axis / np.linalg.norm(axis)
    R = se3.exp_so3(np.pi * u)
    R_q = Rotation.from_rotvec(-np.pi * u).as_matrix()
    a = se3.exp_so3(0.7 * u)
    return [R, R_q, a @ se3.exp_so3((np.pi - 0.7) * u), se3.exp_so3((np.pi + 1e-12) * u)]


@pytest.mark.parametrize("axis", [[0, 0, 1], [0, 0, -1], [1, -1, 0], [0.3, -0.2, 0.9], [-2.0, 0.5, 0.1]])
def test_log_of_a_half_turn_takes_one_side_single_and_batched(axis):
    Rs = _half_turns(np.asarray(axis, float))
    single = np.array([se3.log_so3(R) for R in Rs])
    batched = se3.log_so3(np.stack(Rs))
    np.testing.assert_allclose(batched, single, atol=1e-9)
    for w in single:
        assert np.linalg.norm(w) == pytest.approx(np.pi, abs=2e-12) and w @ HALF_TURN_AXIS_SIDE > 0
        np.testing.assert_allclose(single[0], w, atol=1e-9)  # every path: the same vector


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.floats(0.0, np.pi - 2 * HALF_TURN_TIE_RAD))
@settings(max_examples=60)
def test_log_away_from_the_tie_is_scipys(axis, angle):
    u = np.asarray(axis)
    if np.linalg.norm(u) < 1e-3:
        return
    w_true = angle * u / np.linalg.norm(u)
    R = Rotation.from_rotvec(w_true).as_matrix()
    np.testing.assert_allclose(se3.log_so3(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-7)
    np.testing.assert_allclose(se3.log_so3(R[None])[0], se3.log_so3(R), atol=1e-9)


@pytest.mark.parametrize("delta", [1.5e-3, 9.9e-4, 1e-4, 1e-5, 2e-6, 1e-8])
def test_batched_log_near_a_half_turn_keeps_its_digits(delta):
    # the axis from a column of R + I alone is off by O(delta) (1.5e-3 rad at delta = 1e-3)
    rng = np.random.default_rng(3)
    u = rng.normal(size=(20, 3))
    w_true = (np.pi - delta) * u / np.linalg.norm(u, axis=1, keepdims=True)
    R = Rotation.from_rotvec(w_true).as_matrix()
    w = se3.log_so3(R)
    if delta < HALF_TURN_TIE_RAD:  # inside the tie: +-w_true, the side the rule picks
        w_true = w_true * np.where(w_true @ HALF_TURN_AXIS_SIDE < 0, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(w, w_true, atol=1e-11)


# --------------------------------------------------------------- closed loops: one way round everywhere
CAM = {"fx": 800.0, "fy": 800.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
T_B_CL = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
P_EE = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
T_GOAL = T_B_CL @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])


def _half_turn_set(tilt_rad: float, gain: float) -> object:
    """A half turn about the left optical axis through the marker centroid, off by ``tilt_rad``
    (a stand-in for the rounding of another machine), with a wrong nominal rig."""
    R_b_cl = T_B_CL[:3, :3]
    c_b = se3.transform_points(T_GOAL, P_EE.mean(axis=0)[None])[0]
    R_b = R_b_cl @ se3.exp_so3([0.0, 0.0, np.pi + tilt_rad]) @ R_b_cl.T
    T_initial = se3.make_T(R_b, c_b - R_b @ c_b) @ T_GOAL
    nominal = {**CAM, "fx": 850.0, "fy": 850.0, "cx": 330.0}
    T_cl_cr = se3.make_T(np.eye(3), [0.12, 0.0, 0.0]).tolist()
    T_b_cl_nominal = se3.make_T(R_b_cl @ se3.exp_so3([0.1, -0.15, 0.05]), T_B_CL[:3, 3])
    return parse_trial_set({
        "setup": "eye_to_hand_stereo",
        "rig": {"left": CAM, "right": CAM, "T_b_cl": T_B_CL.tolist(), "T_cl_cr": T_cl_cr},
        "nominal_rig": {"left": nominal, "right": nominal, "T_b_cl": T_b_cl_nominal.tolist(),
                        "T_cl_cr": se3.make_T(np.eye(3), [0.11, 0.0, 0.0]).tolist()},
        "marker_points": P_EE.tolist(),
        "controller": {"gain": gain, "dt": 0.01, "max_steps": 600, "feature_tolerance_px": 0.05},
        "trials": [{"id": "half_turn", "T_b_ee_initial": T_initial.tolist(), "T_b_ee_desired": T_GOAL.tolist()}],
    })


@pytest.mark.parametrize("method, gain", [("6d", 3.0), ("6d-smc", 3.0), ("ibvs-partitioned", 3.0), ("pbvs", 0.03),
                                          ("2.5d", 3.0)])
def test_an_exact_half_turn_goes_the_same_way_under_any_rounding(method, gain):
    """Rounding of 1e-12 rad either side of the half turn (far more than a kernel's) changes
    neither the outcome nor the path: the runs differ by about what the tilt itself moves."""
    rows = []
    for tilt in (-1e-12, 0.0, 1e-12):
        ts = _half_turn_set(tilt, gain)
        single = run_trial(ts, 0, method)
        batched = run_trials_batched([(ts, 0)], method)[0]
        assert (batched.row["status"], batched.row["steps"]) == (single.row["status"], single.row["steps"])
        rows.append((single.row, single.T_true))
    (first, T_first), others = rows[0], rows[1:]
    for row, T in others:
        assert (row["status"], row["steps"]) == (first["status"], first["steps"]), method
        # the same way round: the whole path within 1e-6 m and rad of the first (the other way
        # round passes half a turn away)
        assert np.max(np.abs(T[:, :3, 3] - T_first[:, :3, 3])) < 1e-6
        assert np.max(np.abs(T[:, :3, :3] - T_first[:, :3, :3])) < 1e-6
    # the partitioned scheme loses the marker on this way round under this rig's errors (the same
    # on every machine); the other laws converge
    expected = "features_lost" if method == "ibvs-partitioned" else "converged"
    assert first["status"] == expected, (method, first["status"], first.get("message"))


def test_a_planned_half_turn_goes_the_way_the_laws_turn():
    from stereo6d.trajectories import ConstantTrajectory, SmoothStart
    from stereo6d.visual_space import visual_error

    W_start = np.array([300.0, 200.0, 900.0, 0.1, -0.2, 0.3])
    for rounding in (-1e-15, 0.0, 1e-15):
        W_goal = W_start + [0, 0, 0, 0, 0, np.pi + rounding]
        plan = SmoothStart(W_start, ConstantTrajectory(W_goal), duration=2.0)
        W_mid, W_dot_mid, _ = plan(1.0)
        law_direction = -np.sign(visual_error(W_start, W_goal)[5])  # u = -lambda dW
        assert np.sign(W_dot_mid[5]) == law_direction == 1.0
        assert W_mid[5] == pytest.approx(W_start[5] + np.pi / 2)
