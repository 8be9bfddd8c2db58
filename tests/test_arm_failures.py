"""Failure classes of runs on an arm: each class from the run that shows it, in the documented order."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stereo6d.arm_failures import ARM_FAILURE_CLASSES, ArmFailure, ArmRun, classify_arm_failure, count_arm_failures
from stereo6d.errors import ConfigError

T = np.arange(0.0, 3.0, 0.01)


def _run(**changes) -> ArmRun:
    """A failed run that is still converging at its end (not finished), away from every limit."""
    base = ArmRun(status="completed", message="", success=False, t=T, feature_error_px=200.0 * np.exp(-T),
                  all_visible=np.ones(T.size, bool), lost_cause=None, q=np.zeros((T.size, 6)), q_lower=-np.ones(6),
                  q_upper=np.ones(6), min_singular_J_R=np.full(T.size, 0.3), saturated=np.zeros(T.size, bool))
    return replace(base, **changes)


def test_each_class_from_its_run():
    lost = np.ones(T.size, bool)
    lost[100:] = False
    q_at_limit = np.zeros((T.size, 6))
    q_at_limit[50, 2] = 0.995
    sat = np.zeros(T.size, bool)
    sat[:100] = True
    cases = [
        (_run(success=True), None),
        (_run(), ArmFailure.NOT_FINISHED),
        (_run(all_visible=lost, lost_cause=ArmFailure.OCCLUDED), ArmFailure.OCCLUDED),
        (_run(all_visible=lost, lost_cause=ArmFailure.LEFT_VIEW, q=q_at_limit), ArmFailure.LEFT_VIEW),  # lost first
        (_run(q=q_at_limit), ArmFailure.JOINT_LIMIT),
        (_run(min_singular_J_R=np.linspace(0.3, 0.01, T.size)), ArmFailure.ARM_SINGULAR),
        (_run(saturated=sat), ArmFailure.TORQUE_SATURATED),
        (_run(status="runaway", message="torques saturated for 0.5 s"), ArmFailure.TORQUE_SATURATED),
        (_run(status="runaway", message="feature error growing for 0.5 s"), ArmFailure.DIVERGED),
        (_run(status="diverged"), ArmFailure.DIVERGED),
        (_run(feature_error_px=np.full(T.size, 0.4)), ArmFailure.LOCAL_MINIMUM),  # in the image, not in the pose
        (_run(feature_error_px=np.full(T.size, 12.0)), ArmFailure.LOCAL_MINIMUM),  # stalled with a residual
    ]
    for run, expected in cases:
        assert classify_arm_failure(run) is expected, (expected, run.status)


def test_a_lost_run_needs_its_cause_and_counts_cover_every_class():
    lost = np.ones(T.size, bool)
    lost[5] = False
    with pytest.raises(ConfigError, match="lost_cause"):
        classify_arm_failure(_run(all_visible=lost))
    counts = count_arm_failures([None, "occluded", ArmFailure.OCCLUDED, "not_finished"])
    assert list(counts) == list(ARM_FAILURE_CLASSES) and counts["occluded"] == 2 and sum(counts.values()) == 3


def test_the_cause_of_a_lost_marker_from_the_ground_truth():
    from stereo6d import se3
    from stereo6d.arm_failures import lost_cause, min_singular_values
    from stereo6d.camera import PinholeCamera
    from stereo6d.dynamics import default_xarm6_urdf, load_arm
    from stereo6d.stereo import StereoRig

    rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480), 0.12)
    P_ee = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
    facing = se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])  # the normal towards the cameras
    assert lost_cause(rig, facing, P_ee) is ArmFailure.OCCLUDED  # in view and facing: something hid it
    assert lost_cause(rig, se3.make_T(np.eye(3), [0.0, 0.0, 1.0]), P_ee) is ArmFailure.TURNED_AWAY
    assert lost_cause(rig, facing @ se3.make_T(np.eye(3), [1.0, 0.0, 0.0]), P_ee) is ArmFailure.LEFT_VIEW
    arm = load_arm(default_xarm6_urdf(), np.eye(4))
    q = np.array([[0.1, -0.4, -0.9, 0.2, 1.1, -0.3], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    s = min_singular_values(arm, q)
    assert s[0] == pytest.approx(np.linalg.svd(arm.marker_jacobian(q[0]), compute_uv=False).min())
    assert s[1] < 1e-6 < s[0]  # the stretched-out arm: wrist axes aligned
