"""The 6D visual pose of recorded or live stereo frames of a fiducial marker (``stereo6d measure``).

Per frame pair: the marker (:class:`stereo6d.fiducial.FiducialDetector`, by id) in both images;
its corners undistorted with the nominal lens distortion (``cv2.undistortPoints``,
:meth:`stereo6d.rig_file.CalibratedRig.undistort`); ``W_s`` of the four corners with the nominal rig
(:class:`stereo6d.visual_space.VisualSpace`, the virtual frame at the left camera, ``rho = f/B``).

One row per frame pair, columns :data:`COLUMNS`: ``frame`` (0-based index), ``visible`` (1 when the
marker is whole in both images), ``W_s`` [px, rad] and ``cos_beta_s``. Where the marker is not whole
in both images, or its corners do not triangulate in front of both cameras, ``visible`` is 0 and
the values are NaN.

Refused before anything is written (:class:`~stereo6d.errors.ConfigError` naming it): a frame of
another size than the rig file's cameras, an unreadable image, left and right sequences of
different lengths.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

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
    """

    frame: int
    images: tuple[np.ndarray, np.ndarray]
    views: tuple[View, View]
    measurement: VisualMeasurement | None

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
        self.detector = FiducialDetector(spec.dictionary, {"marker": spec.marker_id}, refinement=refinement)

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
        views = tuple(self.detector.detect(image)["marker"] for image in (left, right))
        measurement = None
        if all(v.all_visible for v in views):
            uv_l, uv_r = (self.calibration.undistort(v.uv, k) for k, v in enumerate(views))
            try:
                measurement = self.space.measure(uv_l, uv_r)
            except DegenerateGeometryError:
                measurement = None  # behind a camera or at infinity under the nominal rig: not a pose
        return FrameMeasurement(frame, (left, right), views, measurement)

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
        return self.observation_of(self.measure_pair(source.index - 1, *pair, (source.left.name, source.right.name)), t)

    def observation_of(self, frame: FrameMeasurement, t: float) -> Observation:
        """The :class:`~stereo6d.plants.Observation` at time ``t`` [s] of a measured pair (see
        :meth:`observation`)."""
        views = frame.views
        whole = all(v.all_visible for v in views)
        return Observation(t, tuple(View(self.calibration.undistort(v.uv, k), v.visible.copy()) if whole else
                                    View(np.full((4, 2), np.nan), np.zeros(4, bool)) for k, v in enumerate(views)))

    def measure(self, source: StereoSource, on_frame: Callable[[FrameMeasurement], None] | None = None
                ) -> list[dict[str, float]]:
        """Every pair of ``source``, in order: the CSV rows (:data:`COLUMNS`); ``on_frame`` gets each
        :class:`FrameMeasurement` (a recording, a live display).

        Raises
        ------
        ConfigError
            See :meth:`measure_pair` and :class:`stereo6d.sources.StereoSource`.
        """
        rows = []
        names = (source.left.name, source.right.name)
        for k, (left, right) in enumerate(source):
            m = self.measure_pair(k, left, right, names)
            if on_frame is not None:
                on_frame(m)
            rows.append(m.row())
        if not rows:
            raise ConfigError(f"{names[0]}, {names[1]}: no frames")
        return rows


def csv_text(rows: list[dict[str, float]]) -> str:
    """The rows as CSV text with a header (:data:`COLUMNS`); NaN written as ``nan``, floats with
    full precision (``repr``)."""
    lines = [",".join(COLUMNS)]
    for r in rows:
        lines.append(",".join(str(int(r[c])) if c in ("frame", "visible") else repr(float(r[c])) for c in COLUMNS))
    return "\n".join(lines) + "\n"
