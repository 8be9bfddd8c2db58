"""Stereo calibration files: the nominal rig a real setup brings, as OpenCV's stereo calibration
leaves it or as this project's JSON rig.

OpenCV FileStorage (YAML ``.yml``/``.yaml`` or XML ``.xml``), the keys of ``cv2.stereoCalibrate``'s
outputs::

    K1, K2       (3, 3) camera matrices [px] (no skew)
    D1, D2       distortion coefficients of the model ``distortion_model`` (below)
    R, T         the right camera from the left: X_r = R X_l + T  (T in metres)
    image_width, image_height   [px]
    distortion_model            optional: ``plumb_bob`` (default; OpenCV's ``cv2.calibrateCamera``
                                model, k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]) or ``fisheye``
                                (``cv2.fisheye``, k1 k2 k3 k4), the names ROS gives them

so ``T_cr_cl = [R T]`` and the library's ``T_cl_cr`` is its inverse. Matrices are ``!!opencv-matrix``
(rows, cols) or, as OpenCV 5 writes a 1-D array, ``!!opencv-nd-matrix`` (sizes). A 4-coefficient
``D`` is refused without ``distortion_model``: both models have four coefficients, and reading
fisheye coefficients as plumb_bob's would be silently wrong. ``|T|`` must lie within
:data:`BASELINE_RANGE_M` (a calibration in millimetres would make ``rho = f/B`` 1000 times off)
unless the caller widens it. Other keys (a calibration report, :mod:`stereo6d.calibration`) are
ignored. The project's JSON rig is the
``rig`` object of a trial set (``{"left": {fx, fy, cx, cy, width, height}, "right": {...}, "T_b_cl":
[[4x4]], "T_cl_cr": [[4x4]]}``; no distortion), or a trial set itself (its ``nominal_rig`` when
given, else its ``rig``).

Every problem raises :class:`~stereo6d.errors.ConfigError` naming the file and the key.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereo6d import schema, se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError, Stereo6dError
from stereo6d.stereo import StereoRig

#: The keys of an OpenCV stereo calibration file.
OPENCV_KEYS = ("K1", "D1", "K2", "D2", "R", "T", "image_width", "image_height")

#: Lengths of the distortion vectors of each ``distortion_model``: OpenCV's ``undistortPoints``
#: and ``cv2.fisheye``'s.
DISTORTION_MODELS = {"plumb_bob": (4, 5, 8, 12, 14), "fisheye": (4,)}

#: Lengths of OpenCV's (plumb_bob) distortion vectors.
DISTORTION_LENGTHS = DISTORTION_MODELS["plumb_bob"]

#: The baselines ``|T|`` [m] a rig file may give unless the caller widens the range: a stereo pair
#: 1 cm to 5 m apart.
BASELINE_RANGE_M = (0.01, 5.0)

#: How ``undistortPoints`` iterates: to convergence. OpenCV's default stops after 5 iterations,
#: which leaves up to 0.09 px at the corners of a 1280x720 image with fx = 900 px and
#: D = (-0.4, 0.2) (1e-12 px with these criteria): more than the corner detector's bias.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class CalibratedRig:
    """A nominal stereo rig with its lens distortion.

    Attributes
    ----------
    rig : StereoRig
        Intrinsics [px], image sizes [px] and ``T_cl_cr`` [m] (distortion-free pinhole model).
    D_left, D_right : (k,) float
        Distortion coefficients of ``distortion_model`` (k in :data:`DISTORTION_MODELS`; zeros
        when none).
    T_b_cl : (4, 4) or None
        Left camera in the robot base frame, when the file gives it (the JSON rig).
    source : str
        The file it was read from.
    distortion_model : {"plumb_bob", "fisheye"}
        The lens model of both cameras (module docstring).
    """

    rig: StereoRig
    D_left: np.ndarray
    D_right: np.ndarray
    T_b_cl: np.ndarray | None
    source: str
    distortion_model: str = "plumb_bob"

    @property
    def distorted(self) -> bool:
        """Whether either lens has a non-zero distortion coefficient."""
        return bool(np.any(self.D_left) or np.any(self.D_right))

    def undistort(self, uv: np.ndarray, camera: int) -> np.ndarray:
        """Pixels (N, 2) of the distortion-free pinhole camera (same ``K``) for measured pixels
        ``uv`` (N, 2) [px] of camera ``camera`` (0 left, 1 right): ``cv2.undistortPoints`` (or
        ``cv2.fisheye.undistortPoints``) with ``P = K``, iterated to convergence
        (:data:`UNDISTORT_CRITERIA`). NaN rows stay NaN."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        D = (self.D_left, self.D_right)[camera]
        if not np.any(D):
            return uv.copy()
        K = (self.rig.left, self.rig.right)[camera].K
        out = np.full_like(uv, np.nan)
        ok = np.isfinite(uv).all(axis=1)
        if ok.any():
            undistort = cv2.fisheye.undistortPoints if self.distortion_model == "fisheye" else cv2.undistortPoints
            out[ok] = undistort(uv[ok][:, None, :], K, D, P=K, criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
        return out


    def distort(self, uv: np.ndarray, camera: int) -> np.ndarray:
        """The inverse of :meth:`undistort`: the measured pixels (N, 2) of camera ``camera`` of
        pixels ``uv`` (N, 2) [px] of its distortion-free pinhole camera (``cv2.projectPoints`` or
        ``cv2.fisheye.projectPoints`` of their rays). NaN rows stay NaN."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        D = (self.D_left, self.D_right)[camera]
        if not np.any(D):
            return uv.copy()
        cam = (self.rig.left, self.rig.right)[camera]
        out = np.full_like(uv, np.nan)
        ok = np.isfinite(uv).all(axis=1)
        if ok.any():
            rays = np.c_[(uv[ok, 0] - cam.cx) / cam.fx, (uv[ok, 1] - cam.cy) / cam.fy, np.ones(int(ok.sum()))]
            project = cv2.fisheye.projectPoints if self.distortion_model == "fisheye" else cv2.projectPoints
            out[ok] = project(rays[:, None, :], np.zeros(3), np.zeros(3), cam.K, D)[0].reshape(-1, 2)
        return out

    def undistortion_maps(self, camera: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``cv2.remap`` maps (H, W) float32 that turn an image of camera ``camera`` into the image
        of its distortion-free pinhole camera (same ``K`` and size); None without distortion."""
        D = (self.D_left, self.D_right)[camera]
        if not np.any(D):
            return None
        cam = (self.rig.left, self.rig.right)[camera]
        init = cv2.fisheye.initUndistortRectifyMap if self.distortion_model == "fisheye" else cv2.initUndistortRectifyMap
        return init(cam.K, D, np.eye(3), cam.K, (cam.width, cam.height), cv2.CV_32FC1)


def load_rig(path: str | Path, baseline_range_m: tuple[float, float] | None = BASELINE_RANGE_M) -> CalibratedRig:
    """Read a stereo calibration file (module docstring): ``.json`` as the project's rig, anything
    else as OpenCV FileStorage (YAML or XML).

    Parameters
    ----------
    path : str or Path
    baseline_range_m : (low, high) m, or None
        The baselines ``|T|`` accepted (default :data:`BASELINE_RANGE_M`); None accepts any
        positive baseline.

    Raises
    ------
    ConfigError
        Unreadable file, a missing key, or a value of the wrong shape or meaning (named with the
        file); a baseline outside ``baseline_range_m``.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: rig file not found")
    calibrated = _load_json(path) if path.suffix.lower() == ".json" else _load_opencv(path)
    baseline = float(np.linalg.norm(calibrated.rig.T_cl_cr[:3, 3]))
    if baseline_range_m is not None and not baseline_range_m[0] <= baseline <= baseline_range_m[1]:
        key = "T_cl_cr" if path.suffix.lower() == ".json" else "T"
        raise ConfigError(f"{path}: {key}: expected a baseline |T| of {baseline_range_m[0]:g} to {baseline_range_m[1]:g} m "
                          f"(T in metres), got {baseline:.6g} m; a calibration in millimetres or another unit must be "
                          "converted to metres (to accept it: stereo6d measure --any-baseline, load_rig(baseline_range_m=None))")
    return calibrated


def _load_json(path: Path) -> CalibratedRig:
    data = schema.load_file(path)  # names the file: undecodable bytes, syntax, nesting
    prefix = ""
    if isinstance(data, dict) and "setup" in data:  # a trial set: the rig the controller believes in
        prefix = "nominal_rig" if data.get("nominal_rig") is not None else "rig"
        data = data.get(prefix)
    try:
        d = schema.validate(data, schema.RIG, prefix)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    try:
        rig = StereoRig(PinholeCamera.from_dict(d["left"]), PinholeCamera.from_dict(d["right"]), d["T_cl_cr"])
    except Stereo6dError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return CalibratedRig(rig, np.zeros(5), np.zeros(5), d["T_b_cl"], str(path))


def _distortion_model(fs, path: Path) -> str | None:
    node = fs.getNode("distortion_model")
    if node.empty() or node.isNone():
        return None
    model = node.string() if node.isString() else None
    if model not in DISTORTION_MODELS:
        raise ConfigError(f"{path}: distortion_model: expected one of {list(DISTORTION_MODELS)}, got "
                          f"{model if model is not None else _type_name(node)!r}")
    return model


def _load_opencv(path: Path) -> CalibratedRig:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the Python binding wraps the parser's cv2.error in a SystemError
        cause = exc.__cause__ or exc
        raise ConfigError(f"{path}: expected an OpenCV FileStorage file (YAML or XML), could not parse it "
                          f"({str(cause).strip().splitlines()[-1]})") from None
    if not fs.isOpened():
        raise ConfigError(f"{path}: expected an OpenCV FileStorage file (YAML or XML), could not open it")
    try:
        if not fs.root().isMap():  # getNode asserts on a file whose top level is a sequence or scalar
            raise ConfigError(f"{path}: expected a mapping with the keys {list(OPENCV_KEYS)}, got {_type_name(fs.root())}")
        values = {key: _node(fs, key, path) for key in OPENCV_KEYS}
        model = _distortion_model(fs, path)
    except (cv2.error, SystemError) as exc:
        cause = exc.__cause__ or exc
        raise ConfigError(f"{path}: expected an OpenCV stereo calibration, could not read it "
                          f"({str(cause).strip().splitlines()[-1]})") from None
    finally:
        fs.release()
    width, height = (_size(values[k], k, path) for k in ("image_width", "image_height"))
    K1, K2 = (_camera_matrix(values[k], k, path) for k in ("K1", "K2"))
    D1, D2 = (_distortion(values[k], k, model, path) for k in ("D1", "D2"))
    R = _matrix(values["R"], "R", (3, 3), path)
    T = _matrix(values["T"], "T", (3,), path)
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise ConfigError(f"{path}: R: expected a rotation matrix (orthonormal, det +1), got det {np.linalg.det(R):.6g}")
    if not np.linalg.norm(T) > 1e-9:
        raise ConfigError(f"{path}: T: expected a positive baseline |T| [m], got {T.tolist()}")
    T_cl_cr = se3.inv(se3.make_T(R, T))
    try:
        rig = StereoRig(_camera(K1, width, height), _camera(K2, width, height), T_cl_cr)
    except Stereo6dError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return CalibratedRig(rig, D1, D2, None, str(path), model or "plumb_bob")


def _node(fs, key: str, path: Path):
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        raise ConfigError(f"{path}: {key}: missing (expected the keys {list(OPENCV_KEYS)} of a stereo calibration)")
    if node.isInt() or node.isReal():
        return node.real()
    if not node.isMap():
        raise ConfigError(f"{path}: {key}: expected a number or an OpenCV matrix (!!opencv-matrix), got {_type_name(node)}")
    return _matrix_node(node, key, path)


def _matrix_node(node, key: str, path: Path) -> np.ndarray:
    """An ``!!opencv-matrix`` map (``rows``, ``cols``, ``dt``, ``data``) or an ``!!opencv-nd-matrix``
    map (``sizes``, ``dt``, ``data``) read entry by entry: OpenCV's own ``FileNode.mat()`` asserts
    (and on some malformed files corrupts memory) instead of failing."""
    sizes = node.getNode("sizes")
    nd = not (sizes.empty() or sizes.isNone())
    names = ("sizes", "dt", "data") if nd else ("rows", "cols", "dt", "data")
    fields = {name: node.getNode(name) for name in names}
    missing = [name for name, n in fields.items() if n.empty() or n.isNone()]
    if missing:
        raise ConfigError(f"{path}: {key}: expected an OpenCV matrix with rows, cols, dt and data (or an nd-matrix with "
                          f"sizes, dt and data), missing {missing}")
    dims = [sizes.at(i) for i in range(sizes.size())] if nd and sizes.isSeq() else [sizes] if nd else [fields["rows"], fields["cols"]]
    data = fields["data"]
    if not (dims and all(d.isInt() for d in dims) and fields["dt"].isString() and data.isSeq()):
        raise ConfigError(f"{path}: {key}: expected integer {'sizes' if nd else 'rows and cols'}, a dt string and a data sequence")
    shape = tuple(int(d.real()) for d in dims)
    entries = [data.at(i) for i in range(data.size())]
    if not all(e.isInt() or e.isReal() for e in entries):
        raise ConfigError(f"{path}: {key}: expected numbers in data")
    if min(shape) < 1 or math.prod(shape) != len(entries):
        raise ConfigError(f"{path}: {key}: expected {'sizes' if nd else 'rows x cols'} = {' x '.join(map(str, shape))} "
                          f"entries in data, got {len(entries)}")
    return np.array([e.real() for e in entries], float).reshape(shape)


def _type_name(node) -> str:
    return {cv2.FILE_NODE_STRING: "a string", cv2.FILE_NODE_SEQ: "a sequence", cv2.FILE_NODE_MAP: "a mapping"}.get(
        node.type() & 7, "something else")


def _size(x, key: str, path: Path) -> int:
    if isinstance(x, np.ndarray) or not (math.isfinite(x) and x == int(x) and x > 0):
        raise ConfigError(f"{path}: {key}: expected a positive integer [px], got {x!r}")
    return int(x)


def _matrix(x, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    a = np.asarray(x, float)
    if a.size != int(np.prod(shape)):
        raise ConfigError(f"{path}: {key}: expected a matrix of {int(np.prod(shape))} entries {shape}, got shape {a.shape}")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{path}: {key}: expected finite values, got {a.tolist()}")
    return a


def _camera_matrix(x, key: str, path: Path) -> np.ndarray:
    K = _matrix(x, key, (3, 3), path)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0 and abs(K[0, 1]) < 1e-9 * K[0, 0]):
        raise ConfigError(f"{path}: {key}: expected a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                          f"got {K.tolist()}")
    return K


def _distortion(x, key: str, model: str | None, path: Path) -> np.ndarray:
    D = np.asarray(x, float).ravel()
    lengths = DISTORTION_MODELS[model or "plumb_bob"]
    if D.size not in lengths or not np.all(np.isfinite(D)):
        raise ConfigError(f"{path}: {key}: expected {' / '.join(map(str, lengths))} finite distortion "
                          f"coefficients ({model or 'plumb_bob'}), got {D.size}: {D.tolist()}")
    if D.size == 4 and model is None:
        raise ConfigError(f"{path}: {key}: 4 distortion coefficients are plumb_bob's k1 k2 p1 p2 or fisheye's k1 k2 k3 k4; "
                          "expected the key distortion_model: plumb_bob or fisheye to say which")
    return D


def _camera(K: np.ndarray, width: int, height: int) -> PinholeCamera:
    return PinholeCamera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), width, height)


def write_opencv_rig(path: str | Path, rig: StereoRig, D_left=None, D_right=None, distortion_model: str = "plumb_bob",
                     extra: Callable[[cv2.FileStorage], None] | None = None) -> None:
    """Write ``rig`` (and distortion coefficients of ``distortion_model``, default none) as an OpenCV
    FileStorage stereo calibration (module docstring; YAML or XML by the suffix), readable by
    :func:`load_rig` and by ``cv2.FileStorage``; ``extra`` writes further keys into the open file
    (a calibration report)."""
    if distortion_model not in DISTORTION_MODELS:
        raise ConfigError(f"write_opencv_rig: distortion_model: expected one of {list(DISTORTION_MODELS)}, got {distortion_model!r}")
    if rig.left.width != rig.right.width or rig.left.height != rig.right.height:
        raise ConfigError(f"write_opencv_rig: expected cameras of one image size, got {rig.left.width}x{rig.left.height} "
                          f"and {rig.right.width}x{rig.right.height}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # atomically: FileStorage picks the format from the suffix, so the temporary file keeps it
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
    try:
        T_cr_cl = rig.T_cr_cl
        for key, value in (("K1", rig.left.K), ("D1", D_left), ("K2", rig.right.K), ("D2", D_right),
                           ("R", T_cr_cl[:3, :3]), ("T", T_cr_cl[:3, 3:])):
            if key[0] == "D":
                value = np.zeros(4 if distortion_model == "fisheye" else 5) if value is None else value
                value = np.asarray(value, float).reshape(1, -1)
            fs.write(key, np.asarray(value, float))
        fs.write("image_width", int(rig.left.width))
        fs.write("image_height", int(rig.left.height))
        fs.write("distortion_model", distortion_model)
        if extra is not None:
            extra(fs)
        fs.release()
        os.replace(tmp, path)
    finally:
        fs.release()
        Path(tmp).unlink(missing_ok=True)
