"""Tests of stereo6d.camera against cv2.projectPoints, and its bad-input policy."""

import cv2
import numpy as np
import pytest

from stereo6d.camera import PinholeCamera
from stereo6d.errors import DegenerateGeometryError, ShapeError

CAM = PinholeCamera(800.0, 760.0, 510.0, 490.0, 1000, 1000)


def test_projection_matches_opencv():
    rng = np.random.default_rng(0)
    P = rng.uniform([-1, -1, 0.5], [1, 1, 5], (50, 3))
    uv_cv = cv2.projectPoints(P, np.zeros(3), np.zeros(3), CAM.K, None)[0].reshape(-1, 2)
    np.testing.assert_allclose(CAM.project(P), uv_cv, atol=1e-9)
    np.testing.assert_allclose(CAM.back_project(CAM.project(P), P[:, 2]), P, atol=1e-12)


def test_visibility_and_errors():
    uv, vis = CAM.project_visible(np.array([[0, 0, 1.0], [0, 0, -1.0], [10, 0, 1.0]]))
    assert vis.tolist() == [True, False, False] and np.all(np.isnan(uv[1]))
    with pytest.raises(DegenerateGeometryError):
        CAM.project(np.array([[0, 0, -1.0]]))
    with pytest.raises(ShapeError):
        CAM.project(np.array([[0, np.nan, 1.0]]))
    with pytest.raises(ShapeError):
        PinholeCamera(0.0, 800, 500, 500, 1000, 1000)
    for bad in ((8.05e302, 800, 320, 240), (800, 800, -2e7, 240)):  # finite, but no camera (a fuzzed rig file's)
        with pytest.raises(ShapeError, match="1e"):
            PinholeCamera(*bad, 640, 480)
    PinholeCamera(1e7, 1e7, 320, 240, 640, 480)


def test_project_visible_is_project_and_inside_with_nan_behind():
    # project_visible runs on plain floats: it must agree with the array formula of project() and
    # inside(), and flag points on or behind the image plane
    rng = np.random.default_rng(4)
    P = rng.uniform([-3, -3, -1], [3, 3, 5], (200, 3))
    uv, visible = CAM.project_visible(P)
    front = P[:, 2] > 1e-6
    assert uv.shape == (200, 2) and visible.dtype == bool and 0 < front.sum() < 200
    np.testing.assert_allclose(uv[front], CAM.project(P[front]), rtol=1e-14, atol=1e-12)
    assert np.isnan(uv[~front]).all()
    np.testing.assert_array_equal(visible, front & CAM.inside(uv))
    assert CAM.project_visible(np.zeros((0, 3)))[0].shape == (0, 2)
