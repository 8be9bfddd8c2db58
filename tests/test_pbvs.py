"""Tests of stereo6d.control.pbvs: PnP and rigid alignment against ground truth, the pi / pi/2
rotations (PBVS rotates in place), stereo eye-to-hand PBVS."""

from __future__ import annotations

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.control.pbvs import PBVSEyeInHand, estimate_pose_pnp, rigid_align
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.runner import Status
from stereo6d.trials import build_controller, corke_ibvs_example, make_plant, parse_trial_set, run_trial
from test_ibvs import rotation_set, stereo_set


def test_pnp_matches_ground_truth_over_random_poses():
    ts = corke_ibvs_example()
    rng = np.random.default_rng(0)
    for _ in range(50):
        T_t_c = se3.make_T(np.eye(3), [0, 0, 1.0]) @ se3.make_T(se3.random_rotation(rng, np.radians(40)), rng.uniform(-0.3, 0.3, 3))
        T_c_t = se3.inv(T_t_c)
        uv = ts.camera.project(se3.transform_points(T_c_t, ts.points))
        dp, dr = se3.pose_error(estimate_pose_pnp(ts.points, uv, ts.camera), T_c_t)
        assert dp < 1e-8 and dr < 1e-6  # arccos-based angle: ~sqrt(eps) resolution


def test_rigid_align_recovers_transform():
    rng = np.random.default_rng(1)
    P_b = rng.normal(size=(6, 3))
    T_a_b = se3.make_T(se3.random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(rigid_align(P_b, se3.transform_points(T_a_b, P_b)), T_a_b, atol=1e-12)
    with pytest.raises(DegenerateGeometryError):
        rigid_align(np.outer(np.arange(4.0), [1, 1, 0]), np.zeros((4, 3)))


def test_pi_rotation_pbvs_rotates_in_place():
    out = run_trial(parse_trial_set(rotation_set(np.pi)), 0, "pbvs")
    assert out.result.status is Status.CONVERGED and out.row["success"]
    d0 = out.row["initial_distance_m"]
    assert out.row["max_distance_m"] <= 1.1 * d0
    assert min(np.linalg.norm(T[:3, 3]) for T in out.T_true) >= 0.9 * d0


def test_half_pi_rotation_pbvs_converges():
    out = run_trial(parse_trial_set(rotation_set(np.pi / 2)), 0, "pbvs")
    assert out.result.status is Status.CONVERGED and out.row["success"]


def test_corke_example_pbvs_converges():
    assert run_trial(corke_ibvs_example(), 0, "pbvs").row["success"]


def test_stereo_pbvs_converges():
    out = run_trial(parse_trial_set(stereo_set()), 0, "pbvs")
    assert out.result.status is Status.CONVERGED, out.row
    assert out.row["final_position_error_m"] < 1e-3 and out.row["final_rotation_error_deg"] < 0.1


def test_gain_must_be_a_fraction():
    ts = corke_ibvs_example()
    with pytest.raises(ConfigError, match="gain"):
        PBVSEyeInHand(ts.camera, ts.points, np.eye(4), gain=1.5)


def test_pbvs_moves_lambda_per_vision_frame_under_zero_order_hold():
    """With vision at 30 ms and control at 4 ms the fraction is taken once per image, not per
    control step: after one frame period the remaining motion shrinks by (1 - lambda)."""
    from stereo6d.runner import LoopSettings, run

    ts = parse_trial_set(rotation_set(np.pi / 2))
    trial = ts.trials[0]
    plant = make_plant(ts, trial)
    controller = build_controller("pbvs", ts, trial, plant, {})
    settings = LoopSettings(control_period=0.004, vision_period=0.03, max_steps=200, feature_tolerance_px=None)
    result = run(plant, controller, settings, T_desired=trial.T_desired)
    rot = result.trace["rotation_error_deg"]
    fresh = np.flatnonzero(result.trace["fresh_frame"])
    ratios = rot[fresh[1:6]] / rot[fresh[0:5]]
    assert np.allclose(ratios, 1.0 - ts.controller.gain, atol=0.02), ratios
