"""The 6D visual pose of recorded or live stereo frames of a fiducial marker (``stereo6d measure``).

Per frame pair: the marker (:class:`stereo6d.fiducial.FiducialDetector`, by id) in both images;
its corners undistorted with the nominal lens distortion (``cv2.undistortPoints``,
:meth:`stereo6d.rig_file.CalibratedRig.undistort`); ``W_s`` of the four corners with the nominal rig
(:class:`stereo6d.visual_space.VisualSpace`, the virtual frame at the left camera, ``rho = f/B``).
With the whole-marker fit (``refinement="ecc"``) or a disc board (``layout="discs"``, whose discs'
windows and perspective offsets come from a homography) a distorted image is undistorted first
(``cv2.remap``) and the marker detected in the pinhole image, since a homography holds there only:
on the distorted test images of tests/test_measure.py (k1 = -0.3 at 640x480, f = 800 px) the mean
``z_s`` error was 0.056 px this way, 0.93 px fitted in the measured images and 1.16 px with the
sub-pixel corners.

One row per frame pair, columns :data:`COLUMNS`: ``frame`` (0-based index), ``visible`` (1 when the
marker is whole in both images), ``W_s`` [px, rad] and ``cos_beta_s``. Where the marker is not whole
in both images, or its corners do not triangulate in front of both cameras, ``visible`` is 0 and
the values are NaN.

A run ends with the source, after ``max_frames`` pairs or after ``duration_s`` seconds
(:meth:`StereoMeasurer.frames`), whichever comes first; ``stereo6d measure`` writes each row as it is
measured (:class:`stereo6d.results.LineFile`), so Ctrl-C keeps every finished row.

Refused, and nothing written (:class:`~stereo6d.errors.ConfigError` naming it; rows already
written are removed): a frame of another size than the rig file's cameras, an unreadable image,
left and right sequences of different lengths.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.fiducial import FiducialDetector, FiducialSpec
from stereo6d.plants import Observation, View
from stereo6d.rig_file import CalibratedRig
from stereo6d.sources import StereoSource
from stereo6d.visual_space import VisualMeasurement, VisualSpace

#: The CSV columns of ``stereo6d measure`` (a contract: extend, never rename).
COLUMNS = ("frame", "visible", "x_s", "y_s", "z_s", "alpha_s", "beta_s", "gamma_s", "cos_beta_s")


@dataclass(frozen=True)
class FrameMeasurement:
    """One frame pair.

    Attributes
    ----------
    frame : int
        0-based index of the pair.
    images : (left, right), each (H, W, 3) uint8 RGB
    views : (left, right) View
        Detected corners (4, 2) [px] as measured (distorted pixels), NaN where not visible.
    measurement : VisualMeasurement or None
        ``W_s`` of the undistorted corners; None when not visible in both images or degenerate.
    pinhole : (left, right) View
        The corners undistorted (the nominal pinhole cameras' pixels), NaN and not visible unless
        the marker is whole in both images.
    """

    frame: int
    images: tuple[np.ndarray, np.ndarray]
    views: tuple[View, View]
    measurement: VisualMeasurement | None
    pinhole: tuple[View, View]

    def row(self) -> dict[str, float]:
        """The CSV row (:data:`COLUMNS`)."""
        m = self.measurement
        values = [math.nan] * 7 if m is None else [*m.W_s.tolist(), m.cos_beta]
        return {"frame": self.frame, "visible": int(m is not None), **dict(zip(COLUMNS[2:], values))}


class StereoMeasurer:
    """Frame pairs of a calibrated rig to 6D visual poses of one fiducial (module docstring).

    Parameters
    ----------
    calibration : CalibratedRig
        The nominal rig and its distortion.
    spec : FiducialSpec
    refinement : str
        Corner refinement (:data:`stereo6d.fiducial.REFINEMENTS`).
    """

    def __init__(self, calibration: CalibratedRig, spec: FiducialSpec, refinement: str = "subpix"):
        self.calibration = calibration
        self.spec = spec
        self.space = VisualSpace(calibration.rig)
        self.detector = FiducialDetector(spec.dictionary, {"marker": spec.marker_id}, refinement=refinement, layout=spec.layout)
        # the whole-marker fit and the discs' windows in the pinhole images (module docstring)
        fitted = refinement == "ecc" or spec.layout == "discs"
        self._maps = [calibration.undistortion_maps(k) if fitted else None for k in (0, 1)]

    def measure_pair(self, frame: int, left: np.ndarray, right: np.ndarray, names: tuple[str, str] = ("left", "right")
                     ) -> FrameMeasurement:
        """Measure one pair of RGB images (H, W, 3) uint8; ``names`` name the sources in errors.

        Raises
        ------
        ConfigError
            An image whose size is not its camera's in the rig file.
        """
        for image, camera, name in zip((left, right), (self.calibration.rig.left, self.calibration.rig.right), names):
            if image.shape[:2] != (camera.height, camera.width):
                raise ConfigError(f"{name}: frame {frame} is {image.shape[1]}x{image.shape[0]} px, the rig file "
                                  f"{self.calibration.source} has image_width x image_height {camera.width}x{camera.height}")
        views, pinhole = [], []
        for k, (image, maps) in enumerate(zip((left, right), self._maps)):
            if maps is None:
                v = self.detector.detect(image)["marker"]
                views.append(v)
                pinhole.append(View(self.calibration.undistort(v.uv, k), v.visible.copy()))
            else:
                v = self.detector.detect(cv2.remap(image, *maps, cv2.INTER_LINEAR, borderValue=(255, 255, 255)))["marker"]
                pinhole.append(v)
                views.append(View(self.calibration.distort(v.uv, k), v.visible.copy()))
        measurement = None
        if all(v.all_visible for v in pinhole):
            try:
                measurement = self.space.measure(pinhole[0].uv, pinhole[1].uv)
            except DegenerateGeometryError:
                measurement = None  # behind a camera or at infinity under the nominal rig: not a pose
        else:
            pinhole = [View(np.full((4, 2), np.nan), np.zeros(4, bool)) for _ in range(2)]
        return FrameMeasurement(frame, (left, right), tuple(views), measurement, tuple(pinhole))

    def observation(self, source: StereoSource, t: float) -> Observation | None:
        """The next frame pair of ``source`` (recorded or live) as the controllers' input: an
        :class:`~stereo6d.plants.Observation` at time ``t`` [s] of the marker's undistorted corners
        (the pixels of the nominal pinhole cameras), NaN and not visible unless whole in both
        images; None when the source has ended. What a real rig's plant returns from ``observe()``.

        Raises
        ------
        ConfigError
            See :meth:`measure_pair`.
        """
        pair = source.read()
        if pair is None:
            return None
        return Observation(t, self.measure_pair(source.index - 1, *pair, (source.left.name, source.right.name)).pinhole)

    def frames(self, source: StereoSource, max_frames: int | None = None, duration_s: float | None = None,
               clock: Callable[[], float] = time.monotonic) -> Iterator[FrameMeasurement]:
        """The pairs of ``source`` (recorded or live), in order, measured: until the source ends,
        ``max_frames`` pairs are measured, or ``duration_s`` [s] of ``clock`` have passed since the
        first read (checked before each read; the first pair is always read).

        Raises
        ------
        ConfigError
            ``max_frames`` not a positive integer, ``duration_s`` not positive and finite, a source
            without a single frame; see :meth:`measure_pair` and
            :class:`stereo6d.sources.StereoSource`.
        """
        if max_frames is not None and not (isinstance(max_frames, int) and max_frames >= 1):
            raise ConfigError(f"max_frames (--frames): expected a positive integer, got {max_frames!r}")
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
            raise ConfigError(f"duration_s (--duration): expected a positive number of seconds, got {duration_s!r}")
        names = (source.left.name, source.right.name)
        t0 = clock()
        k = 0
        while max_frames is None or k < max_frames:
            if k and duration_s is not None and clock() - t0 >= duration_s:
                return
            pair = source.read()
            if pair is None:
                break
            yield self.measure_pair(k, *pair, names)
            k += 1
        if k == 0:
            raise ConfigError(f"{names[0]}, {names[1]}: no frames")


def csv_header() -> str:
    """The CSV header line (:data:`COLUMNS`), with its newline."""
    return ",".join(COLUMNS) + "\n"


def csv_line(row: dict[str, float]) -> str:
    """One row as a CSV line with its newline; NaN written as ``nan``, floats with full precision
    (``repr``)."""
    return ",".join(str(int(row[c])) if c in ("frame", "visible") else repr(float(row[c])) for c in COLUMNS) + "\n"

