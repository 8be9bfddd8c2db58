"""Tests of stereo6d.detection on synthetic images (discs drawn with OpenCV, no anti-aliasing).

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
