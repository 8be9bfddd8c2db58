"""The 6D visual space: virtual orthogonal cameras, the 6D visual pose ``W_s`` and its Jacobians.

method.md §1–§2 (Cai, Dean-León, Somani, Knoll, IROS 2014, §III). Four coplanar marker points seen
by a stereo pair are triangulated **with the parameters the controller believes in** (nominal
intrinsics, nominal ``T_cl_cr``) and viewed by two orthographic virtual cameras of magnification
``rho`` [px/m] in a user-chosen virtual frame ``V``::

    X_s = rho R_V_cl (P_cl - t_cl_V)                          (3,) px, one per point   (§1)
    x_s = mean of the 4 X_s,   R_s = frame of the 4 X_s (a/b vectors),   theta_s = ZYX(R_s)   (§2)
    W_s = [x_s, y_s, z_s, alpha_s, beta_s, gamma_s]            px, rad

Two Jacobians map the end-effector twist ``(v, omega)`` (velocity of the marker centroid and angular
velocity, both in the base frame ``b``, the command of
:class:`stereo6d.plants.FreeFlyingEndEffector`) to ``W_s_dot``:

* :func:`image_jacobian` is method.md's ``J_img = blockdiag(rho R_V_b, T(theta_s)^-1 R_V_b)``. It is
  **exact only when the believed rig equals the true one** (metric triangulation, ``X_s =
  rho R_V_b (p_b - t)``). With ``R_V_b`` replaced by the assumed rig rotation and ``rho`` by the
  nominal one it is the controller's estimate ``J_img_hat``.
* :func:`exact_image_jacobian` is the true sensitivity of the ``W_s`` the controller computes, for any
  believed-vs-true rig pair: ``dW_s/duv`` (:func:`measurement_jacobian`, through the nominal
  triangulation, the a/b frame and the Euler extraction) times the stacked 16x6 stereo point Jacobian
  of the true rig (:func:`stereo_point_jacobian`). It reduces to :func:`image_jacobian` for a
  calibrated rig (tested), and it is the ``J_img`` in ``Q = J_img J_img_hat^-1`` of the convergence
  condition ``Q + Q^T > 0`` (method.md §2) under miscalibration.

With wrong nominal intrinsics the triangulated points are an affine (rectified rigs) or projective
(general rigs) distortion of the true ones, so ``R_s`` is no longer ``R_V_cl R_cl_marker``; the
distortion is a measured quantity, not assumed away.

Degeneracy policy (all raise :class:`~stereo6d.errors.DegenerateGeometryError`): zero or negative
disparity (rectified closed form), a point triangulating behind a camera or at infinity (DLT), an
unmeasured (NaN) pixel, coincident, collinear, non-coplanar or non-cyclic marker points, measured
visual points whose a/b vectors are (near) parallel. The Euler singularity ``cos beta_s -> 0`` does
**not** raise: ``W_s`` stays defined (alpha/gamma split fixed with ``gamma = 0`` exactly at it),
``cos beta_s`` is returned with every measurement and :func:`image_jacobian_cond` grows as
``sqrt((1 + |sin beta|) / (1 - |sin beta|))`` (inf at the singularity), which the runner turns into
``SINGULAR``. The inverse ``J_img_hat^-1 = blockdiag(R^T / rho, R^T T(theta_s))`` stays bounded there,
so the command never becomes non-finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stereo6d import se3
from stereo6d.camera import MIN_DEPTH
from stereo6d.checks import as_array, as_transform
from stereo6d.conventions import angle_error
from stereo6d.errors import DegenerateGeometryError, ShapeError
from stereo6d.features import point_interaction_matrix
from stereo6d.linalg import transform
from stereo6d.se3 import GIMBAL_COS_EPS, euler_zyx, euler_zyx_from_entries
from stereo6d.stereo import MIN_DISPARITY_PX, StereoRig, triangulate_dlt_points

#: Relative tolerances of the marker-geometry checks (fractions of the marker's diameter).
MARKER_COPLANAR_TOL = 1e-3
MARKER_DEGENERATE_TOL = 1e-6


# --------------------------------------------------------------------------------- the frame
@dataclass(frozen=True)
class VirtualFrame:
    """The virtual visual frame ``V`` in which the orthogonal virtual cameras look (method.md §1).

    Attributes
    ----------
    R_V_cl : (3, 3)
        Rotation from the left camera frame to ``V`` (default identity: ``V`` = left camera axes).
    t_cl_V : (3,) m
        Origin of ``V`` in the left camera frame (default 0).
    """

    R_V_cl: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_cl_V: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R = as_array(self.R_V_cl, "R_V_cl", (3, 3))
        as_transform(se3.make_T(R, np.zeros(3)), "R_V_cl")
        object.__setattr__(self, "R_V_cl", R)
        object.__setattr__(self, "t_cl_V", as_array(self.t_cl_V, "t_cl_V", (3,)))

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.R_V_cl, np.eye(3)) and not np.any(self.t_cl_V))


def default_rho(rig: StereoRig) -> float:
    """Default magnification ``rho = f / B`` [px/m] (method.md §1 [D]): the left camera's ``fx`` over
    the baseline of ``rig`` (use the nominal rig), so that for a rectified pair ``z_s = f^2 / d``."""
    return float(rig.left.fx / rig.baseline)


# ----------------------------------------------------------------------------- orientation
def euler_rate_matrix(theta: np.ndarray) -> np.ndarray:
    """``T(theta)`` (..., 3, 3) with ``omega = T(theta) theta_dot`` for ZYX angles ``theta = (alpha, beta, gamma)``
    [rad], ``omega`` the angular velocity in the frame in which ``R`` is expressed (method.md §2)::

        T = [[c_g c_b, -s_g, 0], [s_g c_b, c_g, 0], [-s_b, 0, 1]]
    """
    theta = np.asarray(theta, dtype=float)
    cb, sb = np.cos(theta[..., 1]), np.sin(theta[..., 1])
    cg, sg = np.cos(theta[..., 2]), np.sin(theta[..., 2])
    T = np.zeros(theta.shape[:-1] + (3, 3))
    T[..., 0, 0], T[..., 0, 1] = cg * cb, -sg
    T[..., 1, 0], T[..., 1, 1] = sg * cb, cg
    T[..., 2, 0], T[..., 2, 2] = -sb, 1.0
    return T


def euler_rate_matrix_inv(theta: np.ndarray) -> np.ndarray:
    """``T(theta)^-1`` (..., 3, 3), closed form (``det T = cos beta``)::

        T^-1 = [[c_g / c_b, s_g / c_b, 0], [-s_g, c_g, 0], [c_g t_b, s_g t_b, 1]]

    Raises
    ------
    DegenerateGeometryError
        ``cos beta == 0`` (the Euler singularity).
    """
    theta = np.asarray(theta, dtype=float)
    cb, sb = np.cos(theta[..., 1]), np.sin(theta[..., 1])
    if np.any(np.abs(cb) < GIMBAL_COS_EPS):
        raise DegenerateGeometryError("euler_rate_matrix_inv: cos beta = 0, the ZYX Euler singularity (beta = +-90 deg)")
    cg, sg = np.cos(theta[..., 2]), np.sin(theta[..., 2])
    Ti = np.zeros(theta.shape[:-1] + (3, 3))
    Ti[..., 0, 0], Ti[..., 0, 1] = cg / cb, sg / cb
    Ti[..., 1, 0], Ti[..., 1, 1] = -sg, cg
    Ti[..., 2, 0], Ti[..., 2, 1], Ti[..., 2, 2] = cg * sb / cb, sg * sb / cb, 1.0
    return Ti


def _ab_vectors(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # method.md §2: a = (X1 + X4)/2 - (X2 + X3)/2,  b = (X1 + X2)/2 - (X3 + X4)/2
    a = 0.5 * (X[..., 0, :] + X[..., 3, :] - X[..., 1, :] - X[..., 2, :])
    b = 0.5 * (X[..., 0, :] + X[..., 1, :] - X[..., 2, :] - X[..., 3, :])
    return a, b


def visual_orientation(X: np.ndarray) -> np.ndarray:
    """Frame ``R_s = [e1 e2 e3]`` (3, 3) of 4 points in cyclic order (method.md §2)::

        a = (X1 + X4)/2 - (X2 + X3)/2,   b = (X1 + X2)/2 - (X3 + X4)/2
        e1 = a/|a|,  e3 = (e1 x b)/|e1 x b|,  e2 = e3 x e1

    Scale-invariant, so it is the same function for the visual points ``X_s`` [px] and for the marker
    points ``P_ee`` [m] (giving ``R_ee_marker``).

    Parameters
    ----------
    X : (4, 3) points, any unit, expressed in some frame F.

    Returns
    -------
    R_F_s : (3, 3) rotation.

    Raises
    ------
    DegenerateGeometryError
        ``a`` vanishes or ``b`` is parallel to it (collinear/coincident points, non-cyclic order).
    """
    X = as_array(X, "X", (4, 3))
    return _orientation(X)


def _orientation(X: np.ndarray) -> np.ndarray:
    # visual_orientation of a validated (4, 3) array, raising on the degenerate cases
    R, ok = visual_orientations(X)
    if not ok:
        a, b = _ab_vectors(X)
        na = float(np.linalg.norm(a))
        if not na > MARKER_DEGENERATE_TOL * math.sqrt(na * na + float(b @ b)):
            raise DegenerateGeometryError(f"visual_orientation: expected |a| > 0, got |a| = {na:.3g} (points coincident or not cyclic)")
        raise DegenerateGeometryError("visual_orientation: expected b not parallel to a (collinear points)")
    return R


# ---------------------------------------------------------------------------------- marker
def validate_marker(P: np.ndarray, coplanar_tol: float = MARKER_COPLANAR_TOL) -> np.ndarray:
    """Check a 4-point marker: coplanar, in cyclic order around a convex quadrilateral, no coincident or
    collinear points. Any size.

    Parameters
    ----------
    P : (4, 3) m, marker points in the end-effector frame, in cyclic order.
    coplanar_tol : float
        Largest distance from the best-fit plane, as a fraction of the marker's diameter.

    Returns
    -------
    (4, 3) float array (validated copy).

    Raises
    ------
    ShapeError
        Not a finite (4, 3) array.
    DegenerateGeometryError
        Coincident points, three collinear points, points off a common plane, or an order that is not
        cyclic (a self-intersecting quadrilateral).
    """
    P = as_array(P, "P_marker", (4, 3)).copy()
    diam = max(float(np.linalg.norm(P[i] - P[j])) for i in range(4) for j in range(i + 1, 4))
    if diam == 0.0:
        raise DegenerateGeometryError("validate_marker: expected 4 distinct points, got all coincident")
    for i in range(4):
        for j in range(i + 1, 4):
            if np.linalg.norm(P[i] - P[j]) <= MARKER_DEGENERATE_TOL * diam:
                raise DegenerateGeometryError(f"validate_marker: points {i} and {j} coincide")
    centred = P - P.mean(axis=0)
    normal = np.linalg.svd(centred)[2][-1]
    off = float(np.max(np.abs(centred @ normal)))
    if off > coplanar_tol * diam:
        raise DegenerateGeometryError(
            f"validate_marker: expected coplanar points (off-plane <= {coplanar_tol * diam:.3g} m), got {off:.3g} m"
        )
    # turning direction at every corner: same sign everywhere <=> convex and cyclic; zero <=> collinear
    turns = np.array([np.cross(P[(i + 1) % 4] - P[i], P[(i + 2) % 4] - P[(i + 1) % 4]) @ normal for i in range(4)])
    if np.any(np.abs(turns) <= MARKER_DEGENERATE_TOL * diam * diam):
        raise DegenerateGeometryError(f"validate_marker: three consecutive points are collinear (turns {turns})")
    if not (np.all(turns > 0) or np.all(turns < 0)):
        raise DegenerateGeometryError(
            "validate_marker: expected the points in cyclic order around a convex quadrilateral, got a "
            f"self-intersecting or concave order (corner turns {np.sign(turns).astype(int).tolist()})"
        )
    _orientation(P)
    return P


def marker_points_frame(P: np.ndarray) -> np.ndarray:
    """Pose ``T_m_s`` (4, 4) of the frame four marker points define, in the frame ``m`` they are given
    in: origin at their centroid (the point ``x_s`` follows), axes their a/b frame
    (:func:`visual_orientation`, what ``theta_s`` measures). Identity when ``m`` is that frame (a
    centred square listed from its (+x, +y) corner, anticlockwise about +z).

    Parameters
    ----------
    P : (4, 3) m, marker points in frame ``m``, in cyclic order (checked by :func:`validate_marker`).
    """
    P = validate_marker(P)
    return se3.make_T(_orientation(P), P.mean(axis=0))


# ---------------------------------------------------------------------------- measurement
@dataclass(frozen=True)
class VisualMeasurement:
    """One 6D visual pose measurement.

    Attributes
    ----------
    W_s : (6,) ``[x_s, y_s, z_s]`` px, ``[alpha_s, beta_s, gamma_s]`` rad.
    X_s : (4, 3) px, the visual points.
    R_s : (3, 3), the visual orientation ``R_V_s``.
    cos_beta : float, ``cos beta_s`` (0 at the Euler singularity).
    """

    W_s: np.ndarray
    X_s: np.ndarray
    R_s: np.ndarray
    cos_beta: float


class VisualSpace:
    """The controller's visual space: the stereo rig it believes in, the virtual frame and ``rho``.

    Parameters
    ----------
    rig : StereoRig
        The **nominal** rig (nominal intrinsics of both cameras, nominal ``T_cl_cr``).
    frame : VirtualFrame, optional
        Default: the left camera frame.
    rho : float, optional, px/m
        Default :func:`default_rho` of ``rig``.

    Notes
    -----
    A rectified nominal rig uses the closed form of method.md §1 (with ``rho = f/B``:
    ``x_s = f (u_l - c_u)/d``, ``y_s = f (v_l - c_v) fx/(fy d)``, ``z_s = f^2/d``; only ``f`` and the
    principal point matter). Any other rig triangulates by linear DLT with the nominal parameters
    (:meth:`stereo6d.stereo.StereoRig.triangulate_dlt`).
    """

    def __init__(self, rig: StereoRig, frame: VirtualFrame | None = None, rho: float | None = None):
        if not isinstance(rig, StereoRig):
            raise ShapeError(f"VisualSpace: expected a StereoRig, got {type(rig).__name__}")
        self.rig = rig
        self.frame = VirtualFrame() if frame is None else frame
        self.rho = default_rho(rig) if rho is None else float(rho)
        if not (math.isfinite(self.rho) and self.rho > 0):
            raise ShapeError(f"VisualSpace: expected rho > 0 [px/m], got {self.rho}")
        self.rectified = rig.is_rectified
        cam = rig.left
        # closed form: X_s_cl = k/d (u_l - cx, (v_l - cy) fx/fy, fx), k = rho B
        self._k = self.rho * rig.baseline
        self._cx, self._cy, self._fx, self._fyx = cam.cx, cam.cy, cam.fx, cam.fx / cam.fy
        self._rhoR = self.rho * self.frame.R_V_cl
        self._offset = self.frame.R_V_cl @ (self.rho * self.frame.t_cl_V)
        self._identity = self.frame.is_identity
        self._arrays: SpaceBatch | None = None

    # -- points
    def points(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Visual points ``X_s = rho R_V_cl (P_cl - t_cl_V)`` (N, 3) px of pixels ``uv_l, uv_r`` (N, 2) px
        (method.md §1), ``P_cl`` triangulated with the nominal rig.

        Raises
        ------
        DegenerateGeometryError
            A pixel is not measured (NaN), a disparity is zero or negative (rectified), or a point
            triangulates behind a camera / at infinity (DLT).
        """
        uv_l, uv_r = _pixel_pair(uv_l, uv_r)
        finite = np.isfinite(uv_l).all() and np.isfinite(uv_r).all()
        if self.rectified and finite:
            X, ok = _closed_form_points(uv_l, uv_r, self._k, self._cx, self._cy, self._fx, self._fyx)
            if not self._identity:
                X = transform(self.frame.R_V_cl, -self._offset, X)
        else:
            X, ok = self._batch().points(uv_l[None], uv_r[None], _ONE)
            X, ok = X[0], ok[0]
        if not (finite and ok):
            if not (np.isfinite(uv_l).all() and np.isfinite(uv_r).all()):
                raise DegenerateGeometryError("visual_points: a marker point is not measured (NaN pixels)")
            if self.rectified:
                d = uv_l[:, 0] - uv_r[:, 0]
                raise DegenerateGeometryError(f"visual_points: expected positive disparities, got d = {d[d <= MIN_DISPARITY_PX]} px")
            self.rig.triangulate_dlt(uv_l, uv_r)  # raises, naming the point
            raise DegenerateGeometryError("visual_points: a point triangulates behind a camera or at infinity")
        return X

    def _batch(self) -> "SpaceBatch":
        # this space as a batch of one: the single measurement is the batched one
        if self._arrays is None:
            self._arrays = SpaceBatch([self])
        return self._arrays

    # -- pose
    def measure(self, uv_l: np.ndarray, uv_r: np.ndarray) -> VisualMeasurement:
        """The 6D visual pose of 4 marker points (method.md §2).

        Parameters
        ----------
        uv_l, uv_r : (4, 2) px, the marker points in cyclic order in the left and right images.

        Returns
        -------
        VisualMeasurement

        Raises
        ------
        ShapeError
            Not two (4, 2) arrays.
        DegenerateGeometryError
            See :meth:`points` and :func:`visual_orientation`.
        """
        uv_l, uv_r = _pixel_pair(uv_l, uv_r)
        if len(uv_l) != 4:
            raise ShapeError(f"uv_l, uv_r: expected (4, 2) marker pixels, got {len(uv_l)} points")
        X = self.points(uv_l, uv_r)
        W_s, R_s, ok = _pose_of(X)
        if not ok:
            _orientation(X)  # raises, naming the degeneracy
        return VisualMeasurement(W_s, X, R_s, math.cos(W_s[4]))

    def pose(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """``W_s`` (6,) [px, rad] of (4, 2) pixel arrays; see :meth:`measure`."""
        return self.measure(uv_l, uv_r).W_s

    # -- its sensitivity
    def measurement_jacobian(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """``dW_s / duv`` (6, 16) of the measurement with respect to the 16 pixel coordinates.

        Columns ordered ``u1l, v1l, ..., u4l, v4l, u1r, v1r, ..., u4r, v4r`` (the rows of the stacked
        stereo point Jacobian, :func:`stereo_point_jacobian`). Chain rule through the nominal
        triangulation (closed form, or first-order perturbation of the DLT's smallest singular
        vector), ``X_s``, the a/b frame (``omega_s = 1/2 sum_i e_i x de_i``) and
        ``theta_dot = T(theta_s)^-1 omega_s``.

        Raises
        ------
        DegenerateGeometryError
            As :meth:`measure`, or at the Euler singularity.
        """
        m = self.measure(uv_l, uv_r)
        uv_l = np.asarray(uv_l, float)
        uv_r = np.asarray(uv_r, float)
        dP = self._triangulation_jacobian(uv_l, uv_r)  # (4, 3, 4): d P_cl_i / d(u_l, v_l, u_r, v_r)_i
        dX = np.zeros((4, 3, 16))
        for i in range(4):
            dXi = self._rhoR @ dP[i]
            dX[i][:, 2 * i : 2 * i + 2] = dXi[:, :2]
            dX[i][:, 8 + 2 * i : 8 + 2 * i + 2] = dXi[:, 2:]
        J = np.empty((6, 16))
        J[:3] = dX.mean(axis=0)
        J[3:] = euler_rate_matrix_inv(m.W_s[3:]) @ _frame_angular_jacobian(m.X_s, dX)
        return J

    def _triangulation_jacobian(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        n = uv_l.shape[0]
        if self.rectified:
            B, fx, fyx = self.rig.baseline, self._fx, self._fyx
            d = uv_l[:, 0] - uv_r[:, 0]
            P = np.column_stack([uv_l[:, 0] - self._cx, (uv_l[:, 1] - self._cy) * fyx, np.full(n, fx)]) * (B / d)[:, None]
            J = np.zeros((n, 3, 4))
            J[:, :, 0] = -P / d[:, None]
            J[:, 0, 0] += B / d
            J[:, :, 2] = P / d[:, None]
            J[:, 1, 1] = B * fyx / d
            return J
        # DLT: x = smallest eigenvector of M = A^T A;  dx = -(M - l0 I)^+ dM x,  dM = dA^T A + A^T dA
        rows = (self.rig.P_left[2], self.rig.P_left[2], self.rig.P_right[2], self.rig.P_right[2])
        base = (self.rig.P_left[0], self.rig.P_left[1], self.rig.P_right[0], self.rig.P_right[1])
        w = np.column_stack([uv_l, uv_r])  # (n, 4)
        J = np.empty((n, 3, 4))
        for i in range(n):
            A = np.array([w[i, j] * rows[j] - base[j] for j in range(4)])
            lam, V = np.linalg.eigh(A.T @ A)
            x = V[:, 0]
            Ax = A @ x
            pinv = (V[:, 1:] / (lam[1:] - lam[0])) @ V[:, 1:].T
            for j in range(4):
                dMx = rows[j] * Ax[j] + A[j] * (rows[j] @ x)
                dx = -pinv @ dMx
                J[i, :, j] = (dx[:3] - x[:3] / x[3] * dx[3]) / x[3]
        return J


class SpaceBatch:
    """The visual spaces of a batch of trials (one nominal rig, frame and ``rho`` each) as arrays, for
    :meth:`measure`: the batch form of :meth:`VisualSpace.measure`, the same arithmetic.

    Parameters
    ----------
    spaces : sequence of VisualSpace
        Either all rectified (closed form) or all not (DLT).
    """

    def __init__(self, spaces):
        spaces = list(spaces)
        if not spaces:
            raise ShapeError("SpaceBatch: expected at least one VisualSpace")
        rectified = {s.rectified for s in spaces}
        if len(rectified) != 1:
            raise ShapeError("SpaceBatch: expected all nominal rigs rectified or none")
        self.n = len(spaces)
        self.rectified = rectified.pop()
        self.identity = all(s._identity for s in spaces)
        self.rho = np.array([s.rho for s in spaces])
        self.k = np.array([s._k for s in spaces])
        self.cx, self.cy = np.array([s._cx for s in spaces]), np.array([s._cy for s in spaces])
        self.fx, self.fyx = np.array([s._fx for s in spaces]), np.array([s._fyx for s in spaces])
        self.R_V_cl = np.stack([s.frame.R_V_cl for s in spaces])
        self.rhoR = np.stack([s._rhoR for s in spaces])
        self.offset = np.stack([s._offset for s in spaces])
        self.P_left = np.stack([s.rig.P_left for s in spaces])
        self.P_right = np.stack([s.rig.P_right for s in spaces])
        self.T_cr_cl = np.stack([s.rig.T_cr_cl for s in spaces])

    def points(self, uv_l: np.ndarray, uv_r: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Visual points ``X_s`` (n, N, 3) px of pixels (n, N, 2) seen by the spaces ``index`` (n,), and
        whether each is defined (n,) bool (every pixel measured, positive disparities or points in
        front of both cameras); see :meth:`VisualSpace.points`."""
        ok = np.isfinite(uv_l).all(axis=(-2, -1)) & np.isfinite(uv_r).all(axis=(-2, -1))
        if self.rectified:
            X, ok_d = _closed_form_points(uv_l, uv_r, self.k[index, None], self.cx[index, None], self.cy[index, None],
                                          self.fx[index, None], self.fyx[index, None])
            if not self.identity:
                X = transform(self.R_V_cl[index], -self.offset[index], X)
            return X, ok & ok_d
        P_cl, ok_dlt = triangulate_dlt_points(uv_l, uv_r, self.P_left[index], self.P_right[index], self.T_cr_cl[index])
        return transform(self.rhoR[index], -self.offset[index], P_cl), ok & ok_dlt.all(axis=-1)

    def measure(self, uv_l: np.ndarray, uv_r: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The 6D visual poses of 4 marker points per trial (method.md §2).

        Parameters
        ----------
        uv_l, uv_r : (n, 4, 2) px
        index : (n,) int, which spaces of the batch see them.

        Returns
        -------
        W_s : (n, 6) px, rad (NaN rows where not defined)
        R_s : (n, 3, 3)
        ok : (n,) bool, False where :meth:`VisualSpace.measure` raises DegenerateGeometryError.
        """
        X, ok = self.points(uv_l, uv_r, index)
        W_s, R_s, ok_frame = _pose_of(X)
        ok &= ok_frame
        W_s[~ok] = np.nan
        return W_s, R_s, ok


def _closed_form_points(uv_l, uv_r, k, cx, cy, fx, fyx):
    # method.md §1's closed form X_s = k/d (u_l - c_u, (v_l - c_v) fx/fy, fx), k = rho B, on pixels
    # (..., N, 2) with parameters broadcast against (..., N); and whether every disparity is positive
    u, v = uv_l[..., 0], uv_l[..., 1]
    d = u - uv_r[..., 0]
    X = np.empty(u.shape + (3,))
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (d > MIN_DISPARITY_PX).all(axis=-1)
        s = k / d
        X[..., 0], X[..., 1], X[..., 2] = s * (u - cx), s * (v - cy) * fyx, s * fx
    return X, ok


def visual_orientations(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`visual_orientation` over a leading batch axis, without raising: frames ``R_s`` (..., 3, 3)
    of points ``X`` (..., 4, 3) in cyclic order, and whether each is defined (..., bool: ``|a|`` and
    ``|e1 x b|`` above :data:`MARKER_DEGENERATE_TOL` times the points' size)."""
    X = np.asarray(X, float)
    e1, e2, e3, ok = _frame_of(X)
    R = np.empty(X.shape[:-2] + (3, 3))
    for i in range(3):
        R[..., i, 0], R[..., i, 1], R[..., i, 2] = e1[i], e2[i], e3[i]
    return R, ok


def _frame_of(X: np.ndarray):
    # the a/b frame's axes e1, e2, e3 as component triples and whether it is defined, from points
    # (..., 4, 3): numpy scalars for one set of points, arrays for a batch (one code path)
    x1, y1, z1 = X[..., 0, 0], X[..., 0, 1], X[..., 0, 2]
    x2, y2, z2 = X[..., 1, 0], X[..., 1, 1], X[..., 1, 2]
    x3, y3, z3 = X[..., 2, 0], X[..., 2, 1], X[..., 2, 2]
    x4, y4, z4 = X[..., 3, 0], X[..., 3, 1], X[..., 3, 2]
    ax, ay, az = 0.5 * (x1 + x4 - x2 - x3), 0.5 * (y1 + y4 - y2 - y3), 0.5 * (z1 + z4 - z2 - z3)
    bx, by, bz = 0.5 * (x1 + x2 - x3 - x4), 0.5 * (y1 + y2 - y3 - y4), 0.5 * (z1 + z2 - z3 - z4)
    with np.errstate(divide="ignore", invalid="ignore"):
        na = np.sqrt(ax * ax + ay * ay + az * az)
        size = np.sqrt(na * na + bx * bx + by * by + bz * bz)
        ok = na > MARKER_DEGENERATE_TOL * size
        ax, ay, az = ax / na, ay / na, az / na
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        ok = ok & (nn > MARKER_DEGENERATE_TOL * size)
        nx, ny, nz = nx / nn, ny / nn, nz / nn
    e2 = (ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax)
    return (ax, ay, az), e2, (nx, ny, nz), ok


def visual_error(W_s: np.ndarray, W_sd: np.ndarray) -> np.ndarray:
    """``dW = W_s - W_sd`` (..., 6) with the three angle rows wrapped (method.md §3) by
    :func:`stereo6d.conventions.angle_error`: to [-pi, pi), a half turn taken as ``-pi`` on every
    machine.

    Parameters
    ----------
    W_s, W_sd : (..., 6) ``[x_s, y_s, z_s]`` px, ``[alpha_s, beta_s, gamma_s]`` rad.
    """
    dW = np.asarray(W_s, float) - W_sd
    dW[..., 3:] = angle_error(dW[..., 3:])
    return dW


def _pixel_pair(uv_l, uv_r) -> tuple[np.ndarray, np.ndarray]:
    """Two pixel arrays (N, 2) [px] of the same shape (NaN allowed: unmeasured points), as floats."""
    uv_l = np.asarray(uv_l, dtype=float)
    uv_r = np.asarray(uv_r, dtype=float)
    if uv_l.ndim != 2 or uv_l.shape[1] != 2 or uv_r.shape != uv_l.shape:
        raise ShapeError(f"uv_l, uv_r: expected two (N, 2) arrays, got {uv_l.shape} and {uv_r.shape}")
    return uv_l, uv_r


def _pose_of(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``W_s`` (..., 6), ``R_s`` (..., 3, 3) and whether defined (...,) of visual points (..., 4, 3):
    the centroid, the a/b frame and its ZYX angles (method.md §2), one code path for one and many."""
    e1, e2, e3, ok = _frame_of(X)
    R_s = np.empty(X.shape[:-2] + (3, 3))
    for i in range(3):
        R_s[..., i, 0], R_s[..., i, 1], R_s[..., i, 2] = e1[i], e2[i], e3[i]
    W_s = np.empty(X.shape[:-2] + (6,))
    W_s[..., :3] = _centroid(X)
    W_s[..., 3], W_s[..., 4], W_s[..., 5] = euler_zyx_from_entries(e1[0], e2[0], e1[1], e2[1], e1[2], e2[2], e3[2])
    return W_s, R_s, ok


def _centroid(X: np.ndarray) -> np.ndarray:
    """``x_s`` (..., 3): the mean of 4 visual points (..., 4, 3), summed in order."""
    return 0.25 * (((X[..., 0, :] + X[..., 1, :]) + X[..., 2, :]) + X[..., 3, :])


_ONE = np.zeros(1, int)  # the index of a batch of one


def _frame_angular_jacobian(X: np.ndarray, dX: np.ndarray) -> np.ndarray:
    """``omega_s`` (3, K) of the a/b frame of points ``X`` (4, 3) for point rates ``dX`` (4, 3, K)."""
    a, b = _ab_vectors(X)
    da, db = _ab_vectors(np.moveaxis(dX, 2, 0))  # (K, 3)
    da, db = da.T, db.T
    na = np.linalg.norm(a)
    e1 = a / na
    de1 = (np.eye(3) - np.outer(e1, e1)) @ da / na
    n = np.cross(e1, b)
    nn = np.linalg.norm(n)
    e3 = n / nn
    dn = -se3.skew(b) @ de1 + se3.skew(e1) @ db
    de3 = (np.eye(3) - np.outer(e3, e3)) @ dn / nn
    e2 = np.cross(e3, e1)
    de2 = -se3.skew(e1) @ de3 + se3.skew(e3) @ de1
    return 0.5 * (se3.skew(e1) @ de1 + se3.skew(e2) @ de2 + se3.skew(e3) @ de3)


def visual_points(uv_l, uv_r, rig: StereoRig, frame: VirtualFrame | None = None, rho: float | None = None) -> np.ndarray:
    """``X_s = rho R_V_cl (P_cl - t_cl_V)`` (N, 3) px for pixels ``uv_l, uv_r`` (N, 2) px and the nominal
    ``rig`` (method.md §1). See :meth:`VisualSpace.points`."""
    return VisualSpace(rig, frame, rho).points(uv_l, uv_r)


def visual_pose(uv_left, uv_right, rig: StereoRig, frame: VirtualFrame | None = None, rho: float | None = None) -> np.ndarray:
    """The 6D visual pose ``W_s`` (6,) [px, rad] of the marker's (4, 2) pixels in both images, computed
    with the rig the controller believes in (method.md §2). See :meth:`VisualSpace.measure`; build a
    :class:`VisualSpace` once when calling it in a loop."""
    return VisualSpace(rig, frame, rho).pose(uv_left, uv_right)


# ------------------------------------------------------------------------------- Jacobians
def image_jacobian(theta_s: np.ndarray, R_V_b: np.ndarray, rho: float) -> np.ndarray:
    """method.md §2's ``J_img = blockdiag(rho R_V_b, T(theta_s)^-1 R_V_b)`` (..., 6, 6).

    Maps the end-effector twist (centroid velocity [m/s], angular velocity [rad/s], base frame) to
    ``W_s_dot`` [px/s, rad/s]. Exact for a calibrated rig; with the assumed rig rotation and the
    nominal ``rho`` it is the controller's ``J_img_hat``. ``det = rho^3 / cos beta_s``.

    Parameters
    ----------
    theta_s : (..., 3) rad, ``(alpha_s, beta_s, gamma_s)``.
    R_V_b : (..., 3, 3), ``R_V_cl R_cl_b`` (true or assumed).
    rho : float, px/m.

    Raises
    ------
    DegenerateGeometryError
        ``cos beta_s = 0``.
    """
    R_V_b = np.asarray(R_V_b, float)
    Ti = euler_rate_matrix_inv(theta_s)
    J = np.zeros(np.broadcast_shapes(Ti.shape[:-2], R_V_b.shape[:-2]) + (6, 6))
    J[..., :3, :3] = rho * R_V_b
    J[..., 3:, 3:] = Ti @ R_V_b
    return J


def pose_of_visual_pose(space: VisualSpace, W_s: np.ndarray) -> np.ndarray:
    """The metric pose ``T_cl_s`` (4, 4) [m] of the visual frame a 6D visual pose ``W_s`` (6,)
    [px, rad] describes, under the rig ``space`` believes in: the inverse of the virtual cameras
    (method.md §1), ``p_cl = R_V_cl^T x_s / rho + t_cl_V``, ``R_cl_s = R_V_cl^T R_s(theta_s)``.
    Metric only as far as the believed rig is right (for display: recordings, desired points)."""
    W_s = as_array(W_s, "W_s", (6,))
    R_cl_V = space.frame.R_V_cl.T
    return se3.make_T(R_cl_V @ se3.from_euler_zyx(W_s[3:]), R_cl_V @ W_s[:3] / space.rho + space.frame.t_cl_V)


def visual_pose_pixels(space: VisualSpace, W_s: np.ndarray, P_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(uv_l, uv_r)`` (N, 2) [px] at which the believed rig of ``space`` would see marker
    points ``P_m`` (N, 3) [m, any frame of the marker] at the 6D visual pose ``W_s`` (6,): the points
    placed in the visual frame they define (:func:`visual_orientation`, centroid at its origin) at
    :func:`pose_of_visual_pose`, then projected. Measuring them gives ``W_s`` back (tested); what a
    goal ``W_sd`` looks like, for display."""
    P_m = as_array(P_m, "P_m", (None, 3))
    R_m_s = visual_orientation(P_m)
    P_s = (P_m - P_m.mean(axis=0)) @ R_m_s
    return space.rig.project(se3.transform_points(pose_of_visual_pose(space, W_s), P_s))


def rig_orientation_from_marker(theta_s: np.ndarray, R_b_m: np.ndarray) -> np.ndarray:
    """The rig's orientation implied by one marker that both the rig and the arm's kinematics see:
    ``R_V_b = R_V_s R_b_m^T`` (3, 3), the base frame's axes in the visual frame (the ``R_V_b`` of
    :func:`image_jacobian`).

    ``R_V_s = Rz(gamma) Ry(beta) Rx(alpha)`` is the marker's measured visual orientation
    ``theta_s`` (3,) [rad] and ``R_b_m`` (3, 3) its frame's orientation in the base frame from the
    forward kinematics. Exact when the marker frame is the frame its points define (method.md §2;
    true of :class:`sim.world.MarkerDesign`; else pass the kinematics of that frame,
    ``R_b_m R_m_s`` with ``R_m_s`` from :func:`marker_points_frame`) and the rig is as nominal; with a
    rig miscalibrated in ``f``, ``c`` or ``B`` it is the rotation that the distorted visual
    orientation implies.
    """
    R_b_m = as_array(R_b_m, "R_b_m", (3, 3))
    return se3.from_euler_zyx(as_array(theta_s, "theta_s", (3,))) @ R_b_m.T


def rig_orientation_errors(R_V_cl: np.ndarray, R_b_cl: np.ndarray, R_V_b_hat: np.ndarray) -> np.ndarray:
    """Angles [rad] (T,) between estimated rig orientations ``R_V_b_hat`` (T, 3, 3) (e.g. the
    sliding-mode law's ``R_V_b_hat`` log) and the true ones ``R_V_cl R_b_cl^T`` of a rig whose left
    camera has the orientations ``R_b_cl`` (T, 3, 3), for the virtual frame ``R_V_cl`` (3, 3)."""
    R_true = np.einsum("ij,tkj->tik", as_array(R_V_cl, "R_V_cl", (3, 3)), as_array(R_b_cl, "R_b_cl", (None, 3, 3)))
    return se3.rotation_angles(R_true, as_array(R_V_b_hat, "R_V_b_hat", R_true.shape))


def image_jacobian_inv(theta_s: np.ndarray, R_V_b: np.ndarray, rho) -> np.ndarray:
    """Closed-form inverse of :func:`image_jacobian`, ``blockdiag(R_V_b^T / rho, R_V_b^T T(theta_s))``
    (..., 6, 6); finite even at the Euler singularity (no ``1 / cos beta``).

    Parameters
    ----------
    theta_s : (..., 3) rad
    R_V_b : (..., 3, 3)
    rho : float or (...,) px/m
    """
    theta_s = np.asarray(theta_s, float)
    R = np.asarray(R_V_b, float)
    beta, gamma = theta_s[..., 1], theta_s[..., 2]
    cb, sb, cg, sg = np.cos(beta), np.sin(beta), np.cos(gamma), np.sin(gamma)
    t0, t1, t2 = cg * cb, sg * cb, -sb  # first column of T; the others are (-sg, cg, 0) and (0, 0, 1)
    k = 1.0 / np.asarray(rho, float)
    J = np.zeros(np.broadcast_shapes(theta_s.shape[:-1], R.shape[:-2], np.shape(k)) + (6, 6))
    J[..., :3, :3] = np.swapaxes(R, -1, -2) * k[..., None, None]
    r0, r1, r2 = R[..., 0, :], R[..., 1, :], R[..., 2, :]  # rows of R: the columns of R^T
    J[..., 3:, 3] = r0 * t0[..., None] + r1 * t1[..., None] + r2 * t2[..., None]
    J[..., 3:, 4] = -r0 * sg[..., None] + r1 * cg[..., None]
    J[..., 3:, 5] = r2
    return J


def image_jacobian_cond(beta_s: np.ndarray | float) -> np.ndarray | float:
    """Condition number of ``J_img`` with its position rows divided by ``rho`` (unit-free; the raw
    matrix mixes px/m and 1/rad): singular values ``{1, 1, 1, 1, 1/sqrt(1 + |s_b|), 1/sqrt(1 - |s_b|)}``,
    so ``cond = sqrt((1 + |sin beta|) / (1 - |sin beta|))``, 1 at ``beta = 0``, inf at +-90 deg.

    Parameters
    ----------
    beta_s : float or array, rad.

    Returns
    -------
    float (for a scalar) or array of the same shape.
    """
    if isinstance(beta_s, float) or np.ndim(beta_s) == 0:  # isinstance first: np.ndim costs more than the formula
        s = abs(math.sin(float(beta_s)))
        return math.sqrt((1.0 + s) / (1.0 - s)) if s < 1.0 else math.inf
    s = np.abs(np.sin(np.asarray(beta_s, dtype=float)))
    with np.errstate(divide="ignore"):
        return np.sqrt((1.0 + s) / np.maximum(1.0 - s, 0.0))


def stereo_point_jacobian(rig: StereoRig, T_cl_b: np.ndarray, P_b: np.ndarray) -> np.ndarray:
    """Stacked stereo point Jacobian ``J_x`` (..., 16, 6) of 4 points (method.md §0, eye-to-hand).

    ``s_dot = J_x (v, omega)`` with ``s = (u1l, v1l, ..., u4l, v4l, u1r, ..., v4r)`` [px] and the twist
    of the end-effector: velocity of the points' centroid and angular velocity, base frame. Per camera
    ``c``: ``J = L_c M_c`` with ``L_c`` the eye-to-hand pixel interaction matrix
    (:func:`stereo6d.features.point_interaction_matrix`, true intrinsics and depths) and
    ``M_c = [[R_c_b, [C_c]x R_c_b], [0, R_c_b]]`` moving the twist to the camera frame (``C_c`` the
    centroid in camera c).

    Parameters
    ----------
    rig : StereoRig (the true one for the true Jacobian).
    T_cl_b : (4, 4) pose of the base in the left camera frame.
    P_b : (..., 4, 3) m, marker points in the base frame (a batch of poses allowed).

    Raises
    ------
    DegenerateGeometryError
        A point behind a camera.
    """
    P_b = np.asarray(P_b, float)
    batch = P_b.shape[:-2]
    P_b = P_b.reshape(-1, 4, 3)
    m = P_b.shape[0]
    blocks = []
    for cam, T_c_b in ((rig.left, T_cl_b), (rig.right, rig.T_cr_cl @ T_cl_b)):
        R = T_c_b[:3, :3]
        P_c = P_b @ R.T + T_c_b[:3, 3]
        if np.any(P_c[..., 2] <= MIN_DEPTH):
            raise DegenerateGeometryError("stereo_point_jacobian: a point is behind a camera")
        uv = cam.project(P_c.reshape(-1, 3))
        L = point_interaction_matrix(uv, P_c.reshape(-1)[2::3], cam, eye_to_hand=True).reshape(m, 8, 6)
        C = P_c.mean(axis=1)  # (m, 3)
        M = np.zeros((m, 6, 6))
        M[:, :3, :3] = R
        M[:, 3:, 3:] = R
        M[:, :3, 3:] = np.cross(C[:, :, None], R[None, :, :], axis=1)  # [C]x R, column by column
        blocks.append(L @ M)
    return np.concatenate(blocks, axis=1).reshape(*batch, 16, 6)


def exact_image_jacobian(space: VisualSpace, rig_true: StereoRig, T_cl_b: np.ndarray, P_b: np.ndarray) -> np.ndarray:
    """The true ``dW_s/dt`` per end-effector twist (6, 6) of the ``W_s`` computed by ``space`` (the
    believed rig) from images of the true rig: ``space.measurement_jacobian(uv) @ J_x`` with ``J_x``
    the true :func:`stereo_point_jacobian`. Equals :func:`image_jacobian` when the believed rig is the
    true one; under miscalibration it is the ``J_img`` of ``Q = J_img J_img_hat^-1`` (method.md §2).

    Parameters
    ----------
    space : VisualSpace (nominal rig, frame, rho).
    rig_true : StereoRig, the true rig.
    T_cl_b : (4, 4), true pose of the base in the left camera frame.
    P_b : (4, 3) m, marker points in the base frame (cyclic order).

    Returns
    -------
    (6, 6) [px/m, px/rad; rad/m, rad/rad], twist = (centroid velocity, angular velocity), base frame.
    """
    T_cl_b = as_transform(T_cl_b, "T_cl_b")
    P_b = as_array(P_b, "P_b", (4, 3))
    P_cl = se3.transform_points(T_cl_b, P_b)
    uv_l, uv_r = rig_true.project(P_cl)
    return space.measurement_jacobian(uv_l, uv_r) @ stereo_point_jacobian(rig_true, T_cl_b, P_b)


def convergence_margin(J_img: np.ndarray, J_img_hat_inv: np.ndarray) -> float:
    """Smallest eigenvalue of ``(Q + Q^T)/2`` with ``Q = J_img J_img_hat^-1`` (method.md §2): the
    proportional law ``-lambda J_img_hat^-1 dW`` converges locally when it is positive."""
    Q = np.asarray(J_img, float) @ np.asarray(J_img_hat_inv, float)
    return float(np.linalg.eigvalsh(0.5 * (Q + Q.T))[0])


# ------------------------------------------------------------------------- conditioning study
def sample_marker_poses_in_view(
    rig: StereoRig,
    P_ee: np.ndarray,
    rng: np.random.Generator,
    n: int,
    *,
    depth_range_m: tuple[float, float] = (0.5, 2.0),
    max_tilt_deg: float = 60.0,
) -> np.ndarray:
    """Seeded random marker poses ``T_cl_ee`` (n, 4, 4) with every point inside both images.

    The centroid is uniform in depth over ``depth_range_m`` and in the image-plane box
    ``|x| <= 0.35 z, |y| <= 0.25 z`` of the left camera (draws outside either image rejected); the
    marker faces the camera (its normal against the optical axis) tilted by an angle uniform in
    [0, ``max_tilt_deg``] about a random in-plane axis, and spun uniformly about its normal.

    Parameters
    ----------
    rig : StereoRig (true).
    P_ee : (4, 3) m, marker points (the EE frame's z is the marker normal).
    rng : numpy.random.Generator
    n : int
    """
    P_ee = validate_marker(P_ee)
    c_ee = P_ee.mean(axis=0)
    R_flip = se3.exp_so3([np.pi, 0.0, 0.0])
    out: list[np.ndarray] = []
    count = 0
    while count < n:
        m = 2 * n
        z = rng.uniform(*depth_range_m, m)
        p_cl = np.column_stack([rng.uniform(-0.35, 0.35, m) * z, rng.uniform(-0.25, 0.25, m) * z, z])
        axis = rng.normal(size=(m, 3))
        axis[:, 2] = 0.0
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        tilt = axis * rng.uniform(0.0, math.radians(max_tilt_deg), m)[:, None]
        spin = np.zeros((m, 3))
        spin[:, 2] = rng.uniform(-np.pi, np.pi, m)
        R = np.stack([R_flip @ se3.exp_so3(a) @ se3.exp_so3(b) for a, b in zip(tilt, spin)])
        T = np.tile(np.eye(4), (m, 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = p_cl - R @ c_ee
        P_cl = np.einsum("mij,kj->mki", R, P_ee) + T[:, None, :3, 3]
        ok = np.ones(m, bool)
        for cam, P in ((rig.left, P_cl), (rig.right, P_cl @ rig.T_cr_cl[:3, :3].T + rig.T_cr_cl[:3, 3])):
            ok &= cam.project_visible(P.reshape(-1, 3))[1].reshape(m, 4).all(axis=1)
        out.append(T[ok])
        count += int(ok.sum())
    return np.concatenate(out)[:n]


def conditioning_numbers(rig: StereoRig, T_cl_ee: np.ndarray, P_ee: np.ndarray, frame: VirtualFrame | None = None) -> dict:
    """Unit-free singular values of ``J_img`` and of the stacked 16x6 stereo point Jacobian on the same
    poses (calibrated rig; the base frame is taken as the left camera frame, which changes neither).

    ``J_img`` with ``rho = 1`` (position rows in m); ``J_x`` with its rows divided by ``fx`` (normalized
    image coordinates) and its linear columns multiplied by the centroid depth, so that both map a
    twist ``(v / z, omega)`` to unit-free rates.

    Parameters
    ----------
    rig : StereoRig (true = nominal).
    T_cl_ee : (M, 4, 4) marker poses in the left camera.
    P_ee : (4, 3) m.
    frame : VirtualFrame, optional.

    Returns
    -------
    dict with ``theta_s`` (M, 3) rad, ``sv_img`` (M, 6), ``sv_stacked`` (M, 6) (descending),
    ``cond_img`` (M,), ``cond_stacked`` (M,), ``depth_m`` (M,).
    """
    frame = VirtualFrame() if frame is None else frame
    T_cl_ee = np.asarray(T_cl_ee, float)
    R_ee_m = visual_orientation(P_ee)
    theta = euler_zyx(frame.R_V_cl @ T_cl_ee[:, :3, :3] @ R_ee_m)
    sv_img = np.linalg.svd(image_jacobian(theta, frame.R_V_cl, 1.0), compute_uv=False)
    P_cl = np.einsum("mij,kj->mki", T_cl_ee[:, :3, :3], P_ee) + T_cl_ee[:, None, :3, 3]
    J_x = stereo_point_jacobian(rig, np.eye(4), P_cl) / rig.left.fx
    depth = P_cl.mean(axis=1)[:, 2]
    J_x[:, :, :3] *= depth[:, None, None]
    sv_x = np.linalg.svd(J_x, compute_uv=False)
    return {"theta_s": theta, "sv_img": sv_img, "sv_stacked": sv_x, "cond_img": sv_img[:, 0] / sv_img[:, -1],
            "cond_stacked": sv_x[:, 0] / sv_x[:, -1], "depth_m": depth}


__all__ = [
    "VirtualFrame",
    "VisualMeasurement",
    "VisualSpace",
    "conditioning_numbers",
    "convergence_margin",
    "default_rho",
    "euler_rate_matrix",
    "euler_rate_matrix_inv",
    "euler_zyx",
    "exact_image_jacobian",
    "image_jacobian",
    "image_jacobian_cond",
    "image_jacobian_inv",
    "marker_points_frame",
    "pose_of_visual_pose",
    "SpaceBatch",
    "visual_error",
    "visual_orientations",
    "rig_orientation_errors",
    "rig_orientation_from_marker",
    "sample_marker_poses_in_view",
    "stereo_point_jacobian",
    "validate_marker",
    "visual_orientation",
    "visual_points",
    "visual_pose",
    "visual_pose_pixels",
]
