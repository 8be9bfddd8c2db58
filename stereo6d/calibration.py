"""Stereo calibration from views of a ChArUco board (``stereo6d calibrate``): the rig file that
``--rig`` reads, made from a lab's own cameras.

Per pair of left and right images: the board's chessboard corners with their ids
(``cv2.aruco.CharucoDetector``). A pair is used when at least :data:`MIN_CORNERS` corners, not all
on one row or column of the board, are found in both images; the others are rejected with the
reason (the board not found in an image, too few corners in both) and counted. Then:

1. each camera's intrinsics ``K`` and distortion ``D`` (OpenCV's five coefficients k1 k2 p1 p2 k3,
   ``distortion_model: plumb_bob``) from every corner it saw in the used pairs
   (``cv2.calibrateCameraExtended``, Zhang's method);
2. the relative pose and both cameras' intrinsics refined together from the corners seen in both
   images (``cv2.stereoCalibrateExtended`` with ``CALIB_USE_INTRINSIC_GUESS``), started from (1).
   Refining rather than fixing the intrinsics (``CALIB_FIX_INTRINSIC``): the rigid rig ties each
   view's board pose in one camera to the other's, which pins the principal points better. On six
   seeded sets of 14 views rendered as in ``tests/test_calibration.py`` (tilted 20-50 deg, RMS
   reprojection error 0.07 px) the relative rotation came out 0.016-0.087 deg off refined,
   0.032-0.173 deg with fixed intrinsics; the baseline within 0.03 mm either way.
3. while the worst pair's stereo reprojection RMS stands out (:data:`OUTLIER_FACTOR`,
   :data:`OUTLIER_MIN_PX`; a board that moved between the two exposures fits each camera alone but
   not the rig, and pulls every pair's RMS up with it) it is rejected with its RMS, and (1) and (2)
   run again without it. Refused when that would leave fewer than :data:`MIN_VIEWS` pairs or reject
   a third of them.

Refused (:class:`~stereo6d.errors.ConfigError`, or :class:`~stereo6d.errors.DegenerateGeometryError`
for a degenerate set; nothing written): images of different sizes (the rig file holds one), fewer
than :data:`MIN_VIEWS` usable pairs, pairs that do not fit one rig (step 3), and a set where every
view of a camera shows the board within
:data:`MIN_TILT_DEG` of fronto-parallel (the focal length then trades off against the distance:
the board has to be tilted in depth).

The rig file (:meth:`StereoCalibration.write`, :func:`stereo6d.rig_file.write_opencv_rig`) holds the
keys :data:`stereo6d.rig_file.OPENCV_KEYS` and ``distortion_model``, and the report: ``board``,
``rms_px`` (the stereo RMS reprojection error over both cameras), ``baseline_m``, ``view_names``,
``view_rms_px`` (n, 2) (left, right), ``view_tilt_deg`` (n, 2), ``rejected_views`` ("name:
reason") and ``skipped_pairs``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.fiducial import DICTIONARIES, dictionary_size
from stereo6d.rig_file import write_opencv_rig
from stereo6d.stereo import StereoRig

#: Fewest usable pairs for a calibration (10-20, tilted about different axes, do better).
MIN_VIEWS = 6

#: Fewest ChArUco corners found in both images of a used pair.
MIN_CORNERS = 8

#: Below this tilt of the board [deg] a view is fronto-parallel; a set of only such views is refused.
MIN_TILT_DEG = 5.0

#: A used pair whose stereo reprojection RMS [px] (the worse camera's) exceeds both this factor
#: times the median view's RMS of one camera calibrated alone and :data:`OUTLIER_MIN_PX` does not
#: fit the rig (module docstring, step 3).
OUTLIER_FACTOR = 3.0
OUTLIER_MIN_PX = 0.5

#: Largest square side [m] of a board (a printed board's squares are centimetres).
MAX_SQUARE_M = 0.5

_SPEC = re.compile(r"charuco:([A-Z0-9_]+):([^:]+):([^:]+):([^:]+):([^:]+)$")
_FORM = "charuco:<DICTIONARY>:<squares_x>:<squares_y>:<square_m>:<marker_m> (e.g. charuco:DICT_5X5_100:9:6:0.03:0.022)"


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A printed ChArUco board (OpenCV >= 4.6 layout, as ``cv2.aruco.CharucoBoard.generateImage``
    draws it).

    Attributes
    ----------
    dictionary : str
        A name of :data:`stereo6d.fiducial.DICTIONARIES`.
    squares_x, squares_y : int
        Chessboard squares across and down (>= 3 each).
    square_m, marker_m : float, m
        The side of a chessboard square and of a marker in it, as printed (``0 < marker_m <
        square_m <=`` :data:`MAX_SQUARE_M`: a side in millimetres is refused, not read as metres).
    """

    dictionary: str
    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float

    def __post_init__(self) -> None:
        n = dictionary_size(self.dictionary)  # names the dictionary when unknown
        if not all(isinstance(s, int) and s >= 3 for s in (self.squares_x, self.squares_y)):
            raise ConfigError(f"--board: expected at least 3 x 3 squares, got {self.squares_x!r} x {self.squares_y!r}")
        if not (0 < self.marker_m < self.square_m <= MAX_SQUARE_M):
            raise ConfigError(f"--board: expected sides in metres, 0 < marker_m < square_m <= {MAX_SQUARE_M:g}, got square_m "
                              f"{self.square_m!r}, marker_m {self.marker_m!r}")
        if self.squares_x * self.squares_y // 2 > n:
            raise ConfigError(f"--board: {self.squares_x} x {self.squares_y} squares hold {self.squares_x * self.squares_y // 2} "
                              f"markers, {self.dictionary} has {n}")

    @classmethod
    def parse(cls, text: str) -> CharucoBoardSpec:
        """A spec from ``charuco:<DICTIONARY>:<squares_x>:<squares_y>:<square_m>:<marker_m>``.

        Raises
        ------
        ConfigError
            Not of that form, an unknown dictionary, values out of range.
        """
        m = _SPEC.match(str(text).strip())
        if m is None:
            raise ConfigError(f"--board: expected {_FORM}, got {text!r}")
        dictionary, sx, sy, square, marker = m.groups()
        try:
            numbers = int(sx), int(sy), float(square), float(marker)
        except ValueError:
            raise ConfigError(f"--board: expected whole numbers of squares and sides in metres: {_FORM}, got {text!r}") from None
        return cls(dictionary, *numbers)

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board; its frame: origin at the outer top-left corner, x along the squares
        across, y down, z into the board."""
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)

    def __str__(self) -> str:
        return f"charuco:{self.dictionary}:{self.squares_x}:{self.squares_y}:{self.square_m:g}:{self.marker_m:g}"


@dataclass(frozen=True)
class StereoCalibration:
    """The result of :func:`calibrate_stereo`.

    Attributes
    ----------
    rig : StereoRig
        Intrinsics [px], image size [px], ``T_cl_cr`` [m].
    D_left, D_right : (5,) float
        OpenCV distortion coefficients (plumb_bob).
    rms_px : float, px
        RMS reprojection error of the stereo fit over both cameras.
    view_names : tuple of str
        The used pairs.
    view_rms_px, view_tilt_deg : (n, 2) float
        Per used pair (left, right): RMS reprojection error [px] and the board's tilt from
        fronto-parallel [deg].
    rejected : tuple of (str, str)
        (name, reason) of every pair not used.
    board : CharucoBoardSpec
    """

    rig: StereoRig
    D_left: np.ndarray
    D_right: np.ndarray
    rms_px: float
    view_names: tuple[str, ...]
    view_rms_px: np.ndarray
    view_tilt_deg: np.ndarray
    rejected: tuple[tuple[str, str], ...]
    board: CharucoBoardSpec

    @property
    def baseline_m(self) -> float:
        """``|t|`` of ``T_cl_cr`` [m]."""
        return float(np.linalg.norm(self.rig.T_cl_cr[:3, 3]))

    def report(self) -> str:
        """The calibration in lines of text: every pair used (RMS, tilt) or rejected (why), the
        overall RMS, the baseline and the intrinsics."""
        lines = [f"{len(self.view_names)} of {len(self.view_names) + len(self.rejected)} pairs used, {len(self.rejected)} rejected"]
        for name, rms, tilt in zip(self.view_names, self.view_rms_px, self.view_tilt_deg):
            lines.append(f"  used     {name}: RMS {rms[0]:.3f} / {rms[1]:.3f} px, tilt {tilt[0]:.0f} / {tilt[1]:.0f} deg "
                         "(left / right)")
        lines += [f"  rejected {name}: {reason}" for name, reason in self.rejected]
        lines.append(f"RMS reprojection error {self.rms_px:.3f} px; baseline {self.baseline_m:.4f} m")
        for side, cam, D in (("left", self.rig.left, self.D_left), ("right", self.rig.right, self.D_right)):
            lines.append(f"{side}: fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f} px, "
                         f"D {np.array2string(D, precision=4, separator=' ')}")
        return "\n".join(lines)

    def write(self, path: str | Path) -> None:
        """The rig file with the report (module docstring), atomically."""
        def report(fs: cv2.FileStorage) -> None:
            fs.write("board", str(self.board))
            fs.write("rms_px", float(self.rms_px))
            fs.write("baseline_m", self.baseline_m)
            fs.write("skipped_pairs", len(self.rejected))
            for key, texts in (("view_names", self.view_names), ("rejected_views", [f"{n}: {r}" for n, r in self.rejected])):
                fs.startWriteStruct(key, cv2.FileNode_SEQ)
                for text in texts:
                    fs.write("", text)
                fs.endWriteStruct()
            fs.write("view_rms_px", np.asarray(self.view_rms_px, float))
            fs.write("view_tilt_deg", np.asarray(self.view_tilt_deg, float))

        write_opencv_rig(path, self.rig, self.D_left, self.D_right, "plumb_bob", extra=report)


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _tilts_deg(rvecs) -> np.ndarray:
    """The board's tilt from fronto-parallel [deg] per view: the angle between its normal and the
    optical axis."""
    return np.array([math.degrees(math.acos(min(1.0, abs(cv2.Rodrigues(r)[0][2, 2])))) for r in rvecs])


def calibrate_stereo(pairs: Iterable[tuple[str, np.ndarray, np.ndarray]], board: CharucoBoardSpec) -> StereoCalibration:
    """Calibrate a stereo pair from views of ``board`` (module docstring).

    Parameters
    ----------
    pairs : iterable of (name, left, right)
        A name for messages and the two images, (H, W, 3) uint8 RGB or (H, W) grey, of one pose of
        the board.
    board : CharucoBoardSpec

    Returns
    -------
    StereoCalibration

    Raises
    ------
    ConfigError
        Images of different sizes, fewer than :data:`MIN_VIEWS` usable pairs.
    DegenerateGeometryError
        Every view fronto-parallel in one camera, or OpenCV's calibration fails on the views.
    """
    cv_board = board.board()
    detector = cv2.aruco.CharucoDetector(cv_board)
    P_board = cv_board.getChessboardCorners().astype(np.float32)  # (n, 3) [m], in the board frame
    per_row = board.squares_x - 1
    size = None
    names, rejected = [], []
    corners: list[tuple[dict, dict]] = []  # per used pair, per camera: id -> uv
    n_pairs = 0
    for name, *images in pairs:
        n_pairs += 1
        for side, image in zip(("left", "right"), images):
            shape = (image.shape[1], image.shape[0])
            if size is None:
                size = shape
            elif shape != size:
                raise ConfigError(f"{name}: the {side} image is {shape[0]}x{shape[1]} px, the first left image "
                                  f"{size[0]}x{size[1]} px; expected one image size for both cameras (a rig file holds one)")
        found = []
        for image in images:
            uv, ids, _, _ = detector.detectBoard(_grey(image))
            found.append({} if ids is None else dict(zip(ids.ravel().tolist(), uv.reshape(-1, 2))))
        common = sorted(set(found[0]) & set(found[1]))
        missing = [side for side, f in zip(("left", "right"), found) if not f]
        if missing:
            rejected.append((name, f"board not found in the {' and '.join(missing)} image{'s' * (len(missing) > 1)}"))
        elif len(common) < MIN_CORNERS:
            rejected.append((name, f"{len(common)} corners found in both images (at least {MIN_CORNERS})"))
        elif len({i // per_row for i in common}) < 2 or len({i % per_row for i in common}) < 2:
            rejected.append((name, "the corners found in both images lie on one line of the board"))
        else:
            names.append(name)
            corners.append((found[0], found[1]))
    if len(names) < MIN_VIEWS:
        why = "; ".join(f"{n}: {r}" for n, r in rejected[:5]) + (" ..." if len(rejected) > 5 else "")
        raise ConfigError(f"too few usable views: {len(names)} of {n_pairs} pairs show the board in both images "
                          f"(at least {MIN_VIEWS}, 10-20 tilted ones recommended)" + (f"; rejected {why}" if rejected else ""))
    n_used = len(names)
    while True:  # the worst pair out while it stands out (module docstring, step 3)
        fit = _fit(corners, P_board, size)
        stereo_rms, mono_rms = fit[-2].max(axis=1), fit[-1]
        limit = max(OUTLIER_FACTOR * float(np.median(mono_rms)), OUTLIER_MIN_PX)
        worst = int(np.argmax(stereo_rms))
        if stereo_rms[worst] <= limit:
            break
        if len(names) - 1 < MIN_VIEWS or n_used - len(names) >= n_used // 3:
            raise DegenerateGeometryError(
                f"the pairs do not fit one rig: {names[worst]} reprojects at {stereo_rms[worst]:.2f} px, above {limit:.2f} px "
                f"({OUTLIER_FACTOR:g} times the median view's in one camera alone), with {n_used - len(names)} of {n_used} "
                "pairs rejected already; hold the board still while both cameras expose (or synchronise them)")
        why = f"reprojection RMS {stereo_rms[worst]:.2f} px, above {limit:.2f} px ({OUTLIER_FACTOR:g} times the median view's in one camera alone)"
        rejected.append((names[worst], why))
        del names[worst], corners[worst]
    tilts, rms, K1, D1, K2, D2, R, T, view_rms, _ = fit
    cameras = [PinholeCamera(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), *size) for k in (K1, K2)]
    rig = StereoRig(cameras[0], cameras[1], se3.inv(se3.make_T(R, T.ravel())))
    return StereoCalibration(rig, D1.ravel().copy(), D2.ravel().copy(), float(rms), tuple(names), view_rms, tilts,
                             tuple(rejected), board)


def _fit(corners: list[tuple[dict, dict]], P_board: np.ndarray, size: tuple[int, int]) -> tuple:
    """Steps 1 and 2 of the module docstring on the corners (per pair, per camera: id -> uv [px]):
    the tilts (n, 2) [deg], the stereo RMS [px], ``K1, D1, K2, D2, R, T``, the per-view stereo RMS
    (n, 2) [px] and the per-view RMS of each camera alone (2n,) [px]."""
    K, D, tilts, mono = [], [], [], []
    try:
        for side, k in (("left", 0), ("right", 1)):
            ids = [sorted(c[k]) for c in corners]
            _, K_k, D_k, rvecs, *_, mono_k = cv2.calibrateCameraExtended(
                [P_board[i] for i in ids], [np.array([c[k][j] for j in i], np.float32) for c, i in zip(corners, ids)],
                size, None, None)
            mono.append(np.asarray(mono_k, float).ravel())
            tilt = _tilts_deg(rvecs)
            if tilt.max() < MIN_TILT_DEG:
                raise DegenerateGeometryError(
                    f"degenerate set of views: the board is within {tilt.max():.1f} deg of fronto-parallel in every "
                    f"{side} view (at least one beyond {MIN_TILT_DEG:g} deg needed; tilt it by 20-45 deg about different "
                    "axes): the focal length cannot be told from the distance")
            K.append(K_k), D.append(D_k.ravel()), tilts.append(tilt)
        common = [sorted(set(c[0]) & set(c[1])) for c in corners]
        rms, K1, D1, K2, D2, R, T, *_, view_rms = cv2.stereoCalibrateExtended(
            [P_board[i] for i in common], *([np.array([c[k][j] for j in i], np.float32) for c, i in zip(corners, common)]
                                            for k in (0, 1)),
            K[0], D[0], K[1], D[1], size, None, None, flags=cv2.CALIB_USE_INTRINSIC_GUESS,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-10))
    except cv2.error as exc:
        raise DegenerateGeometryError(f"calibration failed on these views ({str(exc).strip().splitlines()[-1]}); "
                                      "show the board whole, sharp and tilted in depth in more pairs") from None
    return (np.stack(tilts, axis=1), float(rms), K1, D1, K2, D2, R, T, np.asarray(view_rms, float).reshape(-1, 2),
            np.concatenate(mono))

