"""Closed-loop tests of the 6D controllers on the ideal eye-to-hand plant: convergence, the
Q + Q^T > 0 bound under rig rotation errors, uncalibrated intrinsics, 180 deg about the optical axis,
tracking with feed-forward, the trial-set factories."""

import math

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.sixd import SixDController, SixDLaw, make_controller
from stereo6d.errors import ConfigError
from stereo6d.plants import FreeFlyingEndEffector, Observation, View
from stereo6d.runner import LoopSettings, Status, run
from stereo6d.stereo import StereoRig
from stereo6d.visual_space import VisualSpace, convergence_margin, exact_image_jacobian, image_jacobian_inv

CAM = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
RIG = StereoRig.rectified(CAM, 0.12)
T_B_CL = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
P_EE = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
# the goal: marker facing the left camera 1 m in front of it
T_B_EE_DESIRED = T_B_CL @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])
T_B_EE_INITIAL = se3.make_T(se3.exp_so3([0.2, 0.4, 0.3]) @ T_B_EE_DESIRED[:3, :3], T_B_EE_DESIRED[:3, 3] + [0.05, 0.05, -0.05])


def rotated_about_left_camera(axis, deg):
    """Assumed R_b_cl: the true one rotated by deg about an axis of the left camera frame."""
    return T_B_CL[:3, :3] @ se3.exp_so3(math.radians(deg) * np.asarray(axis, float))


def servo(R_assumed=None, nominal=RIG, T_initial=T_B_EE_INITIAL, gain=2.0, law=SixDLaw.PROPORTIONAL, steps=3000,
          settings=None, **kwargs):
    plant = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_initial)
    desired = plant.features_at(T_B_EE_DESIRED)
    R_assumed = T_B_CL[:3, :3] if R_assumed is None else R_assumed
    ctrl = SixDController.teach_by_showing(VisualSpace(nominal), R_assumed, desired, gain=gain, law=law, **kwargs)
    settings = settings or LoopSettings(0.004, steps, feature_tolerance_px=0.01, on_features_lost="continue")
    return run(plant, ctrl, settings, desired=desired, T_desired=T_B_EE_DESIRED), plant


def margin(R_assumed, nominal=RIG):
    space = VisualSpace(nominal)
    W = space.pose(*[v.uv for v in FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_DESIRED).observe().views])
    J = exact_image_jacobian(space, RIG, se3.inv(T_B_CL), se3.transform_points(T_B_EE_DESIRED, P_EE))
    return convergence_margin(J, image_jacobian_inv(W[3:], space.frame.R_V_cl @ R_assumed.T, space.rho))


def assert_reached_goal(result):
    assert result.status is Status.CONVERGED, result.message
    assert result.final("position_error_m") < 1e-3
    assert result.final("rotation_error_deg") < 0.1


@pytest.mark.parametrize("law", list(SixDLaw))
def test_calibrated_converges_and_logs_cos_beta(law):
    result, _ = servo(law=law)
    assert_reached_goal(result)
    for key in ("W_s", "dW", "cos_beta_s", "cond"):
        assert key in result.trace
    assert np.all(result.trace["cos_beta_s"][:-1] > 0.5)
    # no local minimum: the visual error decays monotonically after a few steps
    err = np.linalg.norm(result.trace["dW"][5:-1, :3], axis=1)
    assert np.all(np.diff(err) <= 1e-9)


@pytest.mark.parametrize("axis", [(0, 0, 1), (1, 0, 0), (0, 1, 0)])
@pytest.mark.parametrize("deg", [45.0, 80.0])
def test_converges_inside_the_q_bound(axis, deg):
    R_assumed = rotated_about_left_camera(axis, deg)
    assert margin(R_assumed) == pytest.approx(math.cos(math.radians(deg)), abs=1e-6)
    result, _ = servo(R_assumed, gain=8.0, steps=4000)
    assert_reached_goal(result)


@pytest.mark.parametrize("law", list(SixDLaw))
@pytest.mark.parametrize("deg", [100.0, 120.0, 180.0])
def test_diverges_cleanly_outside_the_q_bound(law, deg):
    R_assumed = rotated_about_left_camera((0, 0, 1), deg)
    assert margin(R_assumed) < 0
    # start near the goal so that the growing error crosses the runner's bound (5 x initial) while
    # every feature is still in the images (the runner judges divergence on visible features only)
    T_initial = se3.make_T(se3.exp_so3([0.02, 0.03, 0.0]) @ T_B_EE_DESIRED[:3, :3], T_B_EE_DESIRED[:3, 3] + [0.0, 0.02, 0.01])
    settings = LoopSettings(0.004, 4000, feature_tolerance_px=0.01, on_features_lost="continue", divergence_factor=5.0)
    result, _ = servo(R_assumed, T_initial=T_initial, law=law, gain=4.0, settings=settings)
    assert result.status is Status.DIVERGED, result.message
    assert "non-finite" not in result.message
    commands = result.trace["command"][:-1]  # the last row is the stopping check (no command)
    assert np.all(np.isfinite(commands))


def test_uncalibrated_intrinsics_baseline_and_rig_orientation():
    """+20 % focal length, principal point off by (30, -25) px, baseline -25 %, rig rotation 30 deg off:
    still inside the bound, so the EE reaches the taught pose."""
    cam = PinholeCamera(960.0, 960.0, 350.0, 215.0, 640, 480)
    nominal = StereoRig.rectified(cam, 0.09)
    R_assumed = rotated_about_left_camera(np.array([1.0, 1.0, 1.0]) / math.sqrt(3.0), 30.0)
    assert margin(R_assumed, nominal) > 0.5
    result, _ = servo(R_assumed, nominal, gain=4.0, steps=4000)
    assert_reached_goal(result)


def test_general_nominal_rig_with_dlt_converges():
    cam = PinholeCamera(880.0, 860.0, 300.0, 250.0, 640, 480)
    nominal = StereoRig(cam, cam, se3.make_T(se3.exp_so3([0.0, 0.03, 0.0]), [0.13, 0.005, 0.0]))
    result, _ = servo(nominal=nominal, gain=4.0, steps=3000)
    assert_reached_goal(result)


def test_half_turn_about_the_optical_axis_rotates_in_place():
    """The classical failure case: 180 deg about the left camera's optical axis. The 6D law rotates in
    place, the depth stays put (no retreat)."""
    T_initial = T_B_CL @ se3.make_T(se3.exp_so3([0.0, 0.0, np.pi]), np.zeros(3)) @ se3.inv(T_B_CL) @ T_B_EE_DESIRED
    for law in SixDLaw:
        result, plant = servo(T_initial=T_initial, gain=4.0, law=law)
        assert_reached_goal(result)
        W = result.trace["W_s"][:-1]
        assert np.ptp(W[:, 2]) < 1.0  # z_s within 1 px = 0.15 mm of depth
        assert np.all(result.trace["all_visible"])


def test_tracking_with_feed_forward():
    space = VisualSpace(RIG)
    W0 = space.pose(*[v.uv for v in FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_DESIRED).observe().views])
    amp, w = np.array([60.0, 40.0, 100.0, 0.1, 0.1, 0.2]), 2.0

    def trajectory(t):
        return W0 + amp * math.sin(w * t), amp * w * math.cos(w * t), -amp * w * w * math.sin(w * t)

    errors = {}
    for feed_forward in (True, False):
        plant = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_DESIRED)
        desired = trajectory if feed_forward else (lambda t: (trajectory(t)[0], np.zeros(6), np.zeros(6)))
        ctrl = SixDController(space, T_B_CL[:3, :3], desired, gain=4.0)
        result = run(plant, ctrl, LoopSettings(0.004, 1000, feature_tolerance_px=None))
        assert result.status is Status.COMPLETED
        errors[feed_forward] = np.abs(result.trace["dW"][500:, :3]).max()
    assert errors[True] < 1.0 < errors[False]
    assert errors[True] < 0.05 * errors[False]


def test_vision_at_30ms_with_latency_converges():
    settings = LoopSettings(0.004, 4000, vision_period=0.030, latency_frames=1, feature_tolerance_px=0.01)
    for law in SixDLaw:
        result, _ = servo(gain=2.0, law=law, settings=settings)
        assert_reached_goal(result)


def test_lost_features_end_the_run_cleanly():
    plant = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL)
    ctrl = SixDController.teach_by_showing(VisualSpace(RIG), T_B_CL[:3, :3], plant.features_at(T_B_EE_DESIRED))
    obs = plant.observe()
    uv = obs.views[0].uv.copy()
    uv[1] = np.nan
    lost = Observation(obs.t, (View(uv, np.array([True, False, True, True])), obs.views[1]))
    from stereo6d.errors import DegenerateGeometryError

    with pytest.raises(DegenerateGeometryError):
        ctrl.step(ctrl.initial_state(lost, None), lost, None, 0.0, 0.004)


def trial_set_dict(**controller):
    def rig(r, T):
        return {"left": r.left.to_dict(), "right": r.right.to_dict(), "T_b_cl": T.tolist(), "T_cl_cr": r.T_cl_cr.tolist()}

    nominal = StereoRig.rectified(PinholeCamera(880.0, 880.0, 330.0, 230.0, 640, 480), 0.11)
    T_nominal = se3.make_T(rotated_about_left_camera((0, 1, 0), 25.0), T_B_CL[:3, 3])
    return {
        "setup": "eye_to_hand_stereo",
        "rig": rig(RIG, T_B_CL),
        "nominal_rig": rig(nominal, T_nominal),
        "marker_points": P_EE.tolist(),
        "controller": {"gain": 3.0, "dt": 0.004, "max_steps": 4000, "feature_tolerance_px": 0.01,
                       "on_features_lost": "continue", **controller},
        "trials": [{"id": "a", "T_b_ee_initial": T_B_EE_INITIAL.tolist(), "T_b_ee_desired": T_B_EE_DESIRED.tolist()}],
    }


@pytest.mark.parametrize("method", ["6d", "6d-smc"])
def test_trial_set_factories(method):
    from stereo6d.trials import parse_trial_set, run_trial

    outcome = run_trial(parse_trial_set(trial_set_dict()), 0, method)
    assert outcome.row["status"] == "converged"
    assert outcome.row["success"]


def test_factory_rejects_bad_options_and_setups():
    from stereo6d.trials import corke_ibvs_example, make_plant, parse_trial_set

    ts = parse_trial_set(trial_set_dict())
    plant = make_plant(ts, ts.trials[0])
    with pytest.raises(ConfigError, match="max_linear_speed"):
        make_controller(ts, ts.trials[0], plant, {"max_linear_speed": -1})
    # options of other methods are ignored
    make_controller(ts, ts.trials[0], plant, {"interaction": "mean", "rho": 5000})
    mono = corke_ibvs_example()
    with pytest.raises(ConfigError, match="eye_to_hand_stereo"):
        make_controller(mono, mono.trials[0], make_plant(mono, mono.trials[0]), {})


def test_speed_limits_keep_the_direction():
    result, _ = servo(max_linear_speed=0.02, max_angular_speed=0.2, gain=4.0, steps=6000)
    assert_reached_goal(result)
    u = result.trace["command"][:-1]
    assert np.linalg.norm(u[:, :3], axis=1).max() <= 0.02 + 1e-12
    assert np.linalg.norm(u[:, 3:], axis=1).max() <= 0.2 + 1e-12


def test_only_the_proportional_law_on_a_fixed_goal_is_constant_between_frames():
    space, goal = VisualSpace(RIG), np.zeros(6)
    assert SixDController(space, T_B_CL[:3, :3], goal).constant_between_frames
    assert not SixDController(space, T_B_CL[:3, :3], goal, law=SixDLaw.SLIDING_MODE).constant_between_frames
    assert not SixDController(space, T_B_CL[:3, :3], lambda t: (goal, goal, goal)).constant_between_frames
    # what the runner relies on: a step on the previous step's frame gives the previous output
    plant = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL)
    ctrl = SixDController.teach_by_showing(space, T_B_CL[:3, :3], plant.features_at(T_B_EE_DESIRED), gain=2.0)
    obs = plant.observe()
    first = ctrl.step(ctrl.initial_state(obs, None), obs, None, 0.0, 0.004)
    again = ctrl.step(first.state, obs, None, 0.004, 0.004)
    np.testing.assert_array_equal(again.command, first.command)
    assert again.log.keys() == first.log.keys()
    for key in first.log:
        np.testing.assert_array_equal(again.log[key], first.log[key])


@pytest.mark.parametrize("fixed_goal", [True, False])
def test_step_is_the_documented_proportional_law(fixed_goal):
    # the frame cache's J_img_hat^-1 (from the controller's stored rotation rows) and the command
    # against the public functions: u = J_img_hat^-1 (W_sd_dot - lambda dW)
    from stereo6d.control.sliding_mode import visual_error
    from stereo6d.visual_space import image_jacobian_cond

    plant = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL)
    space = VisualSpace(RIG)
    R_assumed = rotated_about_left_camera([0.0, 1.0, 0.0], 20.0)
    W_goal = space.pose(*(v.uv for v in plant.features_at(T_B_EE_DESIRED).views))
    rate = np.array([5.0, -3.0, 1.0, 0.05, -0.02, 0.1])
    desired = W_goal if fixed_goal else (lambda t: (W_goal + rate * t, rate, np.zeros(6)))
    ctrl = SixDController(space, R_assumed, desired, gain=2.5)
    obs = plant.observe()
    out = ctrl.step(ctrl.initial_state(obs, None), obs, None, 0.1, 0.004)
    W_s = space.pose(obs.views[0].uv, obs.views[1].uv)
    J_inv = image_jacobian_inv(W_s[3:], space.frame.R_V_cl @ R_assumed.T, space.rho)
    np.testing.assert_array_equal(out.state.frame.J_hat_inv, J_inv)
    W_sd, Wd_dot = (W_goal, np.zeros(6)) if fixed_goal else (W_goal + rate * 0.1, rate)
    dW = visual_error(W_s, W_sd)
    np.testing.assert_allclose(out.command, J_inv @ (Wd_dot - 2.5 * dW), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(out.log["dW"], dW)
    assert out.log["cond"] == image_jacobian_cond(W_s[4])
