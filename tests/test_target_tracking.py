"""Tests of stereo6d.target_tracking: the desired provider relative to a filtered target, on the ideal
eye-to-hand plant with a scripted target (a small fixture below), and the metric helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.sixd import SixDController
from stereo6d.control.sliding_mode import visual_error
from stereo6d.errors import ConfigError, DegenerateGeometryError, ShapeError
from stereo6d.estimation import TargetFilterConfig
from stereo6d.plants import FreeFlyingEndEffector, Observation, View
from stereo6d.runner import LoopSettings, Status, run
from stereo6d.stereo import StereoRig
from stereo6d.target_tracking import (
    TargetTracker,
    TrackingController,
    estimate_lag,
    frame_samples,
    miscalibration_residual,
    recovery_time,
    relative_pose_errors,
    true_task_errors,
    visual_task_error,
)
from stereo6d.trajectories import relative_to_target
from stereo6d.visual_space import VisualSpace

CAM = PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480)
RIG = StereoRig.rectified(CAM, 0.12)
T_B_CL = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
P_MARKER = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
# both markers face the rig, 1 m in front of it, the target 0.15 m beside the end-effector
T_B_EE0 = T_B_CL @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [-0.08, 0.0, 1.0])
T_B_TARGET0 = T_B_CL @ se3.make_T(se3.exp_so3([np.pi, 0.1, 0.0]), [0.08, 0.02, 1.05])
DT, DT_VISION = 0.004, 0.030


class TargetScene:
    """Test fixture: the ideal eye-to-hand plant plus a target marker on a scripted path
    ``t -> T_b_target`` seen by the same (possibly moving) rig, with its own pixel noise and a chance
    of a missed target detection per frame. Frames carry their capture time."""

    def __init__(self, target_motion, *, T_b_ee=T_B_EE0, rig_motion=None, pixel_noise_px=0.0,
                 miss_probability=0.0, rng=None):
        self.inner = FreeFlyingEndEffector(RIG, T_B_CL if rig_motion is None else rig_motion(0.0), P_MARKER, T_b_ee,
                                           pixel_noise_px=pixel_noise_px, rng=rng, rig_motion=rig_motion)
        self.command_kind = self.inner.command_kind
        self.target_motion = target_motion
        self.pixel_noise_px = pixel_noise_px
        self.miss_probability = miss_probability
        self.rng = rng

    @property
    def time(self):
        return self.inner.time

    def _target_views(self, noisy: bool):
        P_cl = se3.transform_points(se3.inv(self.inner.T_b_cl) @ self.target_motion(self.time), P_MARKER)
        views = []
        for cam, P_c in ((RIG.left, P_cl), (RIG.right, se3.transform_points(RIG.T_cr_cl, P_cl))):
            uv, visible = cam.project_visible(P_c)
            if noisy and self.pixel_noise_px > 0:
                uv = uv + self.rng.normal(0.0, self.pixel_noise_px, uv.shape)
            views.append(View(uv, visible))
        if noisy and self.miss_probability > 0 and self.rng.random() < self.miss_probability:
            views = [View(np.full((4, 2), np.nan), np.zeros(4, bool)) for _ in views]
        return tuple(views)

    def observe(self):
        obs = self.inner.observe()
        return Observation(obs.t, obs.views, self._target_views(noisy=True))

    def features_at(self, T_b_ee):
        obs = self.inner.features_at(T_b_ee)
        return Observation(obs.t, obs.views, self._target_views(noisy=False))

    def joint_state(self):
        return None

    def apply(self, command, dt):
        self.inner.apply(command, dt)

    def true_pose(self):
        return self.inner.true_pose()

    def log(self):
        return {"T_b_ee": self.inner.T_b_ee, "T_b_target": self.target_motion(self.time)}


def line_target(v_b, t_start=0.0):
    """Constant-velocity translation ``v_b`` (3,) [m/s] of the target from ``t_start`` on."""
    v_b = np.asarray(v_b, float)
    return lambda t: se3.make_T(T_B_TARGET0[:3, :3], T_B_TARGET0[:3, 3] + max(t - t_start, 0.0) * v_b)


def static_target(t):
    return T_B_TARGET0


def _space():
    return VisualSpace(RIG)


def _closed_loop(target, feedforward, *, duration=3.0, gain=4.0, rng=None, noise=0.0, miss=0.0, rig_motion=None,
                 config=TargetFilterConfig(q_px=1e3, q_rad=1e-2)):
    scene = TargetScene(target, pixel_noise_px=noise, miss_probability=miss, rng=rng, rig_motion=rig_motion)
    space = _space()
    tracker = TargetTracker(space, filter_config=config, feedforward=feedforward, start_duration=0.5)
    law = SixDController(space, T_B_CL[:3, :3], tracker.trajectory, gain=gain)
    settings = LoopSettings(DT, int(round(duration / DT)), vision_period=DT_VISION, feature_tolerance_px=None)
    result = run(scene, TrackingController(law, tracker), settings)
    return scene, tracker, result


def test_offset_from_teach_by_showing_reproduces_the_desired_pose():
    scene = TargetScene(static_target)
    space = _space()
    T_b_ee_desired = T_B_EE0 @ se3.make_T(se3.exp_so3([0.0, 0.0, 0.3]), [0.02, -0.03, 0.01])
    desired = scene.features_at(T_b_ee_desired)
    tracker = TargetTracker.teach_by_showing(space, desired, align_to_frame=False)
    W_ee_desired = space.pose(desired.views[0].uv, desired.views[1].uv)
    W_target = space.pose(desired.target_views[0].uv, desired.target_views[1].uv)
    W_sd = relative_to_target(W_target, np.zeros(6), np.zeros(6), tracker.offset)[0]
    # angles compared wrapped: the marker's roll sits at +-pi, where rounding picks either sign
    np.testing.assert_allclose(visual_error(W_sd, W_ee_desired), 0.0, atol=1e-9)
    # the smooth start begins at the end-effector's current pose and ends on the task
    obs = scene.observe()
    W_ee = space.pose(obs.views[0].uv, obs.views[1].uv)
    W0, W0_dot, _ = tracker(0.0, obs)
    np.testing.assert_allclose(visual_error(W0, W_ee), 0.0, atol=1e-9)
    np.testing.assert_allclose(W0_dot, 0.0, atol=1e-12)
    np.testing.assert_allclose(visual_error(tracker(tracker.start_duration, obs)[0], W_ee_desired), 0.0, atol=1e-6)


def test_task_is_invariant_to_a_rig_move_on_exact_images():
    # EE held at the desired relative pose; the rig turned 35 deg and shifted 0.3 m: the task the
    # tracker derives from the new images is still met (exact projections, nominal rig = true rig)
    T_b_ee_desired = T_B_EE0
    moved = T_B_CL @ se3.make_T(se3.exp_so3([0.0, np.radians(35.0), 0.0]), [0.3, 0.0, 0.0])
    for T_b_cl in (T_B_CL, moved):
        scene = TargetScene(static_target, T_b_ee=T_b_ee_desired, rig_motion=lambda t, T=T_b_cl: T)
        obs = scene.features_at(T_b_ee_desired)
        tracker = TargetTracker.teach_by_showing(_space(), TargetScene(static_target).features_at(T_b_ee_desired))
        err_px, err_rad = visual_task_error(_space(), tracker.offset, obs)
        assert err_px < 1e-6 and err_rad < 1e-9
        # while the EE 1 cm off the task is seen as about rho * 1 cm
        off = visual_task_error(_space(), tracker.offset, scene.features_at(T_b_ee_desired @ se3.make_T(np.eye(3), [0.01, 0, 0])))[0]
        assert off == pytest.approx(0.01 * _space().rho, rel=0.05)


def test_true_task_errors_are_the_task_error_of_exact_images():
    rng = np.random.default_rng(3)
    tracker = TargetTracker.teach_by_showing(_space(), TargetScene(static_target).features_at(T_B_EE0))
    moved = T_B_CL @ se3.make_T(se3.exp_so3([0.0, np.radians(35.0), 0.0]), [0.3, 0.0, 0.0])
    T_b_cl, T_b_ee, T_b_target, expected = [], [], [], []
    for k in range(6):
        rig_pose = T_B_CL if k % 2 == 0 else moved
        T_ee = T_B_EE0 @ se3.exp_twist(np.r_[rng.normal(0.0, 0.005, 3), rng.normal(0.0, 0.02, 3)])
        scene = TargetScene(static_target, T_b_ee=T_ee, rig_motion=lambda t, T=rig_pose: T)
        expected.append(visual_task_error(_space(), tracker.offset, scene.features_at(T_ee)))
        T_b_cl.append(rig_pose), T_b_ee.append(T_ee), T_b_target.append(T_B_TARGET0)
    px, rad = true_task_errors(_space(), tracker.offset, RIG, np.array(T_b_cl), np.array(T_b_ee), np.array(T_b_target),
                               P_MARKER, P_MARKER)
    np.testing.assert_allclose(np.c_[px, rad], np.array(expected), rtol=1e-9, atol=1e-9)
    assert np.all(px > 1.0)  # the perturbations are seen
    # at the taught relative pose it is zero wherever the rig is
    px0, rad0 = true_task_errors(_space(), tracker.offset, RIG, np.array([T_B_CL, moved]), np.array([T_B_EE0] * 2),
                                 np.array([T_B_TARGET0] * 2), P_MARKER, P_MARKER)
    assert np.all(px0 < 1e-6) and np.all(rad0 < 1e-9)
    # a marker behind a camera has no error
    behind = T_B_CL @ se3.make_T(np.eye(3), [0.0, 0.0, -1.0])
    assert np.isnan(true_task_errors(_space(), tracker.offset, RIG, T_B_CL[None], behind[None], T_B_TARGET0[None],
                                     P_MARKER, P_MARKER)[0][0])
    with pytest.raises(ShapeError, match="T_b_ee"):
        true_task_errors(_space(), tracker.offset, RIG, np.array([T_B_CL] * 2), T_B_EE0[None], np.array([T_B_TARGET0] * 2),
                         P_MARKER, P_MARKER)


def test_feedforward_halves_the_tracking_error_of_a_constant_velocity_target():
    rmse = {}
    for ff in (True, False):
        scene, tracker, result = _closed_loop(line_target([0.0, 0.1, 0.0], t_start=0.5), ff, duration=2.5,
                                              rng=np.random.default_rng(0), noise=0.1)
        assert result.status is Status.COMPLETED
        t, err = frame_samples(result.trace, "tracking_error_px")
        rmse[ff] = float(np.sqrt(np.mean(err[t > 1.5] ** 2)))
    # without feedforward the proportional law lags by v / gain: 0.1 m/s * rho / 4 ~ 170 px
    assert rmse[False] > 100.0
    assert rmse[True] < 0.5 * rmse[False]
    assert rmse[True] < 20.0


def test_ground_truth_relative_pose_holds_on_a_moving_target():
    scene, tracker, result = _closed_loop(line_target([0.0, 0.05, 0.02], t_start=0.5), True, duration=2.5)
    T_target_ee_desired = se3.inv(T_B_TARGET0) @ T_B_EE0
    dp, dr = relative_pose_errors(result.trace["T_b_target"], result.trace["T_b_ee"], T_target_ee_desired)
    late = result.trace["t"] > 1.5
    assert np.max(dp[late]) < 2e-3
    assert np.degrees(np.max(dr[late])) < 0.5


def test_missed_detections_predict_only_and_tracking_continues():
    scene, tracker, result = _closed_loop(line_target([0.0, 0.05, 0.0], t_start=0.5), True, duration=2.0,
                                          rng=np.random.default_rng(3), noise=0.1, miss=0.3)
    assert result.status is Status.COMPLETED
    missed = np.asarray(result.trace["target_missed"], bool)
    assert 0.15 < tracker.n_missed / tracker.n_frames < 0.45
    assert np.count_nonzero(missed) == tracker.n_missed
    assert np.all(np.isnan(result.trace["W_target_meas"][missed]))
    assert not np.any(result.trace["target_updated"][missed])
    t, err = frame_samples(result.trace, "tracking_error_px")
    late = (t > 1.2) & np.isfinite(err)
    assert np.sqrt(np.mean(err[late] ** 2)) < 30.0


def test_an_outlier_is_gated_and_does_not_move_the_task():
    scene = TargetScene(static_target)
    tracker = TargetTracker(_space())
    obs0 = scene.observe()
    W0 = tracker(0.0, obs0)[0]
    for k in range(1, 5):
        tracker(k * DT_VISION, Observation(k * DT_VISION, obs0.views, obs0.target_views))
    bad = tuple(View(v.uv + [60.0, 0.0], v.visible) for v in obs0.target_views)
    W_bad = tracker(0.15, Observation(0.15, obs0.views, bad))[0]
    assert tracker.log["target_gated"] and not tracker.log["target_updated"]
    np.testing.assert_allclose(W_bad, W0, atol=1e-6)


def test_prediction_bridges_held_frames_and_latency():
    # a target moving at constant visual velocity: between frames (and with the frame 2 periods old)
    # the provider extrapolates to the control time
    scene = TargetScene(line_target([0.0, 0.05, 0.0]))
    space = _space()
    tracker = TargetTracker(space, filter_config=TargetFilterConfig(q_px=1e3, q_rad=1e-2), start_duration=1e-3)
    frames = []
    for k in range(40):
        frames.append(scene.observe())
        for _ in range(round(DT_VISION / DT) if k % 2 else round(DT_VISION / DT) + 1):
            scene.apply(np.zeros(6), DT)
        t = scene.time
        obs = frames[-3] if len(frames) >= 3 else frames[0]  # two frames of latency
        tracker(t, obs)
    W_true = space.pose(*(v.uv for v in scene.features_at(T_B_EE0).target_views))
    np.testing.assert_allclose(tracker.log["W_target_hat"][:3], W_true[:3], atol=2.0)
    assert np.linalg.norm(tracker.log["W_sd_dot"][:3]) > 0.9 * 0.05 * space.rho


def test_without_feedforward_the_rates_are_zero_and_the_pose_is_the_same():
    scene = TargetScene(line_target([0.0, 0.1, 0.0]))
    a = TargetTracker(_space(), feedforward=True, start_duration=0.1)
    b = TargetTracker(_space(), feedforward=False, start_duration=0.1)
    for k in range(10):
        obs = scene.observe()
        out_a, out_b = a(scene.time, obs), b(scene.time, obs)
        for _ in range(7):
            scene.apply(np.zeros(6), DT)
    np.testing.assert_allclose(out_a[0], out_b[0])
    assert np.linalg.norm(out_a[1]) > 0
    np.testing.assert_array_equal(out_b[1], 0.0)
    np.testing.assert_array_equal(out_b[2], 0.0)
    # the task's rate is still logged, for the residual the feedforward would have removed
    np.testing.assert_allclose(b.log["W_task_dot"], out_a[1])


def test_boundary_errors():
    scene = TargetScene(static_target)
    obs = scene.observe()
    lost = Observation(obs.t, obs.views, tuple(View(np.full((4, 2), np.nan), np.zeros(4, bool)) for _ in range(2)))
    with pytest.raises(DegenerateGeometryError):
        TargetTracker(_space())(0.0, lost)
    with pytest.raises(DegenerateGeometryError):
        TargetTracker.teach_by_showing(_space(), lost)
    with pytest.raises(ShapeError):
        TargetTracker(_space())(0.0, "frame")
    with pytest.raises(ConfigError):
        TargetTracker(_space(), start_duration=0.0)
    with pytest.raises(ConfigError):
        TargetTracker("space")
    with pytest.raises(ConfigError):
        TargetTracker(_space()).trajectory(0.0)
    with pytest.raises(ConfigError):
        TrackingController(object(), "tracker")


def test_relative_pose_errors_against_se3_pose_error():
    rng = np.random.default_rng(1)
    T_t = np.stack([se3.make_T(se3.random_rotation(rng), rng.normal(size=3)) for _ in range(5)])
    T_e = np.stack([se3.make_T(se3.random_rotation(rng), rng.normal(size=3)) for _ in range(5)])
    T_d = se3.make_T(se3.random_rotation(rng), rng.normal(size=3))
    dp, dr = relative_pose_errors(T_t, T_e, T_d)
    for k in range(5):
        p_ref, r_ref = se3.pose_error(se3.inv(T_t[k]) @ T_e[k], T_d)
        assert dp[k] == pytest.approx(p_ref, abs=1e-12)
        assert dr[k] == pytest.approx(r_ref, abs=1e-9)


def test_estimate_lag_and_recovery_time():
    t = np.arange(0.0, 4.0, 0.004)
    ref = np.column_stack([np.sin(2.0 * t), np.cos(1.3 * t)])
    delayed = np.column_stack([np.sin(2.0 * (t - 0.12)), np.cos(1.3 * (t - 0.12))])
    assert estimate_lag(t, delayed, ref, max_lag=0.5) == pytest.approx(0.12, abs=0.002)
    assert estimate_lag(t, ref, ref, max_lag=0.5) == 0.0
    err = np.where(t < 1.0, 0.5, 10.0 * np.exp(-3.0 * (t - 1.0)))
    # 10 e^{-3 s} < 2 from s = ln(5)/3
    assert recovery_time(t, err, 1.0, 2.0) == pytest.approx(math.log(5.0) / 3.0, abs=0.005)
    assert recovery_time(t, np.full_like(t, 0.1), 1.0, 2.0) == 0.0
    assert recovery_time(t, np.full_like(t, 3.0), 1.0, 2.0) == math.inf
    with pytest.raises(ShapeError):
        recovery_time(t, err[:-1], 1.0, 2.0)


def test_miscalibration_residual_matches_a_kinematic_loop():
    """The quasi-static residual against an Euler simulation of ``ė = Q (Ẇ_ff − α e) − Ẇ_task`` with
    the rig turned 35 deg about an axis normal to the task's velocity (closed form:
    ``|I − Q⁻¹| = 2 sin(35°/2)``)."""
    alpha, v = 10.0, np.array([300.0, 0.0, 0.0])
    R_hat = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])[:3, :3]
    R_true = R_hat @ se3.exp_so3(np.radians(35.0) * np.array([0.0, 1.0, 0.0]))
    Q = R_true.T @ R_hat  # R_V_cl = I
    rates = np.tile(np.r_[v, 0.0, 0.0, 0.0], (2, 1))
    for feedforward in (True, False):
        e = np.zeros(3)
        for _ in range(5000):  # 5 s at 1 ms, 50 time constants
            e += 1e-3 * (Q @ ((v if feedforward else 0.0) - alpha * e) - v)
        got = miscalibration_residual(np.stack([R_true, R_true]), R_hat, np.eye(3), rates, alpha, feedforward)
        assert got == pytest.approx([np.linalg.norm(e)] * 2, rel=1e-6)
    ff = miscalibration_residual(R_true[None], R_hat, np.eye(3), rates[:1], alpha, True)[0]
    assert ff == pytest.approx(2.0 * np.sin(np.radians(17.5)) * 300.0 / alpha, rel=1e-9)
    assert miscalibration_residual(R_hat[None], R_hat, np.eye(3), rates[:1], alpha, True)[0] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ConfigError, match="alpha"):
        miscalibration_residual(R_hat[None], R_hat, np.eye(3), rates[:1], 0.0, True)
    with pytest.raises(ShapeError):
        miscalibration_residual(R_hat[None], R_hat, np.eye(3), rates, alpha, True)
