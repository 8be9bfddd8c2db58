"""Fiducial markers: corners against the analytic projection, OpenCV's order, the visibility policy,
the spec and dictionary checks."""

import cv2
import numpy as np
import pytest
from fiducial_images import render_marker, random_marker_pose

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.fiducial import FiducialDetector, FiducialSpec, fiducial_points, marker_image
from stereo6d.visual_space import visual_orientation

CAM = PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480)
SPEC = FiducialSpec("DICT_4X4_50", 7, 0.08)
FACING = se3.make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.8])  # upright, facing the camera


def _detect(image, spec=SPEC, **kw):
    return FiducialDetector(spec.dictionary, {"m": spec.marker_id}, **kw).detect(image)["m"]


def test_corners_match_the_analytic_projection_over_random_poses():
    rng = np.random.default_rng(3)
    detector = FiducialDetector(SPEC.dictionary, {"m": SPEC.marker_id})
    errors = []
    for _ in range(30):
        T_c_m = random_marker_pose(rng)
        view = detector.detect(render_marker(CAM, T_c_m, SPEC))["m"]
        assert view.visible.all()
        errors.append(np.linalg.norm(view.uv - CAM.project(se3.transform_points(T_c_m, SPEC.P_marker)), axis=1))
    e = np.concatenate(errors)
    # measured over 60 poses: RMS 0.20 px, max 0.36 px (mostly a 0.12 px inward pull of the
    # area-averaged corners)
    assert np.sqrt(np.mean(e**2)) < 0.3 and e.max() < 0.6


def test_whole_marker_fit_is_twenty_times_closer_than_the_corners():
    """``refinement="ecc"`` on noisy renderings (2 grey levels) against the analytic projection; measured
    over these 40 poses: RMS 0.009 px, max 0.03 px against 0.20 / 0.39 px with ``"subpix"``."""
    rng = np.random.default_rng(0)
    detectors = {r: FiducialDetector(SPEC.dictionary, {"m": SPEC.marker_id}, refinement=r) for r in ("subpix", "ecc")}
    errors = {r: [] for r in detectors}
    for _ in range(40):
        T_c_m = random_marker_pose(rng, (0.5, 1.0))
        grey = cv2.cvtColor(render_marker(CAM, T_c_m, SPEC), cv2.COLOR_RGB2GRAY) + rng.normal(0.0, 2.0, (480, 640))
        grey = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
        exact = CAM.project(se3.transform_points(T_c_m, SPEC.P_marker))
        for r, detector in detectors.items():
            view = detector.detect(grey)["m"]
            assert view.all_visible
            errors[r].append(np.linalg.norm(view.uv - exact, axis=1))
    rms = {r: float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for r, e in errors.items()}
    assert rms["ecc"] < 0.03 and np.concatenate(errors["ecc"]).max() < 0.1 and rms["ecc"] < rms["subpix"] / 5


def test_whole_marker_fit_keeps_the_corners_when_it_cannot_fit():
    from stereo6d.fiducial import marker_template, refine_by_ecc

    grey = cv2.cvtColor(render_marker(CAM, FACING, SPEC), cv2.COLOR_RGB2GRAY)
    uv = _detect(grey).uv
    flat = np.full_like(grey, 200)  # nothing to correlate with
    assert np.array_equal(refine_by_ecc(flat, uv, marker_template(SPEC.dictionary, SPEC.marker_id)), uv)
    # another marker's template: the fit, if it converges, lands elsewhere or nowhere; never far
    other = refine_by_ecc(grey, uv, marker_template(SPEC.dictionary, 3))
    assert np.abs(other - uv).max() <= 1.5


def test_corner_order_is_opencvs_and_the_visual_frame_points_into_the_face():
    view = _detect(render_marker(CAM, FACING, SPEC))
    uv = view.uv
    # top-left, top-right, bottom-right, bottom-left of the marker image, here upright in the image
    assert uv[0, 0] < uv[1, 0] and uv[3, 0] < uv[2, 0] and uv[0, 1] < uv[3, 1] and uv[1, 1] < uv[2, 1]
    R_m_s = visual_orientation(fiducial_points(0.08))
    assert np.allclose(R_m_s, se3.exp_so3([0.0, np.pi, 0.0]), atol=1e-12)


def test_marker_model_from_side_length():
    P = fiducial_points(0.1)
    assert np.allclose(np.linalg.norm(P[[1, 2, 3, 0]] - P, axis=1), 0.1)
    # OpenCV's own model for square markers (SOLVEPNP_IPPE_SQUARE documents this order)
    assert np.allclose(P, [[-0.05, 0.05, 0], [0.05, 0.05, 0], [0.05, -0.05, 0], [-0.05, -0.05, 0]])


def test_correspondence_is_by_id():
    left = render_marker(CAM, se3.make_T(FACING[:3, :3], [-0.07, 0.0, 0.8]), FiducialSpec("DICT_4X4_50", 3, 0.08))
    right = render_marker(CAM, se3.make_T(FACING[:3, :3], [0.07, 0.0, 0.8]), SPEC)
    both = np.minimum(left, right)
    found = FiducialDetector("DICT_4X4_50", {"a": 3, "b": 7, "c": 9}).detect(both)
    assert found["a"].visible.all() and found["b"].visible.all() and not found["c"].visible.any()
    assert found["a"].uv[:, 0].mean() < 320 < found["b"].uv[:, 0].mean()


def test_partial_marker_is_not_visible():
    image = render_marker(CAM, FACING, SPEC)
    uv = _detect(image).uv
    # a corner covered by an occluder
    covered = image.copy()
    u, v = np.round(uv[2]).astype(int)
    covered[v - 6:v + 7, u - 6:u + 7] = 128
    view = _detect(covered)
    assert not view.visible.any() and np.isnan(view.uv).all()
    # cut by the image edge
    cut = render_marker(CAM, se3.make_T(FACING[:3, :3], [0.30, 0.0, 0.8]), SPEC)  # spans u = 580..660
    assert not _detect(cut).visible.any()
    # two markers of the same id: ambiguous
    twice = np.minimum(render_marker(CAM, se3.make_T(FACING[:3, :3], [-0.07, 0, 0.8]), SPEC),
                       render_marker(CAM, se3.make_T(FACING[:3, :3], [0.07, 0, 0.8]), SPEC))
    assert not _detect(twice).visible.any()


def test_offset_and_grey_images():
    image = render_marker(CAM, FACING, SPEC)
    full = _detect(image).uv
    region = _detect(np.ascontiguousarray(image[100:400, 150:500]))
    assert np.allclose(FiducialDetector(SPEC.dictionary, {"m": 7}).detect(image[100:400, 150:500], (150, 100))["m"].uv, full,
                       atol=1e-3)
    assert np.allclose(region.uv + (150, 100), full, atol=1e-3)
    assert np.allclose(_detect(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)).uv, full)
    with pytest.raises(ShapeError, match="uint8"):
        _detect(image.astype(float))


def test_apriltag_family():
    spec = FiducialSpec("DICT_APRILTAG_36h11", 21, 0.1)
    view = _detect(render_marker(CAM, FACING, spec), spec, refinement="apriltag")
    e = np.linalg.norm(view.uv - CAM.project(se3.transform_points(FACING, spec.P_marker)), axis=1)
    assert view.visible.all() and e.max() < 1.0


@pytest.mark.parametrize("text, match", [
    ("aruco:DICT_9X9_50:7:0.08", "dictionary.*DICT_9X9_50"),
    ("aruco:DICT_4X4_50:50:0.08", r"id.*\[0, 50\)"),
    ("aruco:DICT_4X4_50:7:-0.08", "side"),
    ("aruco:DICT_4X4_50:7:wide", "side"),
    ("aruco:DICT_4X4_50:7", "aruco:<DICTIONARY>"),
    ("apriltag:DICT_4X4_50:7:0.08", "aruco:<DICTIONARY>"),
])
def test_spec_errors_name_the_problem(text, match):
    with pytest.raises(ConfigError, match=match):
        FiducialSpec.parse(text)


def test_spec_round_trip_and_printable_image():
    spec = FiducialSpec.parse(" aruco:DICT_4X4_50:7:0.08 ")
    assert spec == SPEC and FiducialSpec.parse(str(spec)) == spec
    image = marker_image("DICT_4X4_50", 7, 60)
    assert image.shape == (60, 60) and image[0].max() == 0  # the black border
