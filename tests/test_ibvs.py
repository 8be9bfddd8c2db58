"""Tests of stereo6d.control.ibvs: Corke's example, the pi / pi/2 rotations about the optical axis,
stacked stereo eye-to-hand IBVS, the variants and the configuration errors."""

from __future__ import annotations


import numpy as np
import pytest

from stereo6d import se3
from stereo6d.control.ibvs import IBVS, DepthMode, InteractionMatrix, Solver, ibvs_velocity, stereo_twist_map
from stereo6d.errors import ConfigError
from stereo6d.plants import FreeFlyingEndEffector
from stereo6d.runner import Status
from stereo6d.trials import corke_ibvs_example, parse_trial_set, run_trial

CAMERA = {"fx": 800, "fy": 800, "cx": 500, "cy": 500, "width": 1000, "height": 1000}
SQUARE = [[-0.25, -0.25, 0.0], [-0.25, 0.25, 0.0], [0.25, 0.25, 0.0], [0.25, -0.25, 0.0]]


def rotation_set(angle: float, max_steps: int = 300) -> dict:
    """Camera 1 m in front of the square, rotated ``angle`` about its optical axis from the goal."""
    T_d = se3.make_T(np.eye(3), [0.0, 0.0, -1.0])
    T_0 = T_d @ se3.make_T(se3.exp_so3([0.0, 0.0, angle]), np.zeros(3))
    return {
        "setup": "eye_in_hand_mono", "camera": CAMERA, "target_points": SQUARE,
        "controller": {"gain": 0.08, "dt": 1.0, "max_steps": max_steps, "on_features_lost": "continue"},
        "trials": [{"id": "rot", "T_target_camera_initial": T_0.tolist(), "T_target_camera_desired": T_d.tolist()}],
    }


def stereo_set(noise: float = 0.0) -> dict:
    T_b_cl = se3.look_at([1.0, -0.8, 0.9], [0.5, 0.0, 0.4])
    marker = [[-0.04, -0.04, 0.0], [-0.04, 0.04, 0.0], [0.04, 0.04, 0.0], [0.04, -0.04, 0.0]]
    T_d = se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.5, 0.0, 0.4])
    T_0 = T_d @ se3.make_T(se3.exp_so3([0.2, -0.3, 0.5]), [0.05, -0.04, 0.03])
    rig = {"left": CAMERA, "right": CAMERA, "T_b_cl": T_b_cl.tolist(), "T_cl_cr": se3.make_T(np.eye(3), [0.12, 0, 0]).tolist()}
    return {
        "setup": "eye_to_hand_stereo", "rig": rig, "marker_points": marker, "pixel_noise_px": noise,
        "controller": {"gain": 0.1, "dt": 1.0, "max_steps": 600, "feature_tolerance_px": 0.05},
        "trials": [{"id": "s0", "T_b_ee_initial": T_0.tolist(), "T_b_ee_desired": T_d.tolist()}],
    }


def test_corke_example_converges_below_1px():
    out = run_trial(corke_ibvs_example(), 0, "ibvs")
    assert out.result.status is Status.CONVERGED
    assert out.row["final_feature_error_px"] < 1.0
    assert out.row["final_position_error_m"] < 0.01 and out.row["final_rotation_error_deg"] < 0.5
    assert not out.row["features_left_image"]


@pytest.mark.parametrize("interaction", list(InteractionMatrix))
@pytest.mark.parametrize("depth", [DepthMode.TRUE, DepthMode.CONSTANT, DepthMode.DESIRED])
def test_variants_converge_on_corke_example(interaction, depth):
    out = run_trial(corke_ibvs_example(), 0, "ibvs", {"interaction": interaction.value, "depth": depth.value})
    assert out.result.status is Status.CONVERGED, out.row


def test_pi_rotation_ibvs_retreats_and_never_converges():
    out = run_trial(parse_trial_set(rotation_set(np.pi)), 0, "ibvs")
    assert out.result.status is not Status.CONVERGED
    assert out.row["max_distance_m"] >= 3.0 * out.row["initial_distance_m"]
    # pure retreat: the optical axis keeps its orientation
    R0, R1 = out.T_true[0][:3, :3], out.T_true[-1][:3, :3]
    assert np.degrees(se3.pose_error(se3.make_T(R0, np.zeros(3)), se3.make_T(R1, np.zeros(3)))[1]) < 1e-3


def test_half_pi_rotation_ibvs_converges():
    out = run_trial(parse_trial_set(rotation_set(np.pi / 2)), 0, "ibvs")
    assert out.result.status is Status.CONVERGED
    assert out.row["success"]


def test_stereo_ibvs_converges_to_pose():
    out = run_trial(parse_trial_set(stereo_set()), 0, "ibvs")
    assert out.result.status is Status.CONVERGED, out.row
    assert out.row["final_position_error_m"] < 1e-3 and out.row["final_rotation_error_deg"] < 0.1


def test_stereo_ibvs_estimated_depth_and_dls_converge():
    ts = parse_trial_set(stereo_set())
    for options in ({"depth": "estimated"}, {"solver": "damped_least_squares", "damping": 1.0}):
        assert run_trial(ts, 0, "ibvs", options).result.status is Status.CONVERGED


def test_stereo_jacobian_matches_finite_differences():
    """J_x = [L_l M_l; L_r M_r] against central differences of the stereo pixels w.r.t. the EE command
    (centroid velocity + angular velocity, base frame), with true depths and the true rig."""
    ts = parse_trial_set(stereo_set())
    trial = ts.trials[0]
    plant = FreeFlyingEndEffector(ts.rig, ts.T_b_cl, ts.points, trial.T_initial)
    desired = plant.features_at(trial.T_desired)
    ctrl = IBVS.eye_to_hand_stereo(ts.rig, ts.T_b_cl, desired.views[0].uv, desired.views[1].uv, depth=DepthMode.ESTIMATED)
    obs = plant.observe()
    uvs = tuple(v.uv for v in obs.views)
    J = ctrl._jacobian(uvs, ctrl._depths(uvs, desired=False))
    c_ee = ts.points.mean(axis=0)

    def pixels(delta):
        R = se3.exp_so3(delta[3:]) @ trial.T_initial[:3, :3]
        p_c = trial.T_initial[:3, 3] + trial.T_initial[:3, :3] @ c_ee + delta[:3]
        obs = plant.features_at(se3.make_T(R, p_c - R @ c_ee))
        return np.concatenate([v.uv.ravel() for v in obs.views])

    from stereo6d.numdiff import numjac

    np.testing.assert_allclose(J, numjac(pixels, np.zeros(6), 1e-6), rtol=1e-5, atol=1e-3)


def test_twist_map_moves_centroid_correctly():
    rng = np.random.default_rng(1)
    R_c_b, c = se3.random_rotation(rng), rng.normal(size=3)
    u = rng.normal(size=6)
    M = stereo_twist_map(R_c_b, c)
    v_c, w_c = M[:3] @ u, M[3:] @ u
    # the centroid itself moves with R_c_b v
    np.testing.assert_allclose(v_c + np.cross(w_c, c), R_c_b @ u[:3], atol=1e-12)


def test_pinv_and_dls_solutions():
    rng = np.random.default_rng(2)
    J, e = rng.normal(size=(8, 6)), rng.normal(size=8)
    u, cond = ibvs_velocity(J, e, 0.5, Solver.PSEUDO_INVERSE)
    np.testing.assert_allclose(u, -0.5 * np.linalg.pinv(J) @ e, atol=1e-12)
    assert cond == pytest.approx(np.linalg.cond(J))
    mu = 0.3
    u, _ = ibvs_velocity(J, e, 0.5, Solver.DAMPED_LEAST_SQUARES, mu)
    np.testing.assert_allclose(u, -0.5 * J.T @ np.linalg.solve(J @ J.T + mu**2 * np.eye(8), e), atol=1e-12)
    u, cond = ibvs_velocity(np.zeros((8, 6)), e, 0.5, Solver.PSEUDO_INVERSE)
    assert cond == np.inf and np.all(u == 0)


def test_configuration_errors():
    cam = corke_ibvs_example().camera
    uv = np.array([[300.0, 300], [300, 700], [700, 700], [700, 300]])
    with pytest.raises(ConfigError, match="depth_provider"):
        IBVS.eye_in_hand(cam, uv)
    with pytest.raises(ConfigError, match="two cameras"):
        IBVS.eye_in_hand(cam, uv, depth=DepthMode.ESTIMATED)
    with pytest.raises(ConfigError, match="Z_constant"):
        IBVS.eye_in_hand(cam, uv, depth=DepthMode.CONSTANT)
    with pytest.raises(ConfigError, match="gain"):
        IBVS.eye_in_hand(cam, uv, depth=DepthMode.CONSTANT, Z_constant=1.0, gain=-1.0)
    with pytest.raises(ConfigError, match="Z_desired"):
        IBVS.eye_in_hand(cam, uv, depth_provider=lambda: np.ones(4), interaction=InteractionMatrix.MEAN)
    with pytest.raises(ConfigError, match="depth"):
        run_trial(corke_ibvs_example(), 0, "ibvs", {"depth": "guess"})
