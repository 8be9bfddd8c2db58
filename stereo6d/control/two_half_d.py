"""2 1/2-D visual servoing (Malis, Chaumette & Boudet, "2 1/2 D visual servoing", IEEE T-RA 15(2),
1999) for the stereo eye-to-hand rig.

Task error (6,)::

    e = (x - x*, y - y*, ln(Z / Z*), theta u)

* ``(x, y)``: normalised image coordinates of a reference point in the LEFT image with the nominal
  intrinsics (``x = (u - c_u) / f_u``). The reference point is the intersection of the image
  diagonals of the marker quadrilateral (points 0-2 and 1-3): a projection maps the intersection of
  two lines to the intersection of their images, so it is exactly the image of the marker's centre
  without a marker model; like the paper's, it is an image feature.
* ``ln(Z / Z*)``: the log ratio of the reference point's depth in the left camera to its depth at
  the goal.
* ``theta u``: the rotation vector of ``R_e = R* R^T``, the rotation that takes the marker's current
  orientation to the desired one, expressed in the left camera frame.

How the second camera enters: in the paper ``Z / Z*`` and the rotation come from the homography
between the current and the desired image of the planar target. Here both come from triangulation
with the NOMINAL rig: ``Z`` and ``Z*`` from the reference point triangulated in both images,
``R_e`` from the rigid alignment (Kabsch, :func:`stereo6d.control.pbvs.rigid_align_batch`) of the
currently triangulated marker points onto those triangulated at the goal, which needs no marker
model (the goal is taught by showing). Calibration errors distort both the same way at the goal, so
they cancel at convergence.

Interaction matrix, for the marker's twist ``xi = (v, w)`` about the left camera's origin in its
frame (``dP/dt = w x P + v``; the paper's eye-in-hand matrices with the relative motion's sign
flipped)::

    d/dt (x, y, ln Z) = L_v v + L_vw w,   L_v  = (1/Z) [[1, 0, -x], [0, 1, -y], [0, 0, 1]]
                                          L_vw = [[-x y, 1 + x^2, -y], [-(1 + y^2), x y, x], [y, -x, 0]]
    d/dt (theta u)    = L_w w,            L_w  = -(I + theta/2 [u]x + (1 - sinc(theta) / sinc^2(theta/2)) [u]x^2)

The matrix is block upper-triangular, ``L_v`` is invertible for ``Z > 0`` and ``L_w`` for
``theta < 2 pi``: no singularity inside the task space (the paper's point). The law makes every
component decay at the rate ``lambda``, using ``L_w theta u = -theta u``::

    w = lambda theta u,   v = L_v^-1 (-lambda e_xyz - L_vw w),   L_v^-1 = Z [[1, 0, x], [0, 1, y], [0, 0, 1]]

so the rotation follows the geodesic and the reference point a straight image line. The command is
``u = M_l^-1 xi`` (centroid velocity and angular velocity in the base frame, ``CommandKind.EE_TWIST``;
:func:`stereo6d.control.partitioned.twist_map_inv`, the centroid triangulated, the assumed rig
orientation).

Logged per step: ``log_depth_ratio``, ``est_rotation_error_deg`` (``theta``, estimated; the runner's
``rotation_error_deg`` is the true one); no ``cond``: nothing is inverted numerically.

The maths runs on a leading batch axis and returns masks where a trial's geometry is degenerate
(:func:`measure_batch`, :func:`two_half_d_commands`): the controller :class:`TwoHalfDStereo` runs it
on a batch of one and raises :class:`~stereo6d.errors.DegenerateGeometryError` where the mask is
False; :class:`stereo6d.batch.TwoHalfDBatch` runs it on the trials of a Monte Carlo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.control.partitioned import twist_map_inv
from stereo6d.control.pbvs import non_collinear, rigid_align_batch
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.linalg import cross3, matvec
from stereo6d.plants import CommandKind, JointState, Observation, require_visible_pixels
from stereo6d.runner import ControlOutput
from stereo6d.stereo import RigBatch, StereoRig


def diagonal_intersection_batch(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The intersections (..., 2) px of the diagonals 0-2 and 1-3 of image quadrilaterals (..., 4, 2)
    px (homogeneous lines: ``l = p0 x p2``, ``m = p1 x p3``, point ``l x m``), and whether each is
    defined (...,) bool: False (and NaN) where the diagonals are parallel or a pixel is not measured."""
    uv = np.asarray(uv, float)
    h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    p = cross3(cross3(h[..., 0, :], h[..., 2, :]), cross3(h[..., 1, :], h[..., 3, :]))
    scale = np.max(np.abs(p[..., :2]), axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = np.abs(p[..., 2]) > 1e-12 * np.maximum(scale, 1.0)
        return np.where(ok[..., None], p[..., :2] / p[..., 2:3], np.nan), ok


def measure_batch(rigs: RigBatch, index: np.ndarray, uv_l: np.ndarray, uv_r: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 2 1/2-D measurements of n stereo image pairs with the nominal rigs ``rigs`` (rows ``index``):
    the reference point's normalised left coordinates ``xy`` (n, 2) and depth ``Z`` (n,) [m] in the
    left camera, the triangulated marker points ``P_cl`` (n, 4, 3) [m] (left camera frame), and
    whether the pair is measured (n,) bool: False where a pixel is not measured, the diagonals are
    parallel, a point does not triangulate (:meth:`stereo6d.stereo.RigBatch.triangulate`) or the
    reference point is not in front of the camera.

    Parameters
    ----------
    rigs : RigBatch
    index : (n,) int
    uv_l, uv_r : (n, 4, 2) px
        The marker points in the left and right images, in cyclic order.
    """
    ref_l, ok_l = diagonal_intersection_batch(uv_l)
    ref_r, ok_r = diagonal_intersection_batch(uv_r)
    # the reference point triangulated with the marker points (the same arithmetic per point)
    P, ok = rigs.triangulate(np.concatenate([uv_l, ref_l[:, None]], axis=1), np.concatenate([uv_r, ref_r[:, None]], axis=1), index)
    Z = P[:, 4, 2]
    with np.errstate(invalid="ignore"):
        ok &= ok_l & ok_r & (Z > 0)
    f = rigs.intrinsics[index]
    xy = np.stack([(ref_l[:, 0] - f[:, 2]) / f[:, 0], (ref_l[:, 1] - f[:, 3]) / f[:, 1]], axis=-1)
    return xy, Z, P[:, :4], ok


def two_half_d_commands(xy: np.ndarray, Z: np.ndarray, P_cl: np.ndarray, ok: np.ndarray,
                        goal: tuple[np.ndarray, np.ndarray, np.ndarray], gain: np.ndarray, R_b_cl: np.ndarray
                        ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """The 2 1/2-D step of n trials (module docstring): the command ``u = M_l^-1 xi`` (n, 6), the log
    columns (``log_depth_ratio``, ``est_rotation_error_deg``, each (n,)), and whether the
    command is defined (n,) bool: ``ok`` and 3 or more non-collinear marker points (the Kabsch
    rotation unique); the rows where it is not hold finite values of no meaning.

    Parameters
    ----------
    xy, Z, P_cl, ok : (n, 2), (n,) m, (n, 4, 3) m, (n,) bool
        The measurements of :func:`measure_batch`.
    goal : ((n, 2), (n,) m, (n, 4, 3) m)
        ``xy*``, ``Z*`` and ``P_cl*``, measured alike in the desired images.
    gain : (n,) 1/s
        ``lambda``.
    R_b_cl : (n, 3, 3)
        The assumed left-camera orientation in the base frame.
    """
    xy_d, Z_d, P_cl_d = goal
    # the trials without a measurement compute on the goal's (finite, discarded)
    xy = np.where(ok[:, None], xy, xy_d)
    Z = np.where(ok, Z, Z_d)
    P_cl = np.where(ok[:, None, None], P_cl, P_cl_d)
    ok = ok & non_collinear(P_cl)
    R_e = rigid_align_batch(P_cl, P_cl_d)[:, :3, :3]  # maps the current points onto the desired: R* R^T
    theta_u = se3.log_so3(R_e)
    e = np.concatenate([xy - xy_d, np.log(Z / Z_d)[:, None], theta_u], axis=1)
    xi = two_half_d_twist(e, xy, Z, gain[:, None])
    u = matvec(twist_map_inv(np.swapaxes(R_b_cl, -1, -2), P_cl.mean(axis=1)), xi)
    log = {"log_depth_ratio": e[:, 2],
           "est_rotation_error_deg": np.degrees(np.linalg.norm(theta_u, axis=1))}
    return u, log, ok


def rotation_rate_matrix(theta_u: np.ndarray) -> np.ndarray:
    """``L_w`` (..., 3, 3) with ``d(theta u)/dt = L_w w`` for ``R_e = R* R^T`` while the marker turns
    with ``w`` (its orientation ``R <- exp(w dt) R``), ``theta u`` (..., 3) [rad] (module docstring).
    """
    tu = np.asarray(theta_u, float)
    theta = np.linalg.norm(tu, axis=-1)
    S = se3.skew(tu)
    half = 0.5 * theta
    # 1 - sinc(theta)/sinc^2(theta/2) = (1 - (theta/2) cot(theta/2)) / theta^2 per [theta u]x^2;
    # its limit at 0 is 1/12
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(theta > 1e-6, (1.0 - half / np.tan(np.where(theta > 1e-6, half, 1.0))) / np.where(theta > 1e-6, theta**2, 1.0),
                     1.0 / 12.0)
    return -(np.eye(3) + 0.5 * S + c[..., None, None] * (S @ S))


def interaction_matrix(xy: np.ndarray, Z: np.ndarray, theta_u: np.ndarray) -> np.ndarray:
    """The 2 1/2-D interaction matrix (..., 6, 6) (module docstring), eye-to-hand.

    Parameters
    ----------
    xy : (..., 2)
        Normalised coordinates of the reference point.
    Z : (...) m
        Its depth (> 0).
    theta_u : (..., 3) rad
    """
    xy, Z = np.asarray(xy, float), np.asarray(Z, float)
    x, y = xy[..., 0], xy[..., 1]
    o, z = np.ones_like(x), np.zeros_like(x)
    L = np.zeros(x.shape + (6, 6))
    L[..., :3, :3] = np.stack([np.stack([o, z, -x], -1), np.stack([z, o, -y], -1), np.stack([z, z, o], -1)], -2) / Z[..., None, None]
    L[..., :3, 3:] = np.stack([np.stack([-x * y, 1 + x * x, -y], -1), np.stack([-(1 + y * y), x * y, x], -1),
                               np.stack([y, -x, z], -1)], -2)
    L[..., 3:, 3:] = rotation_rate_matrix(theta_u)
    return L


def two_half_d_twist(e: np.ndarray, xy: np.ndarray, Z: np.ndarray, gain: float) -> np.ndarray:
    """The 2 1/2-D law ``xi = (v, w)`` (..., 6) [m/s, rad/s] (module docstring).

    Parameters
    ----------
    e : (..., 6)
        ``(x - x*, y - y*, ln(Z/Z*), theta u)``.
    xy : (..., 2)
    Z : (...) m
    gain : float or (..., 1) array, 1/s
    """
    e, xy, Z = np.asarray(e, float), np.asarray(xy, float), np.asarray(Z, float)
    x, y = xy[..., 0], xy[..., 1]
    w = gain * e[..., 3:]
    L = interaction_matrix(xy, Z, e[..., 3:])
    r = -gain * e[..., :3] - np.einsum("...ij,...j->...i", L[..., :3, 3:], w)
    v = Z[..., None] * np.stack([r[..., 0] + x * r[..., 2], r[..., 1] + y * r[..., 2], r[..., 2]], -1)
    return np.concatenate([v, w], axis=-1)


@dataclass(frozen=True)
class TwoHalfDStereo:
    """2 1/2-D visual servoing, stereo eye-to-hand, as a controller (stateless).

    Attributes
    ----------
    nominal_rig : StereoRig
        The rig the controller believes (intrinsics for ``(x, y)``, triangulation).
    T_b_cl_nominal : (4, 4)
        Assumed left-camera pose in the base frame (only its rotation is used).
    uv_desired_l, uv_desired_r : (4, 2) px
        The desired features (teach by showing), marker points in cyclic order.
    gain : float, 1/s
        ``lambda``.
    """

    nominal_rig: StereoRig
    T_b_cl_nominal: np.ndarray
    uv_desired_l: np.ndarray
    uv_desired_r: np.ndarray
    gain: float = 1.0
    command_kind: CommandKind = field(default=CommandKind.EE_TWIST, init=False)
    _rigs: RigBatch = field(init=False, repr=False)
    _goal: tuple = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ConfigError(f"gain: expected a positive number [1/s], got {self.gain}")
        object.__setattr__(self, "T_b_cl_nominal", as_transform(self.T_b_cl_nominal, "T_b_cl_nominal"))
        object.__setattr__(self, "_rigs", RigBatch([self.nominal_rig]))
        uv_l = as_array(self.uv_desired_l, "uv_desired_l", (4, 2))
        uv_r = as_array(self.uv_desired_r, "uv_desired_r", (4, 2))
        object.__setattr__(self, "_goal", self._measure(uv_l, uv_r)[:3])

    def measure(self, uv_l: np.ndarray, uv_r: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """``(xy (2,), Z [m], P_cl (4, 3) m)`` of a stereo image pair (4, 2) px each: the reference
        point's normalised left coordinates and depth, and the triangulated marker points (nominal
        rig; :func:`measure_batch`).

        Raises
        ------
        DegenerateGeometryError
            A pixel not measured, parallel diagonals, a point that does not triangulate or a
            reference point not in front of the camera.
        """
        xy, Z, P_cl, _ = self._measure(uv_l, uv_r)
        return xy[0], float(Z[0]), P_cl[0]

    def _measure(self, uv_l: np.ndarray, uv_r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:func:`measure_batch` of one pair (a batch of one), raising where it is not measured."""
        xy, Z, P_cl, ok = measure_batch(self._rigs, np.zeros(1, int), np.asarray(uv_l, float)[None], np.asarray(uv_r, float)[None])
        if not ok[0]:
            raise DegenerateGeometryError("2.5d: the marker is not measured (a pixel not measured, parallel diagonals, a point "
                                          "that does not triangulate or a reference point not in front of the camera)")
        return xy, Z, P_cl, ok

    def initial_state(self, obs: Observation, joints: JointState | None) -> None:
        """2 1/2-D keeps no state."""
        return

    def step(self, state: None, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One control step (module docstring; :func:`two_half_d_commands` on a batch of one).

        Returns
        -------
        ControlOutput
            ``command`` (6,): centroid velocity and angular velocity, base frame [m/s, rad/s]; log
            ``log_depth_ratio``, ``est_rotation_error_deg``.

        Raises
        ------
        DegenerateGeometryError
            The pair is not measured (:meth:`measure`) or the triangulated points are collinear.
        """
        uv_l = require_visible_pixels(obs.views[0], "views[0]")
        uv_r = require_visible_pixels(obs.views[1], "views[1]")
        u, log, ok = two_half_d_commands(*self._measure(uv_l, uv_r), self._goal, np.array([self.gain]),
                                         self.T_b_cl_nominal[None, :3, :3])
        if not ok[0]:
            raise DegenerateGeometryError("2.5d: the triangulated marker points are collinear")
        return ControlOutput(u[0], None, {key: float(value[0]) for key, value in log.items()})


__all__ = [
    "TwoHalfDStereo",
    "diagonal_intersection_batch",
    "interaction_matrix",
    "measure_batch",
    "rotation_rate_matrix",
    "two_half_d_commands",
    "two_half_d_twist",
]
