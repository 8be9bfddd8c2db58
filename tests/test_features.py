"""Tests of stereo6d.features: the point interaction matrix against central finite differences."""

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import DegenerateGeometryError
from stereo6d.features import point_interaction_matrix
from stereo6d.numdiff import numjac_pose

CAM = PinholeCamera(800.0, 760.0, 510.0, 490.0, 1000, 1000)


@pytest.mark.parametrize("seed", range(20))
def test_both_conventions_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    P_t = rng.uniform(-0.3, 0.3, (4, 3))
    T_t_c = se3.make_T(se3.random_rotation(rng, 0.5), [0, 0, -2.0] + rng.uniform(-0.2, 0.2, 3))
    P_c = se3.transform_points(se3.inv(T_t_c), P_t)
    uv = CAM.project(P_c)
    # eye-in-hand: camera twist in its own frame, T_t_c <- T_t_c exp(xi)
    J_num = numjac_pose(lambda T: CAM.project(se3.transform_points(se3.inv(T), P_t)).ravel(), T_t_c, side="body")
    np.testing.assert_allclose(point_interaction_matrix(uv, P_c[:, 2], CAM), J_num, rtol=1e-5, atol=1e-4)
    # eye-to-hand: the points move with the twist (v, w) about the camera origin, camera frame
    J_num = numjac_pose(lambda T: CAM.project(se3.transform_points(T, P_c)).ravel(), np.eye(4), side="world")
    np.testing.assert_allclose(point_interaction_matrix(uv, P_c[:, 2], CAM, eye_to_hand=True), J_num, rtol=1e-5, atol=1e-4)


def test_bad_depth_and_shape():
    with pytest.raises(DegenerateGeometryError):
        point_interaction_matrix(np.zeros((4, 2)), -1.0, CAM)
    with pytest.raises(ValueError):
        point_interaction_matrix(np.zeros((4, 3)), 1.0, CAM)
