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
        P_cl, ok = triangulate_dlt_points(uv_l, uv_r, self.P_left, self.P_right, self.T_cr_cl)
        if not ok.all():
            raise DegenerateGeometryError(
                f"triangulate_dlt: points {np.flatnonzero(~ok).tolist()} lie behind a camera or at infinity (parallel rays)"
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
        P_cl, ok = triangulate_rectified_points(uv_l, uv_r, self.left.intrinsics, self.baseline)
        if not ok.all():
            d = uv_l[:, 0] - uv_r[:, 0]
            raise DegenerateGeometryError(f"triangulate_rectified: expected positive disparities, got {d[~ok]} px")
        return P_cl

    def triangulate(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Triangulate with the closed form when the rig is rectified, else with DLT. (N, 3) m, left frame."""
        if self.is_rectified:
            return self.triangulate_rectified(uv_l, uv_r)
        return self.triangulate_dlt(uv_l, uv_r)


def triangulate_rectified_points(uv_l: np.ndarray, uv_r: np.ndarray, intrinsics: np.ndarray, baseline) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`StereoRig.triangulate_rectified` over leading batch axes, without raising: points
    ``P_cl`` (..., N, 3) [m] of pixels (..., N, 2) [px] for rectified pairs of left intrinsics
    ``(fx, fy, cx, cy)`` (..., 4) and baselines (...,) [m], and whether each point has a positive
    disparity (..., N) (NaN where not)."""
    uv_l, uv_r = np.asarray(uv_l, float), np.asarray(uv_r, float)
    f = np.asarray(intrinsics, float)[..., None, :]
    d = uv_l[..., 0] - uv_r[..., 0]
    with np.errstate(invalid="ignore"):
        ok = d > MIN_DISPARITY_PX
    with np.errstate(divide="ignore", invalid="ignore"):
        Z = np.where(ok, f[..., 0] * np.asarray(baseline, float)[..., None] / d, np.nan)
        P = np.stack([(uv_l[..., 0] - f[..., 2]) * Z / f[..., 0], (uv_l[..., 1] - f[..., 3]) * Z / f[..., 1], Z], axis=-1)
    return P, ok


def triangulate_dlt_points(uv_l, uv_r, P_left, P_right, T_cr_cl) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`StereoRig.triangulate_dlt` over leading batch axes, without raising (Hartley & Zisserman
    §12.2): points ``P_cl`` (..., N, 3) m of pixels ``uv_l, uv_r`` (..., N, 2) px with projection
    matrices ``P_left``, ``P_right`` (..., 3, 4) and the right camera's ``T_cr_cl`` (..., 4, 4), one
    batched SVD; and whether each point is in front of both cameras at a finite distance (..., N)."""
    uv_l, uv_r = np.asarray(uv_l, float), np.asarray(uv_r, float)
    P_left, P_right, T_cr_cl = (np.asarray(a, float)[..., None, :, :] for a in (P_left, P_right, T_cr_cl))
    A = np.stack([uv_l[..., :1] * P_left[..., 2, :] - P_left[..., 0, :], uv_l[..., 1:] * P_left[..., 2, :] - P_left[..., 1, :],
                  uv_r[..., :1] * P_right[..., 2, :] - P_right[..., 0, :], uv_r[..., 1:] * P_right[..., 2, :] - P_right[..., 1, :]], axis=-2)
    finite = np.isfinite(A).all(axis=(-2, -1))
    A = np.where(finite[..., None, None], A, 0.0)
    X = np.linalg.svd(A)[2][..., -1, :]  # (..., N, 4) homogeneous
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = finite & (np.abs(X[..., 3]) >= 1e-12)
        P_cl = X[..., :3] / X[..., 3:]
        R, t = T_cr_cl[..., 2, :3], T_cr_cl[..., 2, 3]
        depth_r = ((R[..., 0] * P_cl[..., 0] + R[..., 1] * P_cl[..., 1]) + R[..., 2] * P_cl[..., 2]) + t
        ok &= (P_cl[..., 2] > 0) & (depth_r > 0)
    return P_cl, ok


class RigBatch:
    """The stereo rigs of a batch of trials as arrays, for :meth:`triangulate` (the batch form of
    :meth:`StereoRig.triangulate`, the same arithmetic).

    Parameters
    ----------
    rigs : sequence of StereoRig
        All rectified (closed form) or none (DLT).
    """

    def __init__(self, rigs):
        rigs = list(rigs)
        rectified = {r.is_rectified for r in rigs}
        if len(rectified) != 1:
            raise DegenerateGeometryError("RigBatch: expected all rigs rectified or none")
        self.rectified = rectified.pop()
        self.intrinsics = np.stack([r.left.intrinsics for r in rigs])
        self.baseline = np.array([r.baseline for r in rigs])
        self.P_left = np.stack([r.P_left for r in rigs])
        self.P_right = np.stack([r.P_right for r in rigs])
        self.T_cr_cl = np.stack([r.T_cr_cl for r in rigs])

    def triangulate(self, uv_l: np.ndarray, uv_r: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``P_cl`` (n, N, 3) [m] of pixels (n, N, 2) seen by the rigs ``index`` (n,), and whether
        each trial's points are all defined (n,) (every pixel measured, positive disparities or
        points in front of both cameras)."""
        if self.rectified:
            P_cl, ok = triangulate_rectified_points(uv_l, uv_r, self.intrinsics[index], self.baseline[index])
        else:
            P_cl, ok = triangulate_dlt_points(uv_l, uv_r, self.P_left[index], self.P_right[index], self.T_cr_cl[index])
        return P_cl, ok.all(axis=-1) & np.isfinite(P_cl).all(axis=(-2, -1))
