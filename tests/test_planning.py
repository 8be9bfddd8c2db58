"""Planned point-to-point visual trajectories: the duration rule keeps the quintic's peak rates and
accelerations at the limits it is given, the plan starts at the first measured pose at rest and
ends on the goal, and the arm's limits come from its model."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.dynamics import default_xarm6_urdf, load_arm
from stereo6d.errors import ConfigError
from stereo6d.planning import MotionLimits, motion_size, plan_to_goal, point_to_point_duration
from stereo6d.stereo import StereoRig
from stereo6d.visual_space import VisualSpace, pose_of_visual_pose

LIMITS = MotionLimits(angular_speed=1.5, angular_acceleration=20.0, linear_speed=0.7, linear_acceleration=9.0)


def _peaks(duration: float, rotation: float, distance: float) -> tuple[float, float, float, float]:
    """Peak angular and linear speed and acceleration of a quintic of ``duration``, sampled."""
    from stereo6d.trajectories import quintic_blend

    tau = np.linspace(0.0, 1.0, 20001)
    ds = np.array([quintic_blend(x)[1] for x in tau]) / duration
    dds = np.array([quintic_blend(x)[2] for x in tau]) / duration**2
    return rotation * ds.max(), distance * ds.max(), rotation * np.abs(dds).max(), distance * np.abs(dds).max()


@pytest.mark.parametrize("rotation, distance", [(3.0, 0.05), (0.2, 0.6), (0.05, 0.001), (1.0, 0.3), (0.0, 0.0)])
def test_the_duration_puts_the_binding_limit_at_its_peak(rotation, distance):
    T = point_to_point_duration(rotation, distance, LIMITS)
    w, v, a_w, a_v = _peaks(T, rotation, distance)
    ratios = [w / LIMITS.angular_speed, v / LIMITS.linear_speed, a_w / LIMITS.angular_acceleration,
              a_v / LIMITS.linear_acceleration]
    assert max(ratios) <= 1.0 + 1e-6
    # the binding one is met (a shorter plan would break it), unless the minimum duration binds
    assert max(ratios) == pytest.approx(1.0, abs=1e-4) or T == LIMITS.min_duration


def test_bad_sizes_and_limits_are_refused():
    with pytest.raises(ConfigError, match="expected finite sizes"):
        point_to_point_duration(float("nan"), 0.1, LIMITS)
    with pytest.raises(ConfigError, match="MotionLimits.angular_speed"):
        MotionLimits(0.0, 1.0, 1.0, 1.0)
    arm = load_arm(default_xarm6_urdf(), np.eye(4))
    with pytest.raises(ConfigError, match="speed_fraction"):
        MotionLimits.of_arm(arm, np.zeros(6), speed_fraction=1.5)


def test_the_arms_limits_from_its_model():
    arm = load_arm(default_xarm6_urdf(), np.eye(4))
    q = np.array([0.1, -0.4, -0.9, 0.2, 1.1, -0.3])
    limits = MotionLimits.of_arm(arm, q, speed_fraction=0.5, torque_fraction=0.25)
    M = pin.crba(arm.model, arm.model.createData(), q)  # pinocchio's own mass matrix
    assert limits.angular_speed == pytest.approx(0.5 * np.min(arm.model.velocityLimit))
    assert limits.angular_acceleration == pytest.approx(0.25 * np.min(arm.model.effortLimit / np.diag(M)))
    data = arm.model.createData()
    pin.forwardKinematics(arm.model, data, q)
    reach = np.linalg.norm(arm.marker_pose(q)[:3, 3] - data.oMi[2].translation)
    assert limits.linear_speed == pytest.approx(limits.angular_speed * reach)
    assert limits.linear_acceleration == pytest.approx(limits.angular_acceleration * reach)


def test_a_plan_starts_at_rest_on_the_first_pose_and_ends_on_the_goal():
    space = VisualSpace(StereoRig.rectified(PinholeCamera(800, 800, 320, 240, 640, 480), 0.12))
    W_start = np.array([100.0, -50.0, 6000.0, 0.3, -0.2, 2.5])
    W_goal = np.array([160.0, -20.0, 6300.0, 0.1, 0.1, -2.9])  # gamma: the short way round crosses +-pi
    plan = plan_to_goal(space, W_start, W_goal, LIMITS, t0=0.2)
    rotation, distance = motion_size(space, W_start, W_goal)
    assert plan.duration == pytest.approx(point_to_point_duration(rotation, distance, LIMITS))
    W, W_dot, W_ddot = plan(0.2)
    np.testing.assert_allclose(W, W_start)
    np.testing.assert_allclose(W_dot, 0.0, atol=1e-12)
    W, W_dot, _ = plan(0.2 + plan.duration + 1.0)
    np.testing.assert_allclose(W, W_goal)
    np.testing.assert_allclose(W_dot, 0.0, atol=1e-12)
    # the size is the metric motion between the believed poses
    p, r = se3.pose_error(pose_of_visual_pose(space, W_start), pose_of_visual_pose(space, W_goal))
    assert (rotation, distance) == pytest.approx((r, p))
    assert 0 < rotation < math.pi
