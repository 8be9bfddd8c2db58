"""Tests of stereo6d.detection on synthetic images: discs drawn with OpenCV (no anti-aliasing), and
discs averaged from exact sub-pixel samples (anti-aliased, as an area-integrating camera sees them).

cv2.circle rasterises a disc with a bias of up to ~0.1 px, so single-disc checks allow 0.2 px.
"""

import cv2
import numpy as np
import pytest

from stereo6d.detection import (
    EE_COLOURS_RGB,
    TARGET_COLOURS_RGB,
    DetectorSettings,
    MarkerDetector,
    check_palette,
    detect_points,
    hue_deg,
)
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.plants import View

SHIFT = 4  # cv2.circle fixed-point bits: centres at 1/16 px


def blank(h=240, w=320):
    return np.full((h, w, 3), 200, np.uint8)  # light grey, unsaturated


def disc(img, centre, radius, rgb, shade=1.0):
    c = tuple(int(round(x * 2**SHIFT)) for x in centre)
    colour = tuple(int(round(255 * shade * x)) for x in rgb)
    cv2.circle(img, c, int(round(radius * 2**SHIFT)), colour, thickness=-1, lineType=cv2.LINE_8, shift=SHIFT)


def square(rng, n=4):
    centre = rng.uniform([80, 70], [240, 170])
    return centre + rng.uniform(25, 40) * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])[:n]


def test_palettes_are_valid_and_distinct():
    check_palette(np.concatenate([EE_COLOURS_RGB, TARGET_COLOURS_RGB]))
    np.testing.assert_allclose(hue_deg(EE_COLOURS_RGB), [0.0, 60.0, 120.0, 240.0], atol=1e-3)


def test_palette_check_rejects_close_hues_and_grey():
    with pytest.raises(ConfigError):
        check_palette([[1.0, 0.0, 0.0], [1.0, 0.1, 0.0]])  # 6 deg apart
    with pytest.raises(ConfigError):
        check_palette([[0.5, 0.5, 0.5]])
    with pytest.raises(ConfigError):
        MarkerDetector({"a": EE_COLOURS_RGB, "b": EE_COLOURS_RGB})


def test_subpixel_centroids_in_order_with_shading():
    rng = np.random.default_rng(0)
    det = MarkerDetector({"ee": EE_COLOURS_RGB, "target": TARGET_COLOURS_RGB})
    errors = []
    for _ in range(20):
        img = blank()
        uv_ee, uv_t = square(rng), square(rng)
        for uv, colours in ((uv_ee, EE_COLOURS_RGB), (uv_t, TARGET_COLOURS_RGB)):
            for p, c in zip(uv, colours):
                disc(img, p, rng.uniform(5, 9), c, shade=rng.uniform(0.5, 1.0))
        # overlapping draws could hide discs: keep only images where every disc is whole
        found = det.detect(img)
        for uv, name in ((uv_ee, "ee"), (uv_t, "target")):
            v = found[name]
            assert isinstance(v, View) and v.uv.shape == (4, 2) and v.visible.shape == (4,)
            errors.append((v.uv - uv)[v.visible])
    errors = np.concatenate(errors)
    assert errors.shape[0] >= 120
    assert np.sqrt(np.mean(errors**2)) < 0.1


def test_offset_moves_centroids_to_full_image_pixels():
    img = blank(60, 80)
    disc(img, (30.25, 20.5), 6, EE_COLOURS_RGB[0])
    v = detect_points(img, EE_COLOURS_RGB[:1], offset_uv=(100, 200))
    np.testing.assert_allclose(v.uv[0], [130.25, 220.5], atol=0.2)


def test_missing_ambiguous_bitten_and_clipped_points_are_not_visible():
    img = blank()
    uv = np.array([[60.0, 60.0], [160.0, 60.0], [160.0, 160.0], [60.0, 160.0]])
    for p, c in zip(uv, EE_COLOURS_RGB):
        disc(img, p, 8, c)
    disc(img, (250.0, 100.0), 8, EE_COLOURS_RGB[0])  # a second red blob: point 0 is ambiguous
    cv2.rectangle(img, (160, 150), (175, 175), (90, 90, 90), -1)  # bites 3/4 of point 2 away
    cv2.rectangle(img, (55, 140), (70, 180), (90, 90, 90), -1)  # hides most of point 3
    v = detect_points(img, EE_COLOURS_RGB)
    np.testing.assert_array_equal(v.visible, [False, True, False, False])
    assert np.all(np.isnan(v.uv[~v.visible]))
    np.testing.assert_allclose(v.uv[1], uv[1], atol=0.2)

    clipped = blank()
    disc(clipped, (3.0, 100.0), 8, EE_COLOURS_RGB[1])
    assert not detect_points(clipped, EE_COLOURS_RGB[1:2]).visible[0]


def test_cut_in_two_is_not_visible():
    img = blank()
    disc(img, (100.0, 100.0), 9, EE_COLOURS_RGB[2])
    cv2.line(img, (100, 80), (100, 120), (90, 90, 90), 2)
    assert not detect_points(img, EE_COLOURS_RGB[2:3]).visible[0]


def test_red_band_wraps_around_360_deg():
    img = blank()
    disc(img, (50.0, 50.0), 7, (1.0, 0.0, 0.1))  # hue 354 deg
    disc(img, (150.0, 50.0), 7, (1.0, 0.1, 0.0))  # hue 6 deg
    v = detect_points(img, [[1.0, 0.0, 0.0]], settings=DetectorSettings(hue_tolerance_deg=10.0))
    assert not v.visible[0]  # two red blobs: ambiguous
    v = detect_points(img[:, :100], [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(v.uv[0], [50.0, 50.0], atol=0.2)


def test_tiny_specks_are_ignored():
    img = blank()
    disc(img, (100.0, 100.0), 7, EE_COLOURS_RGB[3])
    img[20, 20] = (0, 0, 255)
    v = detect_points(img, EE_COLOURS_RGB[3:4])
    np.testing.assert_allclose(v.uv[0], [100.0, 100.0], atol=0.2)


def test_bad_inputs_raise_typed_errors():
    with pytest.raises(ShapeError):
        detect_points(np.zeros((10, 10), np.uint8), EE_COLOURS_RGB)
    with pytest.raises(ShapeError):
        detect_points(np.zeros((10, 10, 3), float), EE_COLOURS_RGB)
    with pytest.raises(ShapeError):
        detect_points(blank(), np.ones((4, 2)))
    with pytest.raises(ConfigError):
        DetectorSettings(min_fill=0.0)


def test_detection_does_not_import_pybullet():
    import subprocess
    import sys

    code = "import sys, stereo6d.detection; sys.exit('pybullet' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# --------------------------------------------------------------- against a per-colour reference
def reference_detect(image, colours, offset_uv=(0, 0)):
    """The module's occlusion policy written out plainly, as an oracle: OpenCV's HSV conversion of
    every pixel, then per colour its mask on the whole image, OpenCV's labelling with statistics,
    and the acceptance rules (default settings). Returns ``uv`` (N, 2) [px] (NaN where not visible)
    and the masks."""
    settings = DetectorSettings()
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV_FULL).astype(float)
    bright = (hsv[..., 1] >= 255 * settings.min_saturation) & (hsv[..., 2] >= 255 * settings.min_value)
    H, W = bright.shape
    uv, masks = np.full((len(colours), 2), np.nan), []
    for i, h_deg in enumerate(hue_deg(colours)):
        d = np.abs(hsv[..., 0] * 360.0 / 256.0 - h_deg)
        mask = (bright & (np.minimum(d, 360.0 - d) <= settings.hue_tolerance_deg)).astype(np.uint8)
        masks.append(mask)
        _, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
        big = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= settings.min_area_px) + 1
        if big.size != 1:
            continue
        x, y, w, h, area = stats[big[0]]
        if x == 0 or y == 0 or x + w == W or y + h == H:
            continue
        if area >= settings.min_fill * np.pi / 4.0 * max(w, h) ** 2:
            uv[i] = centroids[big[0]] + np.asarray(offset_uv, float)
    return uv, masks


def assert_same_as_reference(found, colours, image, offset_uv=(0, 0)):
    uv, _ = reference_detect(image, colours, offset_uv)
    np.testing.assert_array_equal(found.visible, np.isfinite(uv[:, 0]))
    np.testing.assert_allclose(found.uv, uv, rtol=0, atol=1e-9)


def colours_touch(masks):
    """Whether pixels of two different colours are 8-neighbours."""
    grown = [cv2.dilate(m, np.ones((3, 3), np.uint8)) for m in masks]
    return any(np.any(grown[i] & masks[j]) for i in range(len(masks)) for j in range(len(masks)) if i != j)


def test_crowded_scenes_equal_the_per_colour_reference():
    """Random crowded scenes: discs of all eight colours touching, overlapping, cut, bitten,
    clipped by the border, shaded, with specks; every point equals the reference (to 1e-9 px),
    also in regions with an offset and when looking for one marker only."""
    rng = np.random.default_rng(1)
    palette = np.concatenate([EE_COLOURS_RGB, TARGET_COLOURS_RGB])
    det = MarkerDetector({"ee": EE_COLOURS_RGB, "target": TARGET_COLOURS_RGB})
    visible = touching_and_visible = 0
    for _ in range(150):
        img = blank(90, 120)
        for _ in range(rng.integers(4, 14)):
            disc(img, rng.uniform(-6, [126, 96]), rng.uniform(2.5, 10), palette[rng.integers(8)], shade=rng.uniform(0.4, 1))
        for _ in range(rng.integers(0, 3)):
            p = rng.integers(0, [120, 90], size=(2, 2))
            cv2.line(img, tuple(map(int, p[0])), tuple(map(int, p[1])), (90, 90, 90), int(rng.integers(1, 4)))
        specks = rng.integers(0, [90, 120], size=(5, 2))
        img[specks[:, 0], specks[:, 1]] = (255 * palette[rng.integers(8, size=5)]).astype(np.uint8)
        u0, v0 = (int(x) for x in rng.integers(0, 30, size=2))
        region = img[v0:, u0:]
        found, region_found = det.detect(img), det.detect(region, (u0, v0))
        only_target = det.detect(region, (u0, v0), names=["target"])
        assert list(only_target) == ["target"]
        for name, colours in (("ee", EE_COLOURS_RGB), ("target", TARGET_COLOURS_RGB)):
            assert_same_as_reference(found[name], colours, img)
            assert_same_as_reference(region_found[name], colours, region, (u0, v0))
        np.testing.assert_array_equal(only_target["target"].uv, region_found["target"].uv)
        n_visible = sum(int(v.visible.sum()) for v in found.values())
        visible += n_visible
        touching_and_visible += colours_touch(reference_detect(img, palette)[1]) and n_visible > 0
    assert visible > 150 and touching_and_visible > 50  # the scenes exercise acceptance and touching colours


def test_colour_classification_equals_the_hsv_conversion_at_the_band_edges():
    """Discs whose colour lies at a hue band's edge or the saturation/value thresholds (a
    round-trip through OpenCV's HSV): detected exactly when the reference's HSV conversion puts it
    in a band, and then at the reference's centroid."""
    rng = np.random.default_rng(2)
    palette = np.concatenate([EE_COLOURS_RGB, TARGET_COLOURS_RGB])
    det = MarkerDetector({"all": palette})
    s = DetectorSettings()
    edges = (np.concatenate([hue_deg(palette) - s.hue_tolerance_deg, hue_deg(palette) + s.hue_tolerance_deg]) * 256 / 360) % 256
    hits = 0
    for _ in range(300):
        hsv = np.array([[[rng.choice(edges) + rng.uniform(-2, 2), 255 * s.min_saturation + rng.uniform(-3, 80),
                          255 * s.min_value + rng.uniform(-3, 200)]]])
        rgb = cv2.cvtColor(np.clip(np.round(hsv), 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB_FULL)[0, 0] / 255.0
        img = blank(24, 24)
        disc(img, (11.5, 11.5), 6, rgb)
        found = det.detect(img)["all"]
        assert_same_as_reference(found, palette, img)
        hits += found.visible.any()
    assert 50 < hits < 250  # both sides of the edges are sampled


def test_detectors_of_one_palette_share_their_colour_table_and_others_get_their_own():
    """The 16 MB colour table is built once per palette and thresholds in a process (the cost of a
    plant), read-only, and a detector of another palette or threshold classifies by its own."""
    palette = {"ee": EE_COLOURS_RGB, "target": TARGET_COLOURS_RGB}
    a, b = MarkerDetector(palette), MarkerDetector({k: v.copy() for k, v in palette.items()})
    assert a._colour_labels is b._colour_labels and not a._colour_labels.flags.writeable
    narrow = MarkerDetector(palette, DetectorSettings(hue_tolerance_deg=5.0))
    assert narrow._colour_labels is not a._colour_labels
    img = blank(40, 40)
    # red turned 7 deg towards yellow: inside the default band of red, outside the 5 deg band
    rgb = cv2.cvtColor(np.uint8([[[round(7 * 256 / 360), 255, 255]]]), cv2.COLOR_HSV2RGB_FULL)[0, 0] / 255.0
    disc(img, (19.5, 19.5), 6, rgb)
    assert a.detect(img)["ee"].visible[0] and not narrow.detect(img)["ee"].visible[0]


def test_unknown_marker_name_raises():
    with pytest.raises(ConfigError):
        MarkerDetector({"ee": EE_COLOURS_RGB}).detect(blank(), names=["target"])


@pytest.mark.sim
def test_rendered_regions_and_frames_equal_the_per_colour_reference():
    from sim.camera_process import marker_colours
    from sim.plant import PyBulletPlant

    with PyBulletPlant() as plant:
        colours = marker_colours(plant.world.settings)
        for full in (False, True):
            for camera in plant.render_stereo(full=full):
                for roi, image in camera:
                    found = plant.detector.detect(image, (roi.u0, roi.v0))
                    assert any(v.visible.all() for v in found.values())
                    for name, view in found.items():
                        assert_same_as_reference(view, colours[name], image, (roi.u0, roi.v0))


def antialiased_discs(centres, radius, colours, shade_gradient=0.0, size=(120, 160), s=8, background=0.35):
    """Discs on a grey background as an area-integrating camera sees them: drawn exactly at ``s x s``
    samples per pixel, then averaged to camera pixels (cv2.INTER_AREA). ``shade_gradient``: the
    brightness falls by this fraction of the colour from one side of each disc to its centre."""
    h, w = size
    v, u = np.mgrid[0:h * s, 0:w * s]
    u, v = (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5  # sample positions in camera pixels
    hi = np.full((h * s, w * s, 3), background)
    for (cu, cv), rgb in zip(centres, colours):
        inside = (u - cu) ** 2 + (v - cv) ** 2 <= radius**2
        brightness = 1.0 - shade_gradient * (u[inside] - cu) / radius
        hi[inside] = np.clip(np.asarray(rgb)[None] * brightness[:, None], 0.0, 1.0)
    return cv2.resize(np.round(255 * hi).astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("shade_gradient, max_bias_px", [(0.0, 0.01), (0.3, 0.2)])  # measured 0.0002, 0.14 px
def test_coverage_centroids_of_antialiased_discs_are_far_finer_than_moments(shade_gradient, max_bias_px):
    rng = np.random.default_rng(5)
    moments, coverage = (MarkerDetector({"m": EE_COLOURS_RGB[:2]}, DetectorSettings(centroid=c)) for c in ("moments", "coverage"))
    errors = {"moments": [], "coverage": []}
    for _ in range(60):
        centres = np.array([[45.0, 60.0], [115.0, 60.0]]) + rng.uniform(-0.5, 0.5, (2, 2))
        img = antialiased_discs(centres, 7.3, EE_COLOURS_RGB[:2], shade_gradient)
        for name, det in (("moments", moments), ("coverage", coverage)):
            view = det.detect(img)["m"]
            assert view.visible.all()
            errors[name].append(view.uv - centres)
    e_mom, e_cov = np.array(errors["moments"]).reshape(-1, 2), np.array(errors["coverage"]).reshape(-1, 2)
    # the noise (what a servo loop feels) drops by an order of magnitude; a shading gradient only biases
    assert np.all(e_cov.std(axis=0) < 0.01)
    assert np.all(e_cov.std(axis=0) < 0.2 * e_mom.std(axis=0))
    assert np.all(np.abs(e_cov.mean(axis=0)) < max_bias_px)


def test_coverage_keeps_the_occlusion_policy():
    img = antialiased_discs([[40.0, 60.0], [120.0, 60.0]], 9.0, EE_COLOURS_RGB[:2])
    cv2.line(img, (40, 45), (40, 75), (90, 90, 90), 2)  # cuts the first disc in two
    view = detect_points(img, EE_COLOURS_RGB[:2], settings=DetectorSettings(centroid="coverage"))
    np.testing.assert_array_equal(view.visible, [False, True])
    clipped = antialiased_discs([[3.0, 60.0]], 8.0, EE_COLOURS_RGB[:1])
    assert not detect_points(clipped, EE_COLOURS_RGB[:1], settings=DetectorSettings(centroid="coverage")).visible[0]


def test_coverage_settings_are_checked():
    with pytest.raises(ConfigError, match="centroid"):
        DetectorSettings(centroid="ellipse")
    with pytest.raises(ConfigError, match="min_chroma"):
        DetectorSettings(centroid="coverage", min_chroma=1.5)
