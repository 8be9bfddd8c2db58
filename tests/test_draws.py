"""Tests of stereo6d.draws (the general-rotation and calibration draws), stereo6d.visibility and
stereo6d.canonical: stratification, acceptance rules, reproducibility, the canonical tasks' start
poses and path metrics."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.canonical import CanonicalTasks, canonical_trials, path_metrics
from stereo6d.draws import (
    ROTATION_BINS,
    CalibrationDraw,
    RotationDraw,
    draw_calibration,
    draw_trials,
    rotation_bin,
    stereo_trial_set,
)
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig
from stereo6d.trials import parse_trial_set
from stereo6d.visibility import facing_angles_deg, in_view, marker_normal

CAM = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
RIG = StereoRig.rectified(CAM, 0.12)
T_B_CL = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
P_EE = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
T_GOAL = T_B_CL @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])
SCENE = (RIG, T_B_CL, P_EE, T_GOAL)


def test_rotation_bins():
    assert [rotation_bin(a) for a in (0.0, 29.99, 30.0, 95.0, 150.0, 179.9, 180.0)] == [
        "0-30", "0-30", "30-60", "90-120", "150-180", "150-180", "150-180"]
    assert {rotation_bin(a) for a in np.linspace(0, 180, 181)} == set(ROTATION_BINS)


def test_facing_and_view():
    np.testing.assert_allclose(marker_normal(P_EE), [0.0, 0.0, 1.0])
    T_cl_goal = se3.inv(T_B_CL) @ T_GOAL
    assert facing_angles_deg(T_cl_goal, P_EE) == pytest.approx(0.0, abs=1e-6)
    tilted = T_cl_goal @ se3.make_T(se3.exp_so3([0.0, np.radians(40.0), 0.0]), np.zeros(3))
    back = T_cl_goal @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(facing_angles_deg(np.stack([tilted, back]), P_EE), [40.0, 180.0], atol=1e-6)
    assert in_view(RIG, T_cl_goal, P_EE, 10.0)
    assert not in_view(RIG, se3.make_T(np.eye(3), [0.5, 0.0, 0.0]) @ T_cl_goal, P_EE, 0.0)


def test_draw_is_stratified_observable_and_reproducible():
    draw = RotationDraw(n_trials=60, half_turn_every=10)
    trials = draw_trials(draw, *SCENE, np.random.default_rng(1))
    assert trials == draw_trials(draw, *SCENE, np.random.default_rng(1))
    kinds = Counter(t["kind"] for t in trials)
    assert kinds == {"general": 54, "half_turn": 6}
    bins = Counter(t["rotation_bin"] for t in trials if t["kind"] == "general")
    assert set(bins.values()) == {9} and set(bins) == set(ROTATION_BINS)
    T_cl_b = se3.inv(T_B_CL)
    for t in trials:
        T0, Td = np.array(t["T_b_ee_initial"]), np.array(t["T_b_ee_desired"])
        # the recorded angle is the geodesic angle between start and goal (scipy as the oracle)
        angle = np.degrees(Rotation.from_matrix(Td[:3, :3].T @ T0[:3, :3]).magnitude())
        assert angle == pytest.approx(t["angle_deg"], abs=1e-6)
        assert rotation_bin(t["angle_deg"]) == t["rotation_bin"]
        for T in (T0, Td):
            assert facing_angles_deg(T_cl_b @ T, P_EE) <= draw.facing_max_deg + 1e-9
            assert in_view(RIG, T_cl_b @ T, P_EE, draw.image_margin_px)
        if t["kind"] == "half_turn":
            np.testing.assert_allclose(Td, T_GOAL)
            assert t["angle_deg"] == 180.0
            # about the left optical axis: the marker normal keeps its direction
            np.testing.assert_allclose(T0[:3, :3] @ [0, 0, 1.0], T_GOAL[:3, :3] @ [0, 0, 1.0], atol=1e-12)
    assert max(t["angle_deg"] for t in trials if t["kind"] == "general") > 150.0


def test_accept_hook_and_errors():
    seen = []
    draw_trials(RotationDraw(n_trials=3), *SCENE, np.random.default_rng(2), accept=lambda T0, Td: seen.append(1) or len(seen) > 2)
    assert len(seen) > 3
    with pytest.raises(ConfigError, match="trial 0"):
        draw_trials(RotationDraw(n_trials=2, max_attempts=5), *SCENE, np.random.default_rng(3), accept=lambda T0, Td: False)
    with pytest.raises(ConfigError, match="facing_max_deg"):
        RotationDraw.from_config({"n_trials": 5, "facing_max_deg": 120})
    assert RotationDraw.from_config({"n_trials": 5, "other": 1}) == RotationDraw(n_trials=5)


def test_calibration_draw_builds_a_valid_trial_set():
    rng = np.random.default_rng(4)
    trial = draw_trials(RotationDraw(n_trials=1), *SCENE, rng)[0]
    nominal = draw_calibration(CalibrationDraw(), *SCENE[:3], np.array(trial["T_b_ee_desired"]), rng)
    assert nominal["margin"] > 0.2 and 0 <= nominal["rig_rotation_error_deg"] <= 60.0
    assert abs(nominal["fx"] / CAM.fx - 1) <= 0.2
    ts = parse_trial_set(stereo_trial_set(*SCENE, trial, {"gain": 3.0, "dt": 0.01, "max_steps": 10}, nominal))
    np.testing.assert_allclose(ts.trials[0].T_desired, trial["T_b_ee_desired"])
    assert ts.nominal_rig.baseline == pytest.approx(nominal["baseline_m"])


def test_canonical_tasks_start_where_they_say():
    trials = canonical_trials(CanonicalTasks(), *SCENE)
    by_id = {t["id"]: t for t in trials}
    assert {"optical_axis_rotation_180", "optical_axis_translation_+0.3", "image_plane_rotation_60", "general_motion_90"} <= set(by_id)
    T_cl_b = se3.inv(T_B_CL)
    T_cl_goal = T_cl_b @ T_GOAL
    half = T_cl_b @ np.array(by_id["optical_axis_rotation_180"]["T_b_ee_initial"])
    np.testing.assert_allclose(half[:3, 3], T_cl_goal[:3, 3], atol=1e-12)  # centroid at the origin of P_ee
    np.testing.assert_allclose(half[:3, :3], se3.exp_so3([0, 0, np.pi]) @ T_cl_goal[:3, :3], atol=1e-12)
    away = T_cl_b @ np.array(by_id["optical_axis_translation_+0.3"]["T_b_ee_initial"])
    np.testing.assert_allclose(away[:3, 3] - T_cl_goal[:3, 3], [0, 0, 0.3], atol=1e-12)
    assert canonical_trials(CanonicalTasks(enabled=False), *SCENE) == []
    with pytest.raises(ConfigError, match="image_plane_rotation"):
        canonical_trials(CanonicalTasks(image_plane_rotation_deg=(89.5,)), *SCENE)


def test_path_metrics_of_known_paths():
    T_cl_goal = se3.inv(T_B_CL) @ T_GOAL
    # a straight approach along the optical axis from 0.3 m farther: deviation 0, ratio 1
    poses = np.array([T_B_CL @ se3.make_T(np.eye(3), [0, 0, d]) @ T_cl_goal for d in np.linspace(0.3, 0.0, 31)])
    m = path_metrics(poses, *SCENE)
    assert m["path_deviation_m"] == pytest.approx(0.0, abs=1e-12) and m["path_length_ratio"] == pytest.approx(1.0)
    # the excursion: at the goal, the right camera (0.12 m to the right) sees a corner at (-0.16, 0.04, 1) m
    assert m["feature_excursion_px"] == pytest.approx(800 * math.hypot(0.16, 0.04), rel=1e-9)
    # a detour: out 0.1 m sideways and back along the line
    detour = np.array([T_B_CL @ se3.make_T(np.eye(3), [0.1 * math.sin(math.pi * s), 0, 0.3 * (1 - s)]) @ T_cl_goal
                       for s in np.linspace(0, 1, 101)])
    m = path_metrics(detour, *SCENE)
    assert m["path_deviation_m"] == pytest.approx(0.1, rel=1e-3)
    assert m["path_length_ratio"] > 1.1
    # a pure rotation: no straight line, no ratio
    assert path_metrics(np.repeat(T_GOAL[None], 3, axis=0), *SCENE)["path_length_ratio"] is None
