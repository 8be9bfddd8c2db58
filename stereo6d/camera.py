"""The pinhole camera model in pixel coordinates (OpenCV conventions, no lens distortion)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo6d.checks import as_array
from stereo6d.errors import DegenerateGeometryError, ShapeError

#: Points closer to the image plane than this [m] count as "behind" the camera.
MIN_DEPTH = 1e-6


#: Bound on ``fx``, ``fy``, ``|cx|``, ``|cy|`` [px]: a focal length of 1e7 px sees 0.004 deg across a
#: 640 px image; larger values are not a camera (and overflow products of the intrinsics).
MAX_INTRINSIC_PX = 1e7


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera: ``u = fx X/Z + cx``, ``v = fy Y/Z + cy`` for a point ``(X, Y, Z)`` in the
    camera frame (x right, y down, z forward) [m], pixels ``(u, v)`` [px].

    Parameters
    ----------
    fx, fy : float, px
        Focal lengths; must be positive.
    cx, cy : float, px
        Principal point.
    width, height : int, px
        Image size; a pixel ``(u, v)`` is inside when ``-0.5 <= u < width - 0.5`` (and likewise v).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, self.width, self.height)
        if not all(np.isfinite(float(x)) for x in values):
            raise ShapeError(f"PinholeCamera: expected finite parameters, got {values}")
        if self.fx <= 0 or self.fy <= 0:
            raise ShapeError(f"PinholeCamera: expected fx > 0 and fy > 0 [px], got fx={self.fx}, fy={self.fy}")
        if max(self.fx, self.fy, abs(self.cx), abs(self.cy)) > MAX_INTRINSIC_PX:
            raise ShapeError(f"PinholeCamera: expected fx, fy, |cx|, |cy| <= {MAX_INTRINSIC_PX:g} px, got "
                             f"fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}")
        if self.width <= 0 or self.height <= 0 or int(self.width) != self.width or int(self.height) != self.height:
            raise ShapeError(
                f"PinholeCamera: expected positive integer width and height [px], got {self.width}x{self.height}"
            )

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        """Camera from a config mapping with keys ``fx, fy, cx, cy, width, height``."""
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))

    @property
    def intrinsics(self) -> np.ndarray:
        """``(fx, fy, cx, cy)`` (4,) [px], the parameters of :func:`project_points`."""
        return np.array([self.fx, self.fy, self.cx, self.cy])

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @property
    def K(self) -> np.ndarray:
        """Camera matrix (3, 3) [px]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, P_c: np.ndarray) -> np.ndarray:
        """Pixels ``uv`` (N, 2) [px] of points ``P_c`` (N, 3) [m] in the camera frame.

        Raises
        ------
        ShapeError
            ``P_c`` is not a finite (N, 3) array.
        DegenerateGeometryError
            A point lies on or behind the image plane (``Z <= MIN_DEPTH``).
        """
        P = as_array(P_c, "P_c", (None, 3))
        Z = P[:, 2]
        if np.any(Z <= MIN_DEPTH):
            raise DegenerateGeometryError(
                f"project: points {np.flatnonzero(Z <= MIN_DEPTH).tolist()} are behind the camera (Z={Z[Z <= MIN_DEPTH]})"
            )
        return self._project(P)

    def _project(self, P: np.ndarray) -> np.ndarray:
        return P[:, :2] / P[:, 2:3] * (self.fx, self.fy) + (self.cx, self.cy)

    def inside(self, uv: np.ndarray) -> np.ndarray:
        """Whether pixels ``uv`` (N, 2) lie inside the image: (N,) bool (False for NaN)."""
        uv = np.asarray(uv, dtype=float)
        with np.errstate(invalid="ignore"):
            return ((uv >= -0.5) & (uv < (self.width - 0.5, self.height - 0.5))).all(axis=1)

    def project_visible(self, P_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project points and say which are visible (in front of the camera and inside the image).

        Returns
        -------
        uv : (N, 2) px
            Pixels; rows of points behind the camera are NaN (and flagged not visible).
        visible : (N,) bool
        """
        return self._project_visible_rows(as_array(P_c, "P_c", (None, 3)).tolist())

    def _project_visible_rows(self, P_c) -> tuple[np.ndarray, np.ndarray]:
        # project_visible of already validated points given as (x, y, z) float rows
        uv, visible = self._project_visible_floats(P_c)
        uv = np.array(uv)
        uv.shape = (-1, 2)  # cheaper than reshape()
        return uv, np.array(visible, dtype=bool)

    def _project_visible_floats(self, P_c) -> tuple[list, list]:
        # the pixels as a flat list (u0, v0, u1, ...) and the visibility flags of (x, y, z) float rows.
        # Plain floats: for a marker's few points this beats small-array arithmetic several times over
        # (and a flat list converts to an array faster than a list of pairs)
        fx, fy, cx, cy = self.fx, self.fy, self.cx, self.cy
        u_max, v_max = self.width - 0.5, self.height - 0.5
        uv, visible = [], []
        for x, y, z in P_c:
            if z > MIN_DEPTH:
                u, v = fx * x / z + cx, fy * y / z + cy
                uv += (u, v)
                visible.append(-0.5 <= u < u_max and -0.5 <= v < v_max)
            else:
                uv += (np.nan, np.nan)
                visible.append(False)
        return uv, visible

    def normalized(self, uv: np.ndarray) -> np.ndarray:
        """Normalized image coordinates ``(x, y) = ((u - cx)/fx, (v - cy)/fy)`` (N, 2) of pixels (N, 2)."""
        uv = as_array(uv, "uv", (None, 2))
        return np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])

    def back_project(self, uv: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """Points ``P_c`` (N, 3) [m] at depths ``Z`` (N,) [m] along the rays of pixels ``uv`` (N, 2)."""
        xy = self.normalized(uv)
        Z = np.broadcast_to(np.asarray(Z, float), (xy.shape[0],))
        if np.any(Z <= MIN_DEPTH):
            raise DegenerateGeometryError(f"back_project: expected positive depths, got {Z}")
        return np.column_stack([xy * Z[:, None], Z])


def project_points(P_c: np.ndarray, intrinsics: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and visibility of points in a batch of pinhole cameras (the batch form of
    :meth:`PinholeCamera.project_visible`, the same arithmetic).

    Parameters
    ----------
    P_c : (..., N, 3) m
        Points in each camera's frame.
    intrinsics : (..., 4) px
        ``(fx, fy, cx, cy)`` per camera, broadcast against the batch axes of ``P_c``.
    size : (..., 2) px
        ``(width, height)`` per camera.

    Returns
    -------
    uv : (..., N, 2) px
        ``u = fx X/Z + cx``, ``v = fy Y/Z + cy``; NaN rows for points on or behind the image plane
        (``Z <= MIN_DEPTH``).
    visible : (..., N) bool
        In front and inside the image (``-0.5 <= u < width - 0.5``, likewise v).
    """
    P_c = np.asarray(P_c, float)
    f = np.asarray(intrinsics, float)[..., None, :]
    wh = np.asarray(size, float)[..., None, :]
    x, y, z = P_c[..., 0], P_c[..., 1], P_c[..., 2]
    front = z > MIN_DEPTH
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(front, f[..., 0] * x / z + f[..., 2], np.nan)
        v = np.where(front, f[..., 1] * y / z + f[..., 3], np.nan)
        visible = front & (-0.5 <= u) & (u < wh[..., 0] - 0.5) & (-0.5 <= v) & (v < wh[..., 1] - 0.5)
    return np.stack([u, v], axis=-1), visible


def check_uv(uv, name: str, n: int | None = None) -> np.ndarray:
    """Validate a pixel array (N, 2) (N = ``n`` when given) and return it as float."""
    return as_array(uv, name, (n, 2))
