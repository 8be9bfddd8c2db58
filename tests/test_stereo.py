"""Tests of stereo6d.stereo: triangulation against cv2.triangulatePoints and ground truth."""

import cv2
import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import DegenerateGeometryError
from stereo6d.stereo import StereoRig

CAM = PinholeCamera(800.0, 800.0, 500.0, 500.0, 1000, 1000)


def test_dlt_matches_opencv_and_truth():
    rng = np.random.default_rng(0)
    rig = StereoRig(CAM, CAM, se3.make_T(se3.exp_so3([0, -0.2, 0.05]), [0.2, 0.01, 0.02]))
    P = rng.uniform([-0.5, -0.5, 1.0], [0.5, 0.5, 3.0], (30, 3))
    uv_l, uv_r = rig.project(P)
    X = cv2.triangulatePoints(rig.P_left, rig.P_right, uv_l.T, uv_r.T)
    np.testing.assert_allclose(rig.triangulate_dlt(uv_l, uv_r), (X[:3] / X[3]).T, atol=1e-8)
    np.testing.assert_allclose(rig.triangulate(uv_l, uv_r), P, atol=1e-9)


def test_rectified_closed_form():
    rig = StereoRig.rectified(CAM, 0.12)
    P = np.array([[0.1, -0.2, 1.5], [-0.3, 0.1, 2.5]])
    uv_l, uv_r = rig.project(P)
    np.testing.assert_allclose(rig.triangulate_rectified(uv_l, uv_r), P, atol=1e-12)
    with pytest.raises(DegenerateGeometryError):
        rig.triangulate_rectified(uv_l, uv_l)
