"""Colour-marker detection: ordered marker points with sub-pixel centroids and a visibility mask.

A marker is N blobs (discs or small spheres), each of its own saturated colour, in a fixed (cyclic)
order. Per colour: hue/saturation/value segmentation (OpenCV HSV), connected components, and the
centroid of the single accepted blob from its image moments, ``(u, v) = (m10/m00, m01/m00)`` in the
library's pixel convention (origin at the centre of the top-left pixel).

Occlusion policy: a point is reported (visible, with pixels) only when its colour forms exactly one
blob of at least ``min_area_px`` that fills at least ``min_fill`` of the disc spanning its larger
bounding-box side and does not touch the image border. Otherwise it is reported not visible with
NaN pixels, never as a guess: a sphere cut in two by an occluder (two blobs), bitten into (low
fill), or clipped by the image edge is dropped, so a partial occlusion can cost a point but cannot
produce a wrong correspondence. (A small bite that keeps the fill above ``min_fill`` shifts the
centroid by a fraction of the blob radius.)

The colours must differ in hue from each other by at least twice ``hue_tolerance_deg`` and from
everything else in the scene by saturation (keep the scene unsaturated: grey arm, white background).

Reference: Corke, *Robotics, Vision and Control*, §13.1 (colour segmentation, blob moments).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from stereo6d.checks import as_array
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.plants import View

#: End-effector marker colours (RGB in [0, 1]) in point order: red, yellow, green, blue.
EE_COLOURS_RGB = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
EE_COLOURS_RGB.flags.writeable = False

#: Target marker colours (RGB in [0, 1]) in point order: orange, cyan, purple, magenta.
TARGET_COLOURS_RGB = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 1.0], [0.5, 0.0, 1.0], [1.0, 0.0, 1.0]])
TARGET_COLOURS_RGB.flags.writeable = False


@dataclass(frozen=True)
class DetectorSettings:
    """Segmentation and acceptance thresholds.

    Attributes
    ----------
    hue_tolerance_deg : float, deg
        Half-width of each colour's hue band.
    min_saturation, min_value : float in [0, 1]
        Pixels below either are background.
    min_area_px : int, px
        Smaller blobs are noise and ignored (they neither count as the point nor make it ambiguous).
    min_fill : float in (0, 1]
        Least blob area over the area of the disc whose diameter is the blob's larger bounding-box
        side [px]; a whole disc or sphere image scores about 0.9-1, a half-occluded one about 0.5.
    """

    hue_tolerance_deg: float = 10.0
    min_saturation: float = 0.5
    min_value: float = 0.15
    min_area_px: int = 6
    min_fill: float = 0.75

    def __post_init__(self) -> None:
        if not 0.0 < self.hue_tolerance_deg < 90.0:
            raise ConfigError(f"hue_tolerance_deg: expected a value in (0, 90) deg, got {self.hue_tolerance_deg}")
        if not (0.0 <= self.min_saturation <= 1.0 and 0.0 <= self.min_value <= 1.0):
            raise ConfigError(f"min_saturation/min_value: expected values in [0, 1], got {self.min_saturation}, {self.min_value}")
        if not 0.0 < self.min_fill <= 1.0:
            raise ConfigError(f"min_fill: expected a value in (0, 1], got {self.min_fill}")


def hue_deg(colours_rgb: np.ndarray) -> np.ndarray:
    """HSV hue (N,) [deg, in [0, 360)] of colours ``colours_rgb`` (N, 3) with entries in [0, 1]."""
    rgb = as_array(colours_rgb, "colours_rgb", (None, 3))
    hsv = cv2.cvtColor(rgb.astype(np.float32)[None], cv2.COLOR_RGB2HSV)[0]
    return hsv[:, 0].astype(float)


def check_palette(colours_rgb: np.ndarray, settings: DetectorSettings = DetectorSettings()) -> None:
    """Raise :class:`ConfigError` unless the colours (N, 3) are saturated and their hues at least
    ``2 hue_tolerance_deg`` apart (circularly), so that their bands cannot overlap."""
    rgb = as_array(colours_rgb, "colours_rgb", (None, 3))
    hsv = cv2.cvtColor(rgb.astype(np.float32)[None], cv2.COLOR_RGB2HSV)[0]
    if np.any(hsv[:, 1] < settings.min_saturation) or np.any(hsv[:, 2] < settings.min_value):
        raise ConfigError(f"marker colours: expected saturation >= {settings.min_saturation} and value >= "
                          f"{settings.min_value}, got {hsv[:, 1:].round(2).tolist()}")
    h = hsv[:, 0]
    d = np.abs(h[:, None] - h[None, :])
    d = np.minimum(d, 360.0 - d) + np.diag(np.full(len(h), np.inf))
    if np.any(d < 2.0 * settings.hue_tolerance_deg):
        raise ConfigError(f"marker colours: expected hues >= {2 * settings.hue_tolerance_deg} deg apart, got {h.round(1).tolist()}")


class MarkerDetector:
    """Detector of several colour markers, set up once (palette check and hue table), then applied
    to image after image.

    Parameters
    ----------
    markers : mapping name -> (N, 3) colours in [0, 1], point order
        All colours together must pass :func:`check_palette`.
    settings : DetectorSettings

    Raises
    ------
    ConfigError
        Overlapping hue bands or unsaturated colours.
    """

    def __init__(self, markers: Mapping[str, np.ndarray], settings: DetectorSettings = DetectorSettings()):
        self.names = list(markers)
        colours = [as_array(markers[n], f"markers[{n!r}]", (None, 3)) for n in self.names]
        self.sizes = [c.shape[0] for c in colours]
        palette = np.concatenate(colours)
        check_palette(palette, settings)
        self.settings = settings
        self._lut = _hue_lut(hue_deg(palette), settings.hue_tolerance_deg)
        self._n = palette.shape[0]
        self._sv_low = (0, int(np.ceil(255 * settings.min_saturation)), int(np.ceil(255 * settings.min_value)))

    def detect(self, image_rgb: np.ndarray, offset_uv: tuple[int, int] = (0, 0)) -> dict[str, View]:
        """Detect every marker in an RGB image.

        One pass labels each saturated, bright pixel with the colour whose hue band holds it; each
        colour's blobs are then examined in the bounding box of its pixels.

        Parameters
        ----------
        image_rgb : (H, W, 3) uint8
            The image, or a region of a larger image whose top-left pixel is ``offset_uv``.
        offset_uv : (2,) int, px
            Full-image pixel of the region's top-left pixel; added to the centroids.

        Returns
        -------
        dict name -> View
            ``uv`` (N, 2) [px] in full-image pixels, NaN where not visible; ``visible`` (N,) bool
            (see the module docstring for the occlusion policy).
        """
        image = _check_image(image_rgb)
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV_FULL)
        saturated = cv2.inRange(hsv, self._sv_low, (255, 255, 255))
        labels = cv2.bitwise_and(cv2.LUT(hsv[:, :, 0], self._lut), saturated)
        points = cv2.findNonZero(labels)
        uv = np.full((self._n, 2), np.nan)
        if points is not None:
            points = points.reshape(-1, 2)
            point_labels = labels[points[:, 1], points[:, 0]]
            counts = np.bincount(point_labels, minlength=self._n + 1)
            for k in np.flatnonzero(counts[1:] >= self.settings.min_area_px) + 1:
                centroid = _single_blob_centroid(labels, int(k), points[point_labels == k], self.settings)
                if centroid is not None:
                    uv[k - 1] = centroid + np.asarray(offset_uv, float)
        out, start = {}, 0
        for name, n in zip(self.names, self.sizes):
            block = uv[start:start + n]
            out[name] = View(block, np.all(np.isfinite(block), axis=1))
            start += n
        return out


def detect_points(image_rgb: np.ndarray, colours_rgb: np.ndarray, *, offset_uv: tuple[int, int] = (0, 0),
                  settings: DetectorSettings = DetectorSettings()) -> View:
    """Detect the ordered points of one colour marker in an RGB image (a one-off
    :class:`MarkerDetector`; build the detector once for a stream of images).

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8
    colours_rgb : (N, 3) float in [0, 1], point order
    offset_uv : (2,) int, px
    settings : DetectorSettings

    Returns
    -------
    View
        ``uv`` (N, 2) [px], NaN where not visible; ``visible`` (N,) bool.
    """
    return MarkerDetector({"marker": colours_rgb}, settings).detect(image_rgb, offset_uv)["marker"]


def _check_image(image_rgb) -> np.ndarray:
    image = np.asarray(image_rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ShapeError(f"image_rgb: expected an (H, W, 3) uint8 array, got {image.shape} {image.dtype}")
    return np.ascontiguousarray(image)


def _hue_lut(hues_deg: np.ndarray, tol_deg: float) -> np.ndarray:
    """(256,) uint8: label ``k + 1`` for the hue codes of colour ``k``'s band, 0 elsewhere.
    COLOR_RGB2HSV_FULL codes hue [0, 360) deg as [0, 256)."""
    code_deg = np.arange(256) * 360.0 / 256.0
    lut = np.zeros(256, np.uint8)
    for k, h in enumerate(hues_deg):
        d = np.abs(code_deg - h)
        lut[np.minimum(d, 360.0 - d) <= tol_deg] = k + 1
    return lut


def _single_blob_centroid(labels: np.ndarray, label: int, points: np.ndarray, settings: DetectorSettings) -> np.ndarray | None:
    """Centroid (2,) [px, in ``labels``' pixels] of the one acceptable blob of ``label``, or None.
    ``points`` (M, 2) int32 are the pixels ``(u, v)`` carrying the label."""
    u0, v0, w, h = cv2.boundingRect(points)
    sub = cv2.compare(labels[v0:v0 + h, u0:u0 + w], label, cv2.CMP_EQ)
    n, _, stats, centroids = cv2.connectedComponentsWithStats(sub, connectivity=8)
    blobs = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= settings.min_area_px) + 1
    if blobs.size != 1:
        return None  # nothing, or ambiguous (a cut or a second object of the same colour)
    k = blobs[0]
    x, y, bw, bh, area = stats[k]
    H, W = labels.shape
    if u0 + x == 0 or v0 + y == 0 or u0 + x + bw == W or v0 + y + bh == H:
        return None  # clipped by the image border: its centroid would be biased
    if area < settings.min_fill * np.pi / 4.0 * max(bw, bh) ** 2:
        return None  # bitten into by an occluder
    return centroids[k] + np.array([u0, v0], float)
