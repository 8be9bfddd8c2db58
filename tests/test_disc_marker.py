"""The disc board: its points against the analytic projection (area-averaged and point-sampled images,
against the whole-marker fit of the square marker), the perspective offset against a quadrature, the
printed board's geometry, the visibility policy and the spec."""

import cv2
import numpy as np
import pytest
from fiducial_images import random_marker_pose, render_marker

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.disc_marker import (
    ARUCO_CORNERS,
    BOARD_HALF_EXTENT,
    DISC_CENTRES,
    DISC_RADIUS,
    _polygon_moments,
    disc_centres,
    perspective_offset,
)
from stereo6d.errors import ConfigError
from stereo6d.fiducial import FiducialDetector, FiducialSpec, disc_board_image, fiducial_points

CAM = PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480)
SPEC = FiducialSpec("DICT_4X4_50", 7, 0.08, "discs")
FACING = se3.make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.8])  # upright, facing the camera


def _detect(image, **kw):
    return FiducialDetector(SPEC.dictionary, {"m": SPEC.marker_id}, layout="discs", **kw).detect(image)["m"]


def _exact(T_c_m, spec=SPEC):
    return CAM.project(se3.transform_points(T_c_m, spec.P_marker))


def test_points_are_the_discs_centres_in_opencvs_order():
    assert np.array_equal(SPEC.P_marker, fiducial_points(0.08))
    view = _detect(render_marker(CAM, FACING, SPEC))
    assert view.all_visible and np.abs(view.uv - _exact(FACING)).max() < 0.02
    uv = view.uv  # top-left, top-right, bottom-right, bottom-left of the printed board, upright here
    assert uv[0, 0] < uv[1, 0] and uv[3, 0] < uv[2, 0] and uv[0, 1] < uv[3, 1] and uv[1, 1] < uv[2, 1]


def test_centres_match_the_analytic_projection_over_random_poses():
    """Area-averaged renderings with 2 grey levels of noise; measured over these 40 poses: RMS
    0.0048 px, max 0.010 px (the whole-marker fit of the square marker: 0.009 / 0.03 px,
    tests/test_fiducial.py)."""
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(40):
        T_c_m = random_marker_pose(rng, (0.5, 1.0))
        grey = cv2.cvtColor(render_marker(CAM, T_c_m, SPEC), cv2.COLOR_RGB2GRAY) + rng.normal(0.0, 2.0, (480, 640))
        view = _detect(np.clip(np.rint(grey), 0, 255).astype(np.uint8))
        assert view.all_visible
        errors.append(np.linalg.norm(view.uv - _exact(T_c_m), axis=1))
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(e**2)) < 0.01 and e.max() < 0.03


def test_discs_keep_their_accuracy_where_straight_sides_lose_it():
    """One sample per pixel, the marker square to the pixel grid (as a flange marker often is) and
    moved within a pixel: every pixel along a straight side changes at once, so the whole-marker fit
    of the square marker scatters, while a disc's edge crosses the grid at every phase. Measured
    over these 30 positions: the square fitted whole 0.18 px (standard deviation of the corners),
    the discs 0.019 px; turned by 10 deg, 0.013 and 0.027 px."""
    rng = np.random.default_rng(0)
    square, discs = FiducialSpec("DICT_4X4_50", 7, 0.08), SPEC
    spread = {}
    for spin in (0.0, 10.0):
        R = FACING[:3, :3] @ se3.exp_so3([0.0, 0.0, np.radians(spin)])
        for spec, refinement in ((square, "ecc"), (discs, "subpix")):
            detector = FiducialDetector(spec.dictionary, {"m": spec.marker_id}, refinement=refinement, layout=spec.layout)
            e = []
            for _ in range(30):
                T_c_m = se3.make_T(R, np.r_[rng.uniform(-1.0, 1.0, 2) / CAM.fx, 1.0] * 0.8)
                view = detector.detect(render_marker(CAM, T_c_m, spec, supersampling=1))["m"]
                assert view.all_visible
                e.append(view.uv - _exact(T_c_m, spec))
            spread[spin, spec.layout] = float(np.std(e, axis=0).mean())
    assert spread[0.0, "square"] > 0.1
    assert spread[0.0, "discs"] < 0.05 and spread[10.0, "discs"] < 0.05
    assert spread[0.0, "discs"] < spread[0.0, "square"] / 3


def test_perspective_offset_against_a_quadrature():
    """The centroid of a disc's image from its outline's polygon against the area integral over the
    disc on its plane, ``int H(q) |det dH/dq| dq / int |det dH/dq| dq`` on a polar grid."""
    rng = np.random.default_rng(1)
    rho, phi = np.meshgrid((np.arange(400) + 0.5) / 400, (np.arange(720) + 0.5) / 720 * 2 * np.pi, indexing="ij")
    for _ in range(5):
        T_c_m = random_marker_pose(rng, (0.3, 0.6), tilt_deg=60.0)
        # board units (image axes, side 1) to pixels
        A = np.diag([SPEC.side_m, -SPEC.side_m, 1.0])
        H = CAM.K @ np.column_stack([T_c_m[:3, 0], T_c_m[:3, 1], T_c_m[:3, 3]]) @ A
        for c in DISC_CENTRES:
            q = c + DISC_RADIUS * rho[..., None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
            h = np.einsum("ij,...j->...i", H, np.concatenate([q, np.ones(q.shape[:-1] + (1,))], axis=-1))
            w = rho / np.abs(h[..., 2]) ** 3  # |det dH/dq| = |det H| / |h_3|^3, times the polar element rho
            centroid = (w[..., None] * h[..., :2] / h[..., 2:]).sum(axis=(0, 1)) / w.sum()
            offset = perspective_offset(H, c, DISC_RADIUS)
            assert np.linalg.norm(offset) > 0.01  # the offset is there to correct
            assert np.allclose(offset, centroid - (H @ np.r_[c, 1.0])[:2] / (H @ np.r_[c, 1.0])[2], atol=2e-4)


def test_polygon_moments_of_an_ellipse():
    A = np.array([[2.0, 0.3], [0.1, 1.5]])
    t = np.linspace(0.0, 2 * np.pi, 2000, endpoint=False)
    p = 3.0 * np.stack([np.cos(t), np.sin(t)], axis=1) @ A.T + [5.0, 7.0]
    for polygon in (p, p[::-1]):
        area, centroid, cov = _polygon_moments(polygon)
        assert area == pytest.approx(9 * np.pi * np.linalg.det(A), rel=1e-5)
        assert np.allclose(centroid, [5.0, 7.0]) and np.allclose(cov, 9 / 4 * A @ A.T, rtol=1e-5)


def test_printed_board():
    side_px = 400
    image = disc_board_image("DICT_4X4_50", 7, side_px)
    n = image.shape[0]
    assert image.shape == (round(2 * BOARD_HALF_EXTENT * side_px),) * 2 and image[0].min() == 255
    scale = n / (2 * BOARD_HALF_EXTENT)  # px per side
    for c in DISC_CENTRES:
        centre = (c + BOARD_HALF_EXTENT) * scale - 0.5
        r = int(1.4 * DISC_RADIUS * scale)
        u0, v0 = np.round(centre).astype(int) - r
        patch = 1.0 - image[v0:v0 + 2 * r + 1, u0:u0 + 2 * r + 1] / 255.0
        v, u = np.mgrid[v0:v0 + 2 * r + 1, u0:u0 + 2 * r + 1]
        assert patch.sum() == pytest.approx(np.pi * (DISC_RADIUS * scale) ** 2, rel=1e-3)
        assert np.allclose([(patch * u).sum() / patch.sum(), (patch * v).sum() / patch.sum()], centre, atol=0.01)
    corners, ids, _ = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)).detectMarkers(
        cv2.copyMakeBorder(image, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255))
    assert ids.ravel().tolist() == [7]
    assert np.abs(corners[0].reshape(4, 2) - 20 - ((ARUCO_CORNERS + BOARD_HALF_EXTENT) * scale - 0.5)).max() < 1.5


def test_a_disc_not_whole_is_not_visible():
    image = render_marker(CAM, FACING, SPEC)
    uv = _detect(image).uv
    r = DISC_RADIUS * SPEC.side_m * CAM.fx / 0.8  # disc radius [px]
    for k, patch in enumerate([
        lambda im, u, v: im.__setitem__((slice(v - 3, v + 4), slice(int(u + 0.5 * r), int(u + r) + 2)), 255),  # a bite
        lambda im, u, v: im.__setitem__((slice(int(v - 1.6 * r), int(v - 1.2 * r)), slice(u - 4, u + 5)), 0),  # a blot beside
        lambda im, u, v: im.__setitem__((slice(int(v - r) - 2, int(v + r) + 3), slice(int(u + 0.2 * r), int(u + r) + 3)), 128),  # grey over a side
    ]):
        covered = image.copy()
        u, v = np.round(uv[k % 4]).astype(int)
        patch(covered, u, v)
        view = _detect(covered)
        assert not view.visible.any() and np.isnan(view.uv).all(), k
    # a disc cut by the image edge, the ArUco marker whole
    cut = render_marker(CAM, se3.make_T(FACING[:3, :3], [0.0, 0.2, 0.8]), SPEC)  # the lower discs past v = 479
    assert FiducialDetector(SPEC.dictionary, {"m": 7}).detect(cut)["m"].all_visible and not _detect(cut).visible.any()
    # the ArUco marker covered
    covered = image.copy()
    centre = np.round(uv.mean(axis=0)).astype(int)
    covered[centre[1] - 8:centre[1] + 9, centre[0] - 8:centre[0] + 9] = 255
    assert not _detect(covered).visible.any()
    # ArUco corners a few pixels off still find the discs (the windows follow the discs); ones that put
    # the discs outside their first windows (here by 6 px, the windows' margin 5 px) do not
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    aruco = FiducialDetector(SPEC.dictionary, {"m": 7}).detect(grey)["m"].uv
    assert np.abs(disc_centres(grey, aruco + [3.0, -2.0], 6) - disc_centres(grey, aruco, 6)).max() < 0.01
    assert disc_centres(grey, aruco + [6.0, 0.0], 6) is None


@pytest.mark.parametrize("text, match", [
    ("discs:DICT_9X9_50:7:0.08", "dictionary.*DICT_9X9_50"),
    ("discs:DICT_4X4_50:7:0", "side"),
    ("dots:DICT_4X4_50:7:0.08", "discs:<DICTIONARY>"),
])
def test_spec(text, match):
    spec = FiducialSpec.parse(" discs:DICT_4X4_50:7:0.08 ")
    assert spec == SPEC and str(spec) == "discs:DICT_4X4_50:7:0.08" and FiducialSpec.parse(str(spec)) == spec
    assert FiducialSpec.parse("aruco:DICT_4X4_50:7:0.08").layout == "square"
    with pytest.raises(ConfigError, match=match):
        FiducialSpec.parse(text)
    with pytest.raises(ConfigError, match="layout"):
        FiducialSpec("DICT_4X4_50", 7, 0.08, "dots")
    with pytest.raises(ConfigError, match="layout"):
        FiducialDetector("DICT_4X4_50", {"m": 7}, layout="dots")
