"""A taught goal (``stereo6d teach``): the marker's corners and ``W_s`` at the desired pose, averaged
over several frame pairs of the rig, and the goal file ``stereo6d servo`` reads.

Teaching by showing: the arm is put at the desired pose (by hand, by its pendant) and the rig looks
at the marker. :func:`teach` takes the first ``n_frames`` pairs in which the marker is whole in both
images (:meth:`stereo6d.measure.StereoMeasurer.measure_pair`, corners undistorted with the rig
file's distortion), averages each corner's pixels, and computes the goal ``W_s`` from the averaged
corners with the nominal rig (the same computation the controllers apply to the goal, so the goal
file holds exactly what they servo to). The spread is the standard deviation over the frames of
each corner coordinate [px] and of each component of the per-frame ``W_s`` [px, rad].

A goal whose spread is too large (the marker or the rig moved while teaching, a flickering corner)
is refused: corner spread above ``max_spread_px`` or ``W_s`` angle spread above
``max_spread_deg``. So is a source that ends before ``n_frames`` usable pairs, or that shows the
marker whole in fewer than ``n_frames`` of its first ``MAX_FRAMES_FACTOR * n_frames`` pairs.

Goal file (JSON, :data:`GOAL_FORMAT`): ``marker`` (spec text), ``rig`` (the file), ``frames``,
``uv_left``, ``uv_right`` (4, 2) [px, undistorted], ``uv_std_px`` (2, 4, 2), ``W_s`` (6,) [px, rad],
``W_s_std`` (6,), ``image_size`` ``[width, height]`` of the left camera. Written atomically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo6d import schema
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.measure import StereoMeasurer
from stereo6d.plants import Observation, View
from stereo6d.results import write_json
from stereo6d.sources import StereoSource
from stereo6d.visual_space import VisualSpace, visual_error

#: The ``format`` key of a goal file.
GOAL_FORMAT = "stereo6d-goal-1"

#: A live source may drop the marker in some frames: at most this many times ``n_frames`` pairs are read.
MAX_FRAMES_FACTOR = 3


@dataclass(frozen=True)
class Goal:
    """A taught goal (module docstring).

    Attributes
    ----------
    marker : str
        The marker spec (``aruco:DICT:id:side``).
    rig : str
        The rig file it was taught with.
    frames : int
    uv_left, uv_right : (4, 2) px
        Averaged undistorted corners, OpenCV's corner order.
    uv_std_px : (2, 4, 2) px
        Their standard deviations over the frames (left, right).
    W_s : (6,) px, rad
        ``W_s`` of the averaged corners (nominal rig).
    W_s_std : (6,) px, rad
        Standard deviation of the per-frame ``W_s``.
    image_size : (width, height) px
    """

    marker: str
    rig: str
    frames: int
    uv_left: np.ndarray
    uv_right: np.ndarray
    uv_std_px: np.ndarray
    W_s: np.ndarray
    W_s_std: np.ndarray
    image_size: tuple[int, int]

    def observation(self) -> Observation:
        """The goal's corners as the controllers' desired observation (``t = 0``, all visible)."""
        seen = np.ones(4, bool)
        return Observation(0.0, (View(self.uv_left.copy(), seen), View(self.uv_right.copy(), seen.copy())))

    def to_json(self) -> dict:
        return {"format": GOAL_FORMAT, "marker": self.marker, "rig": self.rig, "frames": self.frames,
                "uv_left": self.uv_left, "uv_right": self.uv_right, "uv_std_px": self.uv_std_px,
                "W_s": self.W_s, "W_s_std": self.W_s_std, "image_size": list(self.image_size)}


def teach(measurer: StereoMeasurer, source: StereoSource, n_frames: int = 30, *, max_spread_px: float = 1.0,
          max_spread_deg: float = 1.0, rig_name: str = "") -> Goal:
    """Average the marker over ``n_frames`` pairs of ``source`` into a goal (module docstring).

    Parameters
    ----------
    measurer : StereoMeasurer
    source : StereoSource
    n_frames : int
        Pairs with the marker whole in both images to average (>= 2).
    max_spread_px : float, px
        Largest standard deviation of a corner coordinate accepted.
    max_spread_deg : float, deg
        Largest standard deviation of an angle of ``W_s`` accepted.
    rig_name : str
        The rig file's name, recorded in the goal.

    Raises
    ------
    ConfigError
        Bad parameters, too few usable pairs, a spread above its bound (the message gives it).
    """
    if not (isinstance(n_frames, int) and n_frames >= 2):
        raise ConfigError(f"--frames: expected an integer >= 2, got {n_frames!r}")
    for key, value in (("--max-spread-px", max_spread_px), ("--max-spread-deg", max_spread_deg)):
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{key}: expected a positive number, got {value}")
    space: VisualSpace = measurer.space
    names = (source.left.name, source.right.name)
    uv, W, read = [], [], 0
    while len(uv) < n_frames and read < MAX_FRAMES_FACTOR * n_frames:
        pair = source.read()
        if pair is None:
            break
        m = measurer.measure_pair(read, *pair, names)
        read += 1
        if m.measurement is None:
            continue
        uv.append([v.uv for v in m.pinhole])  # undistorted
        W.append(m.measurement.W_s)
    if len(uv) < n_frames:
        raise ConfigError(f"{names[0]}, {names[1]}: the marker was whole in both images in {len(uv)} of {read} frame pairs, "
                          f"expected {n_frames} (--frames)")
    uv_all, W_all = np.asarray(uv), np.asarray(W)  # (n, 2, 4, 2), (n, 6)
    uv_mean = uv_all.mean(axis=0)
    try:
        W_goal = space.pose(uv_mean[0], uv_mean[1])
    except DegenerateGeometryError as exc:
        raise ConfigError(f"the averaged corners do not triangulate: {exc}") from None
    uv_std = uv_all.std(axis=0)
    W_std = np.array([visual_error(w, W_goal) for w in W_all]).std(axis=0)
    spread_px, spread_deg = float(uv_std.max()), float(np.degrees(W_std[3:].max()))
    if spread_px > max_spread_px:
        raise ConfigError(f"goal refused: a corner's spread over {n_frames} frames is {spread_px:.3g} px, above "
                          f"--max-spread-px {max_spread_px:g} (did the marker or the rig move?)")
    if spread_deg > max_spread_deg:
        raise ConfigError(f"goal refused: the spread of W_s's angles over {n_frames} frames is {spread_deg:.3g} deg, above "
                          f"--max-spread-deg {max_spread_deg:g}")
    cam = measurer.calibration.rig.left
    return Goal(str(measurer.spec), rig_name, n_frames, uv_mean[0], uv_mean[1], uv_std, W_goal, W_std,
                (cam.width, cam.height))


def write_goal(path: str | Path, goal: Goal) -> None:
    """Write the goal file (JSON), atomically."""
    write_json(Path(path), goal.to_json())


#: The goal file's schema (:mod:`stereo6d.schema`).
GOAL_SCHEMA = schema.obj({
    "format": schema.string(choices=[GOAL_FORMAT]),
    "marker": schema.string(),
    "rig": schema.string(),
    "frames": schema.integer(ge=2),
    "uv_left": schema.array((4, 2)),
    "uv_right": schema.array((4, 2)),
    "uv_std_px": schema.array((2, 4, 2)),
    "W_s": schema.array((6,)),
    "W_s_std": schema.array((6,)),
    "image_size": schema.array((2,), positive=True),
})


def load_goal(path: str | Path) -> Goal:
    """Read a goal file written by :func:`write_goal`.

    Raises
    ------
    ConfigError
        Not a goal file, a missing or unknown key, a value of the wrong shape or a non-finite
        number (named with the file).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: goal file not found")
    try:
        d = schema.validate(schema.load_file(path), GOAL_SCHEMA)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    size = d["image_size"]
    return Goal(d["marker"], d["rig"], d["frames"], d["uv_left"], d["uv_right"], d["uv_std_px"], d["W_s"], d["W_s_std"],
                (int(size[0]), int(size[1])))
