"""Tests of sim.render: the OpenCV <-> PyBullet camera conversions, pixel-exact regions of interest,
rendered marker centroids against the analytic projection of the marker centres, supersampling, the
spheres' image bounds and regions rendered in parts."""

import cv2
import numpy as np
import pybullet
import pytest
from pybullet_utils.bullet_client import BulletClient

from sim.render import (
    OFFSET_U,
    OFFSET_V,
    K_from_projection,
    Lighting,
    Roi,
    T_w_c_from_view,
    box_within,
    projection_from_K,
    render_parts,
    render_rgb,
    render_view,
    roi_around,
    roi_camera,
    sphere_image_bounds,
    supersampled_camera,
    view_from_T_w_c,
)
from sim.world import World, WorldSettings, set_body_pose, sphere_centroid_bias_px
from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.detection import EE_COLOURS_RGB, DetectorSettings, MarkerDetector
from stereo6d.errors import ConfigError

pytestmark = pytest.mark.sim

CAM = PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480)


@pytest.fixture(scope="module")
def world():
    w = World(WorldSettings())
    # the arm out of the way: these tests look at the markers alone
    w.client.resetBasePositionAndOrientation(w.scene_arm.body, [0.0, 0.0, -50.0], [0.0, 0.0, 0.0, 1.0])
    yield w
    w.close()


def test_projection_matches_pybullet_fov_matrix():
    # oracle: pybullet.computeProjectionMatrixFOV for a centred camera, whose principal point in our
    # convention is (W/2 - OFFSET_U, H/2 - OFFSET_V)
    W, H, f = 640, 480, 700.0
    fov_deg = np.degrees(2 * np.arctan(H / 2 / f))
    ours = projection_from_K(PinholeCamera(f, f, W / 2 - OFFSET_U, H / 2 - OFFSET_V, W, H), 0.1, 5.0)
    theirs = pybullet.computeProjectionMatrixFOV(fov_deg, W / H, 0.1, 5.0)
    np.testing.assert_allclose(ours, theirs, atol=1e-6)


def test_projection_round_trip_random_K():
    rng = np.random.default_rng(1)
    for _ in range(20):
        W, H = int(rng.integers(100, 1200)), int(rng.integers(100, 900))
        cam = PinholeCamera(rng.uniform(300, 1500), rng.uniform(300, 1500), rng.uniform(0, W), rng.uniform(0, H), W, H)
        back = K_from_projection(projection_from_K(cam), W, H)
        np.testing.assert_allclose(back.K, cam.K, atol=1e-9)


def test_projection_of_a_region_is_that_of_the_region_camera():
    roi = Roi(101, 37, 90, 73)
    np.testing.assert_array_equal(projection_from_K(CAM, roi=roi), projection_from_K(roi_camera(CAM, roi)))
    # and the full camera's matrix is the numpy construction of the module docstring
    n, f = 0.05, 10.0
    P = np.zeros((4, 4))
    P[0, 0], P[0, 2] = 2 * CAM.fx / CAM.width, 1 - 2 * (CAM.cx + OFFSET_U) / CAM.width
    P[1, 1], P[1, 2] = 2 * CAM.fy / CAM.height, 2 * (CAM.cy + OFFSET_V) / CAM.height - 1
    P[2, 2], P[2, 3], P[3, 2] = -(f + n) / (f - n), -2 * f * n / (f - n), -1.0
    np.testing.assert_array_equal(projection_from_K(CAM, n, f), P.ravel(order="F"))


def test_projection_rejects_bad_clipping_planes():
    with pytest.raises(ConfigError):
        projection_from_K(CAM, near=1.0, far=0.5)


def test_view_matches_pybullet_look_at_and_round_trips():
    rng = np.random.default_rng(2)
    for _ in range(20):
        eye, target = rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
        T_w_c = se3.look_at(eye, target, (0.0, 0.0, 1.0))
        # oracle: OpenGL's look-at through pybullet, the same camera with y up
        np.testing.assert_allclose(view_from_T_w_c(T_w_c), pybullet.computeViewMatrix(eye, target, [0, 0, 1]), atol=1e-6)
        np.testing.assert_allclose(T_w_c_from_view(view_from_T_w_c(T_w_c)), T_w_c, atol=1e-12)


def test_roi_pixels_equal_full_frame_pixels(world):
    T_w_c = se3.look_at([1.0, 0.1, 0.4], [0.0, 0.0, 0.3])
    set_body_pose(world.client, world.ee_body, se3.make_T(se3.exp_so3([0.0, np.pi / 2, 0.0]), [0.0, 0.0, 0.3]))
    full = render_rgb(world.client, CAM, T_w_c)
    assert np.any(full.min(axis=2) < 200), "the marker should be in view"
    for roi in (Roi(250, 150, 140, 170), Roi(0, 0, 37, 29), Roi(601, 443, 39, 37), Roi(300, 200, 1, 1)):
        sub = render_rgb(world.client, CAM, T_w_c, roi)
        np.testing.assert_array_equal(sub, full[roi.v0:roi.v0 + roi.height, roi.u0:roi.u0 + roi.width])


def test_roi_around_clips_to_the_image():
    roi = roi_around(CAM, np.array([[-5.0, 10.0], [20.0, 30.2], [np.nan, np.nan]]), 3.0)
    assert roi == Roi(0, 7, 24, 28)
    assert roi_around(CAM, np.array([[-50.0, -50.0]]), 3.0) is None
    assert roi_around(CAM, np.full((4, 2), np.nan), 3.0) is None


def test_rendered_centroids_match_projection_of_centres(world):
    """>= 20 random marker poses at 640x480: RMS of detected - projected centres < 0.5 px."""
    rng = np.random.default_rng(3)
    detector = MarkerDetector({"ee": EE_COLOURS_RGB})
    P_m = world.settings.ee_marker.P_marker
    T_w_c = se3.look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.5])
    errors = []
    for _ in range(24):
        # marker 0.7-1.3 m away anywhere in the field of view, facing the camera within 50 deg
        p_c = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.18, 0.18), 0.0])
        p_c[2] = rng.uniform(0.7, 1.3)
        p_c[:2] *= p_c[2]
        R_c_m = se3.random_rotation(rng, np.radians(50)) @ se3.exp_so3([np.pi, 0.0, 0.0])
        T_c_m = se3.make_T(R_c_m, p_c)
        set_body_pose(world.client, world.ee_body, T_w_c @ T_c_m)
        view = detector.detect(render_rgb(world.client, CAM, T_w_c))["ee"]
        uv = CAM.project(se3.transform_points(T_c_m, P_m))
        if CAM.inside(uv).all():
            assert view.visible.all()
            errors.append(view.uv - uv)
    errors = np.concatenate(errors)
    assert len(errors) >= 80
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    assert rms < 0.5
    # no systematic offset of the pixel grid (a half-pixel convention error would show here)
    assert np.all(np.abs(errors.mean(axis=0)) < 0.1)


def test_sphere_centroid_bias_formula_against_rendering():
    """A big sphere far off axis in a wide camera, where the perspective bias is over 2 px, renders
    where sim.world.sphere_centroid_bias_px says (up to the sphere's tessellation); at the working
    distance the bias of the marker spheres is < 0.1 px."""
    wide = PinholeCamera(400.0, 400.0, 319.5, 239.5, 640, 480)
    client = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        vs = client.createVisualShape(pybullet.GEOM_SPHERE, radius=0.05, rgbaColor=[1.0, 0.0, 0.0, 1.0])
        body = client.createMultiBody(0.0, -1, vs)
        theta, d = np.radians(25.0), 0.5
        P_c = d * np.array([np.sin(theta), 0.0, np.cos(theta)])
        set_body_pose(client, body, se3.make_T(np.eye(3), P_c))
        view = MarkerDetector({"s": [[1.0, 0.0, 0.0]]}).detect(render_rgb(client, wide, np.eye(4)))["s"]
    finally:
        client.disconnect()
    bias = sphere_centroid_bias_px(wide.fx, 0.05, d, theta)
    assert bias > 2.0
    u_centre = wide.project(P_c[None])[0, 0]
    assert abs(view.uv[0, 0] - (u_centre + bias)) < 0.3
    assert abs(view.uv[0, 1] - wide.cy) < 0.3
    assert sphere_centroid_bias_px(800.0, 0.01, 0.7, np.radians(25.0)) < 0.1


def test_supersampled_camera_samples_each_pixel_evenly():
    cam = supersampled_camera(CAM, 3)
    # the 3 x 3 samples of pixel (10, 20) sit at 10 + (-1/3, 0, 1/3), 20 + (-1/3, 0, 1/3) in CAM's pixels
    P_c = np.array([[(10.0 - 1 / 3 - CAM.cx) / CAM.fx, (20.0 + 1 / 3 - CAM.cy) / CAM.fy, 1.0]])
    np.testing.assert_allclose(cam.project(P_c), [[30.0, 62.0]], atol=1e-9)
    assert (cam.width, cam.height) == (3 * CAM.width, 3 * CAM.height)
    with pytest.raises(ConfigError, match="supersampling"):
        supersampled_camera(CAM, 0)


def test_supersampled_regions_are_pixel_exact_and_the_block_means_of_the_samples(world):
    T_w_c = se3.look_at([1.0, 0.1, 0.4], [0.0, 0.0, 0.3])
    set_body_pose(world.client, world.ee_body, se3.make_T(se3.exp_so3([0.0, np.pi / 2, 0.0]), [0.0, 0.0, 0.3]))
    full = render_rgb(world.client, CAM, T_w_c, supersampling=2)
    assert full.shape == (CAM.height, CAM.width, 3)
    for roi in (Roi(250, 150, 140, 170), Roi(601, 443, 39, 37)):
        sub = render_rgb(world.client, CAM, T_w_c, roi, supersampling=2)
        np.testing.assert_array_equal(sub, full[roi.v0:roi.v0 + roi.height, roi.u0:roi.u0 + roi.width])
    samples = render_rgb(world.client, supersampled_camera(CAM, 2), T_w_c).astype(float)
    blocks = samples.reshape(CAM.height, 2, CAM.width, 2, 3).mean(axis=(1, 3))
    assert np.abs(full - blocks).max() <= 0.5 + 1e-9  # rounded to uint8


def test_supersampling_with_coverage_centroids_cuts_the_detection_noise(world):
    """Sub-millimetre moves of the marker 1 m away: the spread of each point's detected-minus-projected
    error with 2 x 2 samples per pixel and coverage centroids is 0.40 of that with one sample and
    binary moments (measured 0.019 vs 0.048 px; 0.006 px with 3 x 3). The coverage weights lean
    towards the lit side of the shaded spheres: a bias of 0.25 px here (0.01 px for moments), the
    same from frame to frame."""
    rng = np.random.default_rng(4)
    P_m = world.settings.ee_marker.P_marker
    T_w_c = se3.look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.5])
    T_c_m0 = se3.make_T(se3.exp_so3([np.pi, 0.2, 0.0]), [0.02, -0.01, 1.0])
    setups = {"moments": (1, MarkerDetector({"ee": EE_COLOURS_RGB})),
              "coverage": (2, MarkerDetector({"ee": EE_COLOURS_RGB}, DetectorSettings(centroid="coverage")))}
    errors = {name: [] for name in setups}
    for _ in range(30):
        T_c_m = T_c_m0 @ se3.exp_twist(np.r_[rng.normal(0.0, 5e-4, 3), rng.normal(0.0, 2e-3, 3)])
        set_body_pose(world.client, world.ee_body, T_w_c @ T_c_m)
        uv = CAM.project(se3.transform_points(T_c_m, P_m))
        roi = roi_around(CAM, uv, 15.0)
        for name, (s, detector) in setups.items():
            view = detector.detect(render_rgb(world.client, CAM, T_w_c, roi, supersampling=s), (roi.u0, roi.v0))["ee"]
            assert view.visible.all()
            errors[name].append(view.uv - uv)
    spread = {name: np.array(e).std(axis=0).mean() for name, e in errors.items()}
    assert spread["coverage"] < 0.6 * spread["moments"]
    for e in errors.values():
        assert np.abs(np.array(e).mean(axis=0)).max() < 0.35


def test_sphere_image_bounds_hold_the_rendered_spheres_and_their_sampled_silhouettes(world):
    """Oracle: the projections (cam.project) of dense points on each sphere reach the bounds from
    inside to within 0.02 px; every sample TinyRenderer draws of a sphere lies within them."""
    rng = np.random.default_rng(3)
    r = world.settings.ee_marker.sphere_radius_m
    directions = rng.normal(size=(20000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    detector = MarkerDetector({"ee": EE_COLOURS_RGB})
    for _ in range(6):
        T_w_c = se3.look_at(rng.uniform(-0.4, 0.4, 3) + [1.0, 0.0, 0.4], [0.0, 0.0, 0.3])
        z = rng.uniform(0.5, 1.0)
        T_c_m = se3.make_T(se3.exp_so3(rng.uniform(-0.6, 0.6, 3)) @ np.diag([1.0, -1.0, -1.0]),
                           [rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.15, 0.15) * z, z])
        set_body_pose(world.client, world.ee_body, T_w_c @ T_c_m)
        P_c = se3.transform_points(T_c_m, world.settings.ee_marker.P_marker)
        bounds = sphere_image_bounds(CAM, P_c, r)
        for P, (u_lo, u_hi, v_lo, v_hi) in zip(P_c, bounds):
            uv = CAM.project(P + r * directions)
            np.testing.assert_allclose([uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()],
                                       [u_lo, u_hi, v_lo, v_hi], atol=0.02)
        image = render_rgb(world.client, CAM, T_w_c, supersampling=4)
        labels = detector._colour_labels.take(cv2.cvtColor(image, cv2.COLOR_RGB2RGBA).view("<i4")[:, :, 0])
        for k, (u_lo, u_hi, v_lo, v_hi) in enumerate(bounds):
            v, u = np.nonzero(labels == k + 1)
            assert len(u) > 50
            # a pixel is coloured when a sample in it is: its centre lies within half a pixel of the bounds
            assert u.min() >= u_lo - 0.5 and u.max() <= u_hi + 0.5 and v.min() >= v_lo - 0.5 and v.max() <= v_hi + 0.5


def test_sphere_image_bounds_at_the_near_plane_and_boxes_within_a_region():
    from sim.render import NEAR_M

    b = sphere_image_bounds(CAM, np.array([[0.0, 0.0, NEAR_M - 0.02], [0.0, 0.0, NEAR_M + 0.005], [0.0, 0.0, 1.0]]), 0.01)
    assert b[0].tolist() == [np.inf, -np.inf, np.inf, -np.inf]  # wholly before the near plane: no image
    assert b[1].tolist() == [-np.inf, np.inf, -np.inf, np.inf]  # cut by it: anywhere
    np.testing.assert_allclose(b[2], [319.5 - 8.0004, 319.5 + 8.0004, 239.5 - 8.0004, 239.5 + 8.0004], atol=1e-4)
    region = Roi(300, 200, 50, 60)
    assert box_within(b[0].tolist(), 4.0, region) is None
    assert box_within(b[1].tolist(), 4.0, region) == region
    assert box_within(b[2].tolist(), 4.0, region) == Roi(307, 227, 26, 26)
    assert box_within([400.0, 410.0, 210.0, 220.0], 4.0, region) is None
    assert box_within([345.2, 360.0, 190.0, 205.0], 4.0, region) == Roi(341, 200, 9, 10)


def test_rendered_parts_are_the_regions_pixels_inside_and_background_outside(world):
    """Parts of a region rendered on their own: the background everywhere else, and inside them
    the pixels of the whole region's rendering but for the renderer's rounding (off-centre
    projections of other sizes: a pixel in a thousand, a few grey levels off)."""
    T_w_c = se3.look_at([1.0, 0.1, 0.4], [0.0, 0.0, 0.3])
    set_body_pose(world.client, world.ee_body, se3.make_T(se3.exp_so3([0.0, np.pi / 2, 0.0]), [0.0, 0.0, 0.3]))
    view = view_from_T_w_c(T_w_c)
    region = Roi(250, 150, 140, 170)
    parts = [Roi(260, 160, 30, 25), Roi(300, 200, 41, 40), Roi(330, 230, 20, 30)]
    for s in (1, 2):
        whole = render_view(world.client, CAM, view, region, Lighting(), supersampling=s)
        seen = []
        image = render_parts(world.client, CAM, view, region, parts, Lighting(), supersampling=s, before_render=seen.append)
        assert seen == parts and image.shape == whole.shape
        inside = np.zeros(whole.shape[:2], bool)
        for p in parts:
            inside[p.v0 - region.v0:p.v0 - region.v0 + p.height, p.u0 - region.u0:p.u0 - region.u0 + p.width] = True
        assert np.all(image[~inside] == 255)
        differ = np.any(image != whole, axis=2) & inside
        assert differ.sum() <= 0.001 * inside.sum() + 1, differ.sum()
        assert np.any(whole[inside].min(axis=1) < 200), "the marker should be in the parts"
