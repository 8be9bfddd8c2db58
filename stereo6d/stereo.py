"""A stereo pair of pinhole cameras and triangulation.

Frames: ``cl`` the left camera, ``cr`` the right camera (both OpenCV axes); ``T_cl_cr`` is the right
camera's pose in the left camera frame. A rectified pair has ``R_cl_cr = I``, the right camera at
``(B, 0, 0)`` in the left frame (baseline ``B > 0``), and identical intrinsics, so the disparity
``d = u_l - u_r`` is positive for points in front.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import DegenerateGeometryError

#: Disparities at or below this [px] are treated as zero (point at infinity or behind).
MIN_DISPARITY_PX = 1e-9


@dataclass(frozen=True)
class StereoRig:
    """Two pinhole cameras and the right camera's pose in the left camera frame.

    Parameters
    ----------
    left, right : PinholeCamera
    T_cl_cr : (4, 4) rigid transform [m]; the baseline ``|p_cl_cr|`` must be positive.
    """

    left: PinholeCamera
    right: PinholeCamera
    T_cl_cr: np.ndarray
    T_cr_cl: np.ndarray = field(init=False, repr=False)
    P_left: np.ndarray = field(init=False, repr=False)
    P_right: np.ndarray = field(init=False, repr=False)
    is_rectified: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        T = as_transform(self.T_cl_cr, "T_cl_cr")
        if np.linalg.norm(T[:3, 3]) <= 1e-9:
            raise DegenerateGeometryError(f"StereoRig: expected a positive baseline, got |p_cl_cr| = {np.linalg.norm(T[:3, 3])} m")
        T_cr_cl = se3.inv(T)
        object.__setattr__(self, "T_cl_cr", T)
        object.__setattr__(self, "T_cr_cl", T_cr_cl)
        object.__setattr__(self, "P_left", self.left.K @ np.eye(3, 4))
        object.__setattr__(self, "P_right", self.right.K @ T_cr_cl[:3, :])
        # rectified: R_cl_cr = I, right camera at (B, 0, 0), identical intrinsics; triangulate_rectified applies
        rectified = bool(
            np.allclose(T[:3, :3], np.eye(3), atol=1e-12)
            and abs(T[1, 3]) < 1e-12
            and abs(T[2, 3]) < 1e-12
            and T[0, 3] > 0
            and self.left == self.right
        )
        object.__setattr__(self, "is_rectified", rectified)

    @classmethod
    def rectified(cls, camera: PinholeCamera, baseline: float) -> "StereoRig":
        """A rectified parallel pair: both cameras ``camera``, the right one at ``(baseline, 0, 0)`` [m]."""
        if not np.isfinite(baseline) or baseline <= 0:
            raise DegenerateGeometryError(f"StereoRig.rectified: expected baseline > 0 [m], got {baseline}")
        return cls(camera, camera, se3.make_T(np.eye(3), [baseline, 0.0, 0.0]))

    @property
    def baseline(self) -> float:
        """Distance between the optical centres [m]."""
        return float(np.linalg.norm(self.T_cl_cr[:3, 3]))

    def project(self, P_cl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels ``(uv_l, uv_r)``, each (N, 2) [px], of points ``P_cl`` (N, 3) [m] in the left frame.

        Raises :class:`DegenerateGeometryError` for a point behind either camera.
        """
        P_cl = as_array(P_cl, "P_cl", (None, 3))
        return self.left.project(P_cl), self.right.project(se3.transform_points(self.T_cr_cl, P_cl))

    def triangulate_dlt(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Linear (DLT) triangulation (Hartley & Zisserman, §12.2), one SVD per point.

        Parameters
        ----------
        uv_l, uv_r : (N, 2) px, corresponding pixels in the left and right images.

        Returns
        -------
        P_cl : (N, 3) m, points in the left camera frame.

        Raises
        ------
        DegenerateGeometryError
            A point triangulates at infinity or behind either camera.
        """
        uv_l = as_array(uv_l, "uv_l", (None, 2))
        uv_r = as_array(uv_r, "uv_r", (uv_l.shape[0], 2))
        Pl, Pr = self.P_left, self.P_right
        A = np.stack(
            [
                uv_l[:, :1] * Pl[2] - Pl[0],
                uv_l[:, 1:] * Pl[2] - Pl[1],
                uv_r[:, :1] * Pr[2] - Pr[0],
                uv_r[:, 1:] * Pr[2] - Pr[1],
            ],
            axis=1,
        )  # (N, 4, 4)
        X = np.linalg.svd(A)[2][:, -1, :]  # (N, 4) homogeneous
        if np.any(np.abs(X[:, 3]) < 1e-12):
            raise DegenerateGeometryError("triangulate_dlt: a point triangulates at infinity (parallel rays)")
        P_cl = X[:, :3] / X[:, 3:]
        depth_r = se3.transform_points(self.T_cr_cl, P_cl)[:, 2]
        if np.any(P_cl[:, 2] <= 0) or np.any(depth_r <= 0):
            raise DegenerateGeometryError(
                f"triangulate_dlt: points {np.flatnonzero((P_cl[:, 2] <= 0) | (depth_r <= 0)).tolist()} lie behind a camera"
            )
        return P_cl

    def triangulate_rectified(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Closed-form triangulation for a rectified pair: ``Z = fx B / d``, ``X = (u_l - cx) Z / fx``,
        ``Y = (v_l - cy) Z / fy`` with disparity ``d = u_l - u_r``.

        Parameters
        ----------
        uv_l, uv_r : (N, 2) px.

        Returns
        -------
        P_cl : (N, 3) m.

        Raises
        ------
        DegenerateGeometryError
            The rig is not rectified, or a disparity is zero or negative (point at infinity/behind).
        """
        if not self.is_rectified:
            raise DegenerateGeometryError("triangulate_rectified: the rig is not rectified; use triangulate_dlt")
        uv_l = as_array(uv_l, "uv_l", (None, 2))
        uv_r = as_array(uv_r, "uv_r", (uv_l.shape[0], 2))
        d = uv_l[:, 0] - uv_r[:, 0]
        if np.any(d <= MIN_DISPARITY_PX):
            raise DegenerateGeometryError(f"triangulate_rectified: expected positive disparities, got {d[d <= MIN_DISPARITY_PX]} px")
        cam = self.left
        Z = cam.fx * self.baseline / d
        return np.column_stack([(uv_l[:, 0] - cam.cx) * Z / cam.fx, (uv_l[:, 1] - cam.cy) * Z / cam.fy, Z])

    def triangulate(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Triangulate with the closed form when the rig is rectified, else with DLT. (N, 3) m, left frame."""
        if self.is_rectified:
            return self.triangulate_rectified(uv_l, uv_r)
        return self.triangulate_dlt(uv_l, uv_r)
