"""Fault injection: each fault's defined behaviour, in real closed loops (stereo IBVS on the ideal
eye-to-hand plant, wrapped in the safety envelope): no NaN command, hold while the features are
untrustworthy, recovery to convergence, every event in the trace and the event list."""

import math

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.ibvs import IBVS, DepthMode
from stereo6d.errors import ConfigError
from stereo6d.faults import (
    DelayFrames,
    DropFrames,
    FaultyPlant,
    LoseAllPoints,
    NaNMeasurement,
    NoiseBurst,
    OccludePoint,
    PixelOutliers,
    RigBump,
    SaturateCommand,
    TargetLeavesView,
    bump_rig,
    faults_from_config,
)
from stereo6d.plants import FreeFlyingCamera, FreeFlyingEndEffector, Observation, View
from stereo6d.runner import LoopSettings, Status, run
from stereo6d.safety import SafetyEnvelope, SafetyLimits, SafetyStatus, safety_summary
from stereo6d.stereo import StereoRig

CAMERA = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
RIG = StereoRig.rectified(CAMERA, 0.1)
T_B_CL = se3.look_at([0.5, 0.0, 1.2], [0.5, 0.0, 0.2], up=[1.0, 0.0, 0.0])
P_EE = np.array([[0.03, 0.03, 0.0], [-0.03, 0.03, 0.0], [-0.03, -0.03, 0.0], [0.03, -0.03, 0.0]])
T_B_EE_DESIRED = se3.make_T(np.eye(3), [0.5, 0.0, 0.2])
T_B_EE_INITIAL = T_B_EE_DESIRED @ se3.make_T(se3.exp_so3([0.0, 0.0, math.radians(15)]), [0.03, -0.02, 0.04])
DT, VISION = 0.004, 0.032
SETTINGS = LoopSettings(DT, max_steps=1500, vision_period=VISION, feature_tolerance_px=None, on_features_lost="continue")


def scene(faults, seed=0, limits=SafetyLimits(vision_timeout=0.1)):
    plant = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL)
    desired = plant.features_at(T_B_EE_DESIRED)
    ibvs = IBVS.eye_to_hand_stereo(RIG, T_B_CL, desired.views[0].uv, desired.views[1].uv, gain=2.0, depth=DepthMode.ESTIMATED)
    return FaultyPlant(plant, faults, np.random.default_rng(seed)), SafetyEnvelope(ibvs, limits), desired


def run_scene(faults, **kw):
    plant, controller, desired = scene(faults, **kw)
    result = run(plant, controller, SETTINGS, desired=desired, T_desired=T_B_EE_DESIRED)
    assert result.status is Status.COMPLETED, result.message
    assert np.all(np.isfinite(result.trace["command"]))
    return plant, result


def window(result, t0, t1):
    t = result.trace["t"]
    return (t >= t0) & (t < t1)


def held(result, mask):
    return np.all(result.trace["command"][mask] == 0.0)


def test_faults_from_config_builds_each_kind():
    faults = faults_from_config(
        [
            {"kind": "occlude_point", "index": 2, "t_start": 1.0, "t_end": 2.0},
            {"kind": "lose_all_points", "t_start": 1.0},
            {"kind": "rig_bump", "t": 3.0},
            {"kind": "nan_measurement", "t": 0.5, "index": 1},
            {"kind": "target_leaves_view", "t_start": 1.0, "t_end": 1.5, "axis": [1, 0, 0]},
            {"kind": "pixel_outliers", "probability": 0.1, "magnitude_px": 20},
            {"kind": "drop_frames", "probability": 0.2, "t_end": 4.0},
            {"kind": "delay_frames", "frames": 2},
            {"kind": "noise_burst", "sigma_px": 2.0, "t_start": 1.0, "t_end": 2.0},
            {"kind": "saturate_command", "limit": 0.1},
        ]
    )
    assert faults[0] == OccludePoint(1.0, 2.0, index=2)
    assert faults[1] == LoseAllPoints(1.0, 1.5)
    assert faults[2] == RigBump(3.0, None, angle_deg=5.0, axis=(0.0, 1.0, 0.0))
    assert faults[3] == NaNMeasurement(0.5, None, camera=0, index=1)
    assert faults[4] == TargetLeavesView(1.0, 1.5, angle_deg=40.0, axis=(1.0, 0.0, 0.0))
    assert [type(f) for f in faults[5:]] == [PixelOutliers, DropFrames, DelayFrames, NoiseBurst, SaturateCommand]
    with pytest.raises(ConfigError, match=r"faults\[0\]\.index: missing"):
        faults_from_config([{"kind": "occlude_point"}])


def test_occluded_point_holds_then_recovers():
    plant, result = run_scene([OccludePoint(1.0, 1.6, index=2)])
    during = window(result, 1.0 + VISION, 1.6)
    assert held(result, during)
    assert np.all(result.trace["safety_status"][during] == SafetyStatus.HOLD_FEATURES_LOST)
    assert np.all(result.trace["fault_0_occlude_point"][window(result, 1.0 + DT, 1.6)])
    assert result.final("feature_error_px") < 0.5
    assert [(e["event"], round(e["t"], 3)) for e in plant.events] == [("start", 1.0), ("end", 1.6)]


def test_occlusion_touches_one_point_of_the_chosen_camera():
    plant = FaultyPlant(FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL), [OccludePoint(0.0, None, index=1, camera=1)], np.random.default_rng(0))
    obs = plant.observe()
    assert obs.views[0].all_visible and np.all(np.isfinite(obs.views[0].uv))
    assert obs.views[1].visible.tolist() == [True, False, True, True]
    assert np.isnan(obs.views[1].uv[1]).all() and np.isfinite(obs.views[1].uv[[0, 2, 3]]).all()


def test_all_points_lost_for_half_a_second():
    plant, controller, desired = scene([LoseAllPoints.starting(1.0, 0.5)])
    poses = []  # the true pose after each step
    result = run(plant, controller, SETTINGS, desired=desired, T_desired=T_B_EE_DESIRED,
                 on_step=lambda k, record: poses.append(plant.true_pose().copy()))
    during = window(result, 1.0 + VISION, 1.5)
    assert held(result, during)
    # the end-effector does not move during the hold: it keeps the pose it had when the hold began
    first = np.flatnonzero(during)[0]
    np.testing.assert_allclose(np.array(poses)[during], np.broadcast_to(poses[first - 1], (during.sum(), 4, 4)), rtol=0, atol=1e-12)
    assert se3.pose_error(poses[first - 1], poses[0])[0] > 0.01  # and it had moved before
    after = window(result, 1.5 + VISION, 1.6)
    assert np.all(result.trace["safety_status"][after] == SafetyStatus.OK)
    assert result.final("feature_error_px") < 0.5 and result.final("position_error_m") < 1e-4
    assert safety_summary(result.trace)["steps"]["HOLD_FEATURES_LOST"] >= int(0.5 / DT) - int(VISION / DT) - 1


def test_target_leaving_the_field_of_view():
    plant, result = run_scene([TargetLeavesView(1.0, 2.0, angle_deg=40.0)])
    during = window(result, 1.0 + VISION, 2.0)
    assert not np.any(result.trace["all_visible"][during])
    assert held(result, during)
    assert result.final("feature_error_px") < 0.5 and result.final("position_error_m") < 1e-4
    np.testing.assert_allclose(plant.plant.T_b_cl, T_B_CL, atol=1e-12)  # turned back at t_end


def test_rig_bump_is_absorbed_in_the_image():
    """A 5 deg knock of the rig moves every feature; the loop re-converges in the image, so the
    true pose ends where the bumped rig sees the desired features (the pose error is the bump's)."""
    plant, result = run_scene([RigBump(2.0, angle_deg=5.0)])
    err = result.trace["feature_error_px"]
    t = result.trace["t"]
    before, after = err[np.searchsorted(t, 2.0) - 1], err[np.searchsorted(t, 2.0 + 2 * VISION)]
    assert before < 1.0 and after > 50.0  # 800 px tan(5 deg) = 70 px
    assert result.final("feature_error_px") < 0.5
    assert np.all(result.trace["safety_status"] == SafetyStatus.OK)
    assert result.final("position_error_m") > 0.01
    np.testing.assert_allclose(se3.pose_error(plant.plant.T_b_cl, T_B_CL)[1], math.radians(5.0), atol=1e-9)
    assert plant.events == [{"t": pytest.approx(2.0, abs=DT), "fault": "rig_bump", "index": 0, "event": "applied"}]


def test_rig_bump_with_the_outlier_gate_costs_exactly_one_held_frame():
    # the bump moves every point ~70 px at once: the gate rejects the first frame after it, and the
    # next frame, compared with that one, is trusted again
    limits = SafetyLimits(vision_timeout=0.1, max_feature_jump_px=15.0)
    plant, result = run_scene([RigBump(2.0, angle_deg=5.0)], limits=limits)
    tr = result.trace
    gated = tr["safety_status"] == SafetyStatus.HOLD_OUTLIER
    k = np.flatnonzero(gated)
    first_frame_after = np.flatnonzero(tr["fresh_frame"] & (tr["t"] >= 2.0))[0]
    next_frame = np.flatnonzero(tr["fresh_frame"] & (tr["t"] > tr["t"][first_frame_after]))[0]
    np.testing.assert_array_equal(k, np.arange(first_frame_after, next_frame))  # that frame's steps, no more
    assert held(result, gated) and np.all(tr["safety_status"][~gated] == SafetyStatus.OK)
    assert result.final("feature_error_px") < 0.5


def test_bump_rig_needs_a_rig():
    with pytest.raises(ConfigError, match="bump_rig"):
        bump_rig(object(), np.eye(4))
    cam_plant = FreeFlyingCamera(CAMERA, P_EE, se3.make_T(np.eye(3), [0, 0, -1.0]))
    bump_rig(cam_plant, se3.make_T(np.eye(3), [0.1, 0, 0]))
    np.testing.assert_allclose(cam_plant.T_target_camera[:3, 3], [0.1, 0, -1.0])


def test_pixel_outliers_are_held_by_the_jump_gate():
    limits = SafetyLimits(vision_timeout=0.1, max_feature_jump_px=15.0)
    plant, result = run_scene([PixelOutliers(0.5, 2.5, probability=0.05, magnitude_px=40.0)], limits=limits)
    status = result.trace["safety_status"]
    assert plant.counters.outlier_points > 10
    assert np.any(status == SafetyStatus.HOLD_OUTLIER)
    # every frame that carried an outlier was held, for every control step it was the frame in use
    with_outliers = result.trace["outlier_points"] > 0
    assert np.all(status[with_outliers] == SafetyStatus.HOLD_OUTLIER)
    assert result.final("feature_error_px") < 0.5


def test_noise_burst_keeps_servoing_with_bounded_error():
    plant, result = run_scene([NoiseBurst(1.5, 2.5, sigma_px=3.0)])
    burst = window(result, 1.6, 2.5)
    assert np.all(result.trace["safety_status"][burst] == SafetyStatus.OK)
    assert np.max(result.trace["position_error_m"][burst]) < 1e-2
    assert result.final("feature_error_px") < 0.5


def test_dropped_frames_time_out_into_a_hold():
    plant, result = run_scene([DropFrames(1.0, 1.5, probability=1.0), DropFrames(2.0, 3.0, probability=0.5)])
    status, t = result.trace["safety_status"], result.trace["t"]
    assert np.all(status[window(result, 1.0 + 0.1 + VISION, 1.5)] == SafetyStatus.HOLD_VISION_TIMEOUT)
    assert np.all(status[window(result, 1.0, 1.0 + 0.1 - DT)] == SafetyStatus.OK)  # zero-order hold before the timeout
    assert plant.counters.dropped > 15 + 5
    assert result.final("feature_error_px") < 0.5
    assert t[-1] > 5.9


def test_delayed_frames_carry_their_capture_time():
    plant = FaultyPlant(FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL), [DelayFrames(0.05, None, frames=3)], np.random.default_rng(0))
    times = []
    for _ in range(8):
        times.append(plant.observe().t)
        plant.apply(np.zeros(6), 0.02)
    # frames at 0, .02, .04 are on time; at the onset the stream freezes (never going back in time)
    # until the lag of 3 captures has built up, then the frames are 0.06 s late
    np.testing.assert_allclose(times, [0.0, 0.02, 0.04, 0.04, 0.04, 0.04, 0.06, 0.08], atol=1e-12)


def test_delay_longer_than_the_timeout_holds_and_recovers():
    plant, result = run_scene([DelayFrames(1.0, 2.0, frames=5)])
    status = result.trace["safety_status"]
    assert np.any(status[window(result, 1.0, 2.0)] == SafetyStatus.HOLD_VISION_TIMEOUT)
    assert result.final("feature_error_px") < 0.5


def test_nan_measurement_is_held_for_its_frame_only():
    plant, result = run_scene([NaNMeasurement(1.0, camera=1, index=3)])
    status = result.trace["safety_status"]
    nan_steps = status == SafetyStatus.HOLD_NONFINITE_MEASUREMENT
    assert 1 <= nan_steps.sum() <= math.ceil(VISION / DT)
    assert held(result, nan_steps)
    assert result.final("feature_error_px") < 0.5


def test_without_the_envelope_a_nan_measurement_stops_the_run():
    """The comparison the envelope exists for: the bare controller cannot use a NaN pixel."""
    plant, controller, desired = scene([NaNMeasurement(1.0, camera=1, index=3)])
    result = run(plant, controller.controller, SETTINGS, desired=desired)
    assert result.status is Status.SINGULAR and "not measured" in result.message


def test_saturated_commands_reach_the_plant_clipped():
    plant, result = run_scene([SaturateCommand(0.0, 0.5, limit=0.001)])
    # 0.5 s at <= 1 mm/s per axis: the control point moved at most sqrt(3) * 0.5 mm
    p_control = lambda T: T[:3, 3] + T[:3, :3] @ P_EE.mean(axis=0)  # noqa: E731
    assert plant.counters.saturated_steps > 100
    assert result.final("feature_error_px") < 0.5
    start = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL)
    plant2, controller, desired = scene([SaturateCommand(0.0, None, limit=0.001)])
    run(plant2, controller, LoopSettings(DT, 125, VISION, feature_tolerance_px=None), desired=desired)
    assert np.linalg.norm(p_control(plant2.true_pose()) - p_control(start.true_pose())) <= math.sqrt(3) * 0.0005 + 1e-9


def test_log_and_summary_list_every_fault():
    plant, result = run_scene([OccludePoint(1.0, 1.2, index=0), RigBump(3.0), NaNMeasurement(4.0)])
    assert {"fault_0_occlude_point", "fault_1_rig_bump", "fault_2_nan_measurement", "faults_active", "frame_dropped"} <= set(result.trace)
    summary = plant.summary()
    assert [e["fault"] for e in summary["events"]] == ["occlude_point", "occlude_point", "rig_bump", "nan_measurement"]
    assert summary["counts"]["corrupted_frames"] >= 1 + int(0.2 / VISION)
    assert summary["faults"][1]["kind"] == "rig_bump"


class WrongCorrespondence:
    """A plant whose detections in ``[t0, t1)`` pair point 0 of the right image with a pixel
    ``disparity_px`` from its left one (still flagged visible): a point triangulated at a hundreds
    of times its depth."""

    def __init__(self, plant, t0, t1, disparity_px=0.1):
        self.plant, self.t0, self.t1, self.disparity_px = plant, t0, t1, disparity_px
        self.command_kind = plant.command_kind

    def __getattr__(self, name):
        return getattr(self.plant, name)

    def observe(self):
        obs = self.plant.observe()
        if not self.t0 <= obs.t < self.t1:
            return obs
        left, right = obs.views
        uv = right.uv.copy()
        uv[0] = left.uv[0] - [self.disparity_px, 0.0]
        return Observation(obs.t, (left, View(uv, right.visible)), obs.target_views)


def _law(name, desired):
    from stereo6d.control.pbvs import PBVSStereo
    from stereo6d.control.sixd import SixDController
    from stereo6d.visual_space import VisualSpace

    uv_l, uv_r = desired.views[0].uv, desired.views[1].uv
    if name == "ibvs":
        return IBVS.eye_to_hand_stereo(RIG, T_B_CL, uv_l, uv_r, gain=2.0, depth=DepthMode.ESTIMATED)
    if name == "pbvs":
        return PBVSStereo(RIG, T_B_CL, P_EE, uv_l, uv_r, gain=0.1, vision_period=VISION)
    return SixDController.teach_by_showing(VisualSpace(RIG), T_B_CL[:3, :3], desired, gain=2.0)


@pytest.mark.parametrize("law", ["ibvs", "pbvs", "6d"])
def test_an_implausible_depth_is_held_by_the_depth_gate(law):
    # one wrong correspondence (0.1 px disparity: 800x its 1 m depth) in the frame taken at 1.024 s;
    # the gate (the workspace 0.3-2 m from the rig) holds that frame; without it the law acts on it
    depth_range = dict(min_depth_m=0.3, max_depth_m=2.0)
    runs = {}
    for gated in (False, True):
        base = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_B_EE_INITIAL)
        desired = base.features_at(T_B_EE_DESIRED)
        limits = SafetyLimits(vision_timeout=0.1, **(depth_range if gated else {}))
        env = SafetyEnvelope(_law(law, desired), limits, rig=RIG)
        runs[gated] = run(WrongCorrespondence(base, 1.0, 1.0 + VISION), env, SETTINGS, desired=desired, T_desired=T_B_EE_DESIRED)
    tr = runs[True].trace
    steps = np.arange(len(tr["t"]))
    frame_t = tr["t"][np.maximum.accumulate(np.where(tr["fresh_frame"], steps, 0))]  # capture time of each step's frame
    corrupted = (frame_t >= 1.0) & (frame_t < 1.0 + VISION)
    assert corrupted.sum() == round(VISION / DT)
    assert np.all(tr["safety_status"][corrupted] == SafetyStatus.HOLD_IMPLAUSIBLE_DEPTH)
    assert np.all(tr["safety_status"][~corrupted] == SafetyStatus.OK)
    assert held(runs[True], corrupted) and "HOLD_IMPLAUSIBLE_DEPTH" in safety_summary(tr)["steps"]
    assert runs[True].final("feature_error_px") < 0.5 and runs[True].final("position_error_m") < 1e-4
    # without the gate the one frame throws the marker: its command dwarfs the ones before it
    # (measured 200x IBVS, 4000x 6D, 10000x PBVS) and the marker leaves the view or ends far from the goal
    bare = runs[False].trace
    before = (frame_t >= 0.8) & (frame_t < 1.0)
    assert np.abs(bare["command"][corrupted]).max() > 20.0 * np.abs(bare["command"][before]).max()
    assert not bare["all_visible"].all() or runs[False].final("position_error_m") > 1e-3


def test_fault_windows():
    # one-off faults last an instant; an open window ends with the run
    assert RigBump(2.0).window(10.0) == (2.0, 2.0)
    assert NaNMeasurement(1.5).window(10.0) == (1.5, 1.5)
    assert OccludePoint(1.0, 1.2).window(10.0) == (1.0, 1.2)
    assert OccludePoint(1.0).window(10.0) == (1.0, 10.0)
