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


def _multi_rate_run(setup, gain):
    """PBVS at 4 ms control and 30 ms vision (frames 32 and 28 ms apart in turn): the true position
    and rotation errors at every frame, the first included."""
    from dataclasses import replace

    from stereo6d.runner import LoopSettings, run

    ts = parse_trial_set(rotation_set(np.pi / 2) if setup == "eye_in_hand" else stereo_set())
    if setup == "eye_to_hand":  # a 5 cm, 30 deg start error
        ts = replace(ts, trials=(replace(ts.trials[0], T_initial=ts.trials[0].T_desired @ se3.make_T(se3.exp_so3([0.3, -0.3, 0.3]), [0.03, -0.03, 0.03])),))
    trial = ts.trials[0]
    plant = make_plant(ts, trial)
    settings = LoopSettings(control_period=0.004, vision_period=0.03, max_steps=120, feature_tolerance_px=None)
    controller = replace(build_controller("pbvs", ts, trial, plant, {}), gain=gain, vision_period=settings.vision_period)
    result = run(plant, controller, settings, T_desired=trial.T_desired)
    frames = np.r_[0, np.flatnonzero(result.trace["fresh_frame"])]
    return result.trace["position_error_m"][frames], result.trace["rotation_error_deg"][frames]


@pytest.mark.parametrize("setup", ["eye_in_hand", "eye_to_hand"])
@pytest.mark.parametrize("gain", [0.1, 0.3])
def test_pbvs_leaves_one_minus_lambda_per_vision_frame_with_slower_vision(setup, gain):
    """The fraction is taken once per image (Corke §15.1): each command is held until the next frame,
    so every frame, the first included, leaves exactly (1 - lambda) of the remaining error, whether
    the frames come 32 or 28 ms apart. Before the command was divided by the previous interval (the
    control period at the first frame): lambda = 0.1 left 0.2 of the error after frame 1 and 0.3
    overshot, then the fraction alternated 0.875 lambda / 1.14 lambda."""
    dp, dr = _multi_rate_run(setup, gain)
    for errors in (dp, dr) if setup == "eye_to_hand" else (dr,):  # eye-in-hand: a pure rotation
        assert errors[0] > 0
        np.testing.assert_allclose(errors[1:] / errors[:-1], 1.0 - gain, rtol=1e-6)
    if setup == "eye_in_hand":
        assert np.all(dp < 1e-9)
