"""Tests of sim.rig_motion: smooth rig moves, unknown to the controller."""

import numpy as np
import pytest

from sim.rig_motion import RigMove, RigSchedule
from stereo6d import se3
from stereo6d.errors import ConfigError

T0 = se3.look_at([1.4, 0.0, 0.6], [0.4, 0.0, 0.3])
PIVOT_CL = np.array([0.06, 0.0, 0.0])


def make():
    moves = [RigMove(3.5, 1.0, translation_b=[0.0, 0.3, 0.0]),
             RigMove(1.0, 2.0, rotvec_b=[0.0, 0.0, np.radians(35.0)])]
    return RigSchedule(T0, moves, p_cl_pivot=PIVOT_CL)


def pivot_b(T_b_cl):
    return se3.transform_points(T_b_cl, PIVOT_CL[None])[0]


def test_pose_before_between_and_after_moves():
    s = make()
    np.testing.assert_allclose(s(0.0), T0)
    # at rest: one read-only copy
    assert s(0.0) is s(0.5) and not s(0.0).flags.writeable and T0.flags.writeable
    np.testing.assert_allclose(s(0.99), T0)
    T_mid = s(3.2)  # after the rotation, before the translation
    dp, angle = se3.pose_error(T_mid, T0)
    assert angle == pytest.approx(np.radians(35.0), abs=1e-6)
    # a rotation about the pivot keeps the pivot where it was
    np.testing.assert_allclose(pivot_b(T_mid), pivot_b(T0), atol=1e-12)
    T_end = s(10.0)
    np.testing.assert_allclose(pivot_b(T_end) - pivot_b(T0), [0.0, 0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(T_end[:3, :3], T_mid[:3, :3], atol=1e-12)


def test_moves_start_and_end_at_rest():
    s = make()
    h = 1e-4
    for t in (1.0, 3.0, 3.5, 4.5):
        v = (s(t + h)[:3, 3] - s(t - h)[:3, 3]) / (2 * h)
        assert np.linalg.norm(v) < 1e-3
    v_mid = (s(2.0 + h)[:3, 3] - s(2.0 - h)[:3, 3]) / (2 * h)
    assert np.linalg.norm(v_mid) > 1e-3  # the rotation about the pivot moves the left camera


def test_overlapping_moves_and_bad_durations_raise():
    with pytest.raises(ConfigError):
        RigSchedule(T0, [RigMove(0.0, 2.0), RigMove(1.0, 1.0)])
    with pytest.raises(ConfigError):
        RigMove(0.0, 0.0)
