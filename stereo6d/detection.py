"""Colour-marker detection: ordered marker points with sub-pixel centroids and a visibility mask.

A marker is N blobs (discs or small spheres), each of its own saturated colour, in a fixed (cyclic)
order. Per colour: hue/saturation/value segmentation (OpenCV HSV), connected components, and the
centroid of the single accepted blob from its image moments, ``(u, v) = (m10/m00, m01/m00)`` in the
library's pixel convention (origin at the centre of the top-left pixel).

Sub-pixel estimator (``DetectorSettings.centroid``). ``"moments"``: the binary blob's moments, for
images without anti-aliasing (TinyRenderer samples each pixel once): as the blob edge crosses pixel
centres the centroid moves in steps, ~0.05-0.1 px for a disc of 8 px radius, which stereo depth
magnifies (``dz_s = (Z/B)^2 dd``: ~7 px of ``z_s`` per 0.1 px of disparity at 1 m and 0.12 m).
``"coverage"``: for anti-aliased images (an area-integrating camera, e.g. the simulator's
``supersampling``): each pixel within 2 px of the blob is weighted by the fraction of its area the
blob covers, estimated as its chroma (max - min of R, G, B) over the largest chroma of the blob's
own pixels within 2 px: a mix of a saturated colour with a grey background keeps the hue and scales
the chroma by the mixing fraction. On synthetic anti-aliased discs of 7 px radius the noise falls
from ~0.065 px (moments) to ~0.003 px; a shading gradient (30 % of the colour across the radius)
biases it towards the bright side by ~0.14 px, smoothly, without adding noise. The blob's
acceptance (area, fill, border) is the same binary test in both.

Cost: each pixel is classified by one look-up in a table of all 2^24 8-bit colours, precomputed with
OpenCV's HSV conversion (so exactly as converting the pixel), and the components of all colours are
labelled together; a region of interest of about 90 x 90 px takes about 0.1-0.15 ms.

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

import functools
from collections.abc import Mapping, Sequence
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


#: Sub-pixel centroid estimators of :class:`DetectorSettings` (see the module docstring).
CENTROID_ESTIMATORS = ("moments", "coverage")

#: ``"coverage"``: a pixel's weight is its chroma over the largest chroma of the blob's own pixels
#: within this many pixels; the blob's pixels within it are weighed.
COVERAGE_REACH_PX = 2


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
    centroid : {"moments", "coverage"}
        Sub-pixel estimator (module docstring): binary moments, or coverage-weighted for
        anti-aliased images.
    min_chroma : float in [0, 1]
        ``"coverage"``: pixels of lower chroma carry no weight (their hue is mostly noise).
    """

    hue_tolerance_deg: float = 10.0
    min_saturation: float = 0.5
    min_value: float = 0.15
    min_area_px: int = 6
    min_fill: float = 0.75
    centroid: str = "moments"
    min_chroma: float = 0.04

    def __post_init__(self) -> None:
        if self.centroid not in CENTROID_ESTIMATORS:
            raise ConfigError(f"centroid: expected one of {list(CENTROID_ESTIMATORS)}, got {self.centroid!r}")
        if not 0.0 <= self.min_chroma < 1.0:
            raise ConfigError(f"min_chroma: expected a value in [0, 1), got {self.min_chroma}")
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
    """Detector of several colour markers, set up once (palette check; the first detector of a
    palette and thresholds in a process builds its colour table of 16 MB, 0.02-0.6 s, and the first
    of all a shared 32 MB table, about 0.3 s, both kept for the process), then applied to image
    after image.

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
        self._n = palette.shape[0]
        sv_low = (int(np.ceil(255 * settings.min_saturation)), int(np.ceil(255 * settings.min_value)))
        self._hue_lut = _hue_lut(hue_deg(palette), settings.hue_tolerance_deg)
        self._colour_labels = _colour_labels(self._hue_lut.tobytes(), *sv_low)
        ends = np.cumsum(self.sizes).tolist()
        self._labels = {n: range(e - s + 1, e + 1) for n, s, e in zip(self.names, self.sizes, ends)}  # point i: label i + 1

    def detect(self, image_rgb: np.ndarray, offset_uv: tuple[int, int] = (0, 0),
               names: Sequence[str] | None = None) -> dict[str, View]:
        """Detect markers in an RGB image.

        One look-up per pixel labels each saturated, bright pixel with the colour whose hue band
        holds it; the blobs of the colours looked for are then measured (:func:`_blob_centroids`).

        Parameters
        ----------
        image_rgb : (H, W, 3) uint8
            The image, or a region of a larger image whose top-left pixel is ``offset_uv``.
        offset_uv : (2,) int, px
            Full-image pixel of the region's top-left pixel; added to the centroids.
        names : sequence of str, optional
            The markers to look for (default all); looking for fewer saves time and changes no
            result.

        Returns
        -------
        dict name -> View
            For each marker looked for: ``uv`` (N, 2) [px] in full-image pixels, NaN where not
            visible; ``visible`` (N,) bool (see the module docstring for the occlusion policy).

        Raises
        ------
        ShapeError
            ``image_rgb`` is not (H, W, 3) uint8.
        ConfigError
            An unknown marker name.
        """
        image = _check_image(image_rgb)
        names = self.names if names is None else list(names)
        unknown = [n for n in names if n not in self._labels]
        if unknown:
            raise ConfigError(f"names: expected markers among {self.names}, got {unknown}")
        # R + 2^8 G + 2^16 B + 2^24 A read as int32 is, with A = 255, the colour's index minus 2^24:
        # a negative index, counted from the end of the table
        colour = cv2.cvtColor(image, cv2.COLOR_RGB2RGBA).view("<i4")[:, :, 0]
        labels = self._colour_labels.take(colour)
        wanted = [k for n in names for k in self._labels[n]]
        found = _blob_centroids(labels, wanted, self.settings)
        if self.settings.centroid == "coverage":
            found = {k: _coverage_centroid(image, labels, k, box, self._hue_lut, self.settings.min_chroma)
                     for k, (_, _, box) in found.items()}
        du, dv = np.asarray(offset_uv, float).tolist()
        points = [found.get(k) for k in wanted]
        uv = np.array([(p[0] + du, p[1] + dv) if p else (np.nan, np.nan) for p in points], float).reshape(-1, 2)
        visible = np.array([p is not None for p in points], bool)
        out, start = {}, 0
        for name in names:
            n = len(self._labels[name])
            out[name] = View(uv[start:start + n], visible[start:start + n])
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


@functools.lru_cache(maxsize=2)
def _hue_codes(min_saturation: int, min_value: int) -> np.ndarray:
    """(2^24,) uint16: for each 8-bit colour ``R + 2^8 G + 2^16 B`` its COLOR_RGB2HSV_FULL hue code
    in [0, 256), plus 256 if its saturation code is below ``min_saturation`` or its value code
    below ``min_value`` (background). Built with OpenCV's own conversion, so a look-up classifies a
    pixel exactly as converting it would (32 MB, about 0.3 s, kept for the process)."""
    codes = np.empty((256, 2**16), np.uint16)  # [B, R + 2^8 G]
    rg = np.arange(2**16)
    chunk = np.empty((16, 2**16, 3), np.uint8)
    chunk[:, :, 0], chunk[:, :, 1] = rg & 0xFF, rg >> 8
    for b in range(0, 256, 16):
        chunk[:, :, 2] = np.arange(b, b + 16)[:, None]
        hsv = cv2.cvtColor(chunk, cv2.COLOR_RGB2HSV_FULL)
        background = cv2.inRange(hsv, (0, min_saturation, min_value), (255, 255, 255)) == 0
        codes[b:b + 16] = hsv[:, :, 0] | background.astype(np.uint16) << 8
    return codes.ravel()


@functools.lru_cache(maxsize=4)
def _colour_labels(hue_lut: bytes, min_saturation: int, min_value: int) -> np.ndarray:
    """(2^24,) uint8, read-only: the label of every 8-bit colour ``R + 2^8 G + 2^16 B`` (16 MB), so
    that a pixel is classified by one look-up instead of a conversion to HSV: the label
    :func:`_hue_lut` (``hue_lut``, its 256 bytes) gives its hue code, 0 for the background of
    :func:`_hue_codes`. Kept for the process: every detector of one palette and thresholds shares
    it. Built by OpenCV's 8-bit look-up on the hue byte, the background then cleared (about 0.1 s;
    numpy's ``take`` widened the 2^24 indices to 64 bits first: 0.4-0.6 s)."""
    codes = _hue_codes(min_saturation, min_value).reshape(4096, 4096)  # a 2-D image for cv2.LUT
    labels = cv2.LUT((codes & 0xFF).astype(np.uint8), np.frombuffer(hue_lut, np.uint8))
    labels[codes >= 256] = 0
    labels = labels.ravel()
    labels.flags.writeable = False
    return labels


def _hue_lut(hues_deg: np.ndarray, tol_deg: float) -> np.ndarray:
    """(256,) uint8: label ``k + 1`` for the hue codes of colour ``k``'s band, 0 elsewhere.
    COLOR_RGB2HSV_FULL codes hue [0, 360) deg as [0, 256)."""
    code_deg = np.arange(256) * 360.0 / 256.0
    lut = np.zeros(256, np.uint8)
    for k, h in enumerate(hues_deg):
        d = np.abs(code_deg - h)
        lut[np.minimum(d, 360.0 - d) <= tol_deg] = k + 1
    return lut


def _blob_centroids(labels: np.ndarray, wanted: list[int], settings: DetectorSettings) -> dict[int, tuple]:
    """Binary centroids ``label -> (u, v, box)`` [px, in ``labels``' pixels] of the colours
    ``wanted`` that form one acceptable blob in ``labels`` (H, W) uint8 (colour ``k`` has label
    ``k + 1``, 0 is background; see the module docstring); ``box`` is the blob's bounding box
    ``(u0, v0, width, height)`` [px].

    A colour's blobs are the 8-connected components of its pixels. They are labelled for all
    colours at once, in the bounding box of all coloured pixels: a component whose bounding box
    holds pixels of one colour only is a blob of that colour, with OpenCV's statistics and
    centroid. A colour found in any other box (blobs of different colours touching, or lying in
    each other's boxes) is labelled again on its own by :func:`_single_blob_centroid`.
    """
    u0, v0, w, h = cv2.boundingRect(labels)
    if w == 0:
        return {}
    shape = labels.shape
    labels = labels[v0:v0 + h, u0:u0 + w]
    _, _, stats, centroids = cv2.connectedComponentsWithStats(labels, connectivity=8, ltype=_label_type(w, h))
    blobs: dict[int, list[int]] = {}  # colour -> its components of at least the least area
    mixed: set[int] = set()
    stats, centroids = stats.tolist(), centroids.tolist()
    for c, (x, y, bw, bh, area) in enumerate(stats):
        if c == 0 or area < settings.min_area_px:
            continue  # the background, or too small for any colour in it to count
        box = labels[y:y + bh, x:x + bw]
        lo, hi, _, _ = cv2.minMaxLoc(box, box)  # over the box's coloured pixels
        if lo == hi:
            blobs.setdefault(int(hi), []).append(c)
        else:
            mixed.update(np.unique(box[box > 0]).tolist())
    out = {}
    for k in wanted:
        if k in mixed:
            centroid = _single_blob_centroid(labels, k, (u0, v0), shape, settings)
        elif len(blobs.get(k, ())) == 1:
            c = blobs[k][0]
            centroid = _accepted_centroid(stats[c], centroids[c], (u0, v0), shape, settings)
        else:
            centroid = None  # nothing, or ambiguous (a cut or a second object of the same colour)
        if centroid is not None:
            out[k] = centroid
    return out


def _label_type(w: int, h: int) -> int:
    """16-bit component labels for a (h, w) image unless they could overflow (OpenCV's 32-bit
    labelling with statistics is several times slower)."""
    return cv2.CV_16U if ((w + 1) // 2) * ((h + 1) // 2) < 65535 else cv2.CV_32S


def _accepted_centroid(stat: list[int], centroid: list[float], origin_uv: tuple[int, int], shape: tuple[int, int],
                       settings: DetectorSettings) -> tuple | None:
    """``(u, v, box)`` [px, in the image's pixels]: centroid and bounding box of a blob with OpenCV
    statistics ``stat`` (x, y, w, h, area) and ``centroid`` in a sub-image whose top-left pixel is
    ``origin_uv`` in an image of ``shape`` (H, W); None if the blob is clipped by the image border or
    bitten into."""
    x, y, bw, bh, area = stat
    u, v = origin_uv[0] + x, origin_uv[1] + y
    if u == 0 or v == 0 or u + bw == shape[1] or v + bh == shape[0]:
        return None  # clipped by the image border: its centroid would be biased
    if area < settings.min_fill * np.pi / 4.0 * max(bw, bh) ** 2:
        return None  # bitten into by an occluder
    return centroid[0] + origin_uv[0], centroid[1] + origin_uv[1], (u, v, bw, bh)


def _coverage_centroid(image: np.ndarray, labels: np.ndarray, label: int, box: tuple[int, int, int, int],
                       hue_lut: np.ndarray, min_chroma: float) -> tuple:
    """``(u, v, box)`` [px]: the coverage-weighted centroid (module docstring) of the accepted blob
    of ``label`` with bounding box ``box`` in ``image`` (H, W, 3) uint8 and its ``labels`` (H, W).

    A pixel within :data:`COVERAGE_REACH_PX` of the blob, in the colour's hue band and of chroma
    ``c >= min_chroma``, weighs ``min(c / c_ref, 1)`` with ``c_ref`` the largest chroma of the
    blob's pixels in the ``(2 r + 1)^2`` window around it.
    """
    u, v, bw, bh = box
    r = COVERAGE_REACH_PX
    u0, v0 = max(u - r, 0), max(v - r, 0)
    u1, v1 = min(u + bw + r, image.shape[1]), min(v + bh + r, image.shape[0])
    window = image[v0:v1, u0:u1]
    chroma = (window.max(axis=2).astype(np.float32) - window.min(axis=2)) / 255.0
    blob = labels[v0:v1, u0:u1] == label
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    c_ref = cv2.dilate(np.where(blob, chroma, 0.0).astype(np.float32), k)
    in_band = hue_lut.take(cv2.cvtColor(window, cv2.COLOR_RGB2HSV_FULL)[:, :, 0]) == label
    # continuous in the pixel values: a weight that switches as a mask boundary crosses a pixel
    # (1 inside, a ratio on the rim) brings the quantisation steps back
    weight = np.where(in_band & (chroma >= min_chroma) & (c_ref > 0.0), np.minimum(chroma / np.maximum(c_ref, 1e-6), 1.0), 0.0)
    total = weight.sum()
    rows, cols = np.arange(v0, v1, dtype=float), np.arange(u0, u1, dtype=float)
    return float(weight.sum(axis=0) @ cols / total), float(weight.sum(axis=1) @ rows / total), box


def _single_blob_centroid(labels: np.ndarray, label: int, origin_uv: tuple[int, int], shape: tuple[int, int],
                          settings: DetectorSettings) -> tuple[float, float] | None:
    """Centroid [px, in the image's pixels] of the one acceptable blob of ``label`` in ``labels``
    (h, w) uint8, the sub-image at ``origin_uv`` of an image of ``shape`` (H, W), or None."""
    mask = cv2.compare(labels, label, cv2.CMP_EQ)
    x0, y0, w, h = cv2.boundingRect(mask)
    if w * h < settings.min_area_px:
        return None  # no blob of the least area fits
    _, _, stats, centroids = cv2.connectedComponentsWithStats(mask[y0:y0 + h, x0:x0 + w], connectivity=8,
                                                              ltype=_label_type(w, h))
    blobs = [c for c, row in enumerate(stats.tolist()) if c > 0 and row[cv2.CC_STAT_AREA] >= settings.min_area_px]
    if len(blobs) != 1:
        return None  # nothing, or ambiguous (a cut or a second object of the same colour)
    origin_uv = (origin_uv[0] + x0, origin_uv[1] + y0)
    return _accepted_centroid(stats[blobs[0]].tolist(), centroids[blobs[0]].tolist(), origin_uv, shape, settings)
