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
``R_e`` from the rigid alignment (Kabsch, :func:`stereo6d.control.pbvs.rigid_align`) of the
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

Logged per step: ``cond`` (NaN: nothing is inverted numerically), ``log_depth_ratio``,
``rotation_error_deg`` (``theta``, estimated).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.control.partitioned import twist_map_inv
from stereo6d.control.pbvs import rigid_align
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.plants import CommandKind, JointState, Observation, require_visible_pixels
from stereo6d.runner import ControlOutput
from stereo6d.stereo import StereoRig


def diagonal_intersection(uv: np.ndarray) -> np.ndarray:
    """The intersection (..., 2) px of the diagonals 0-2 and 1-3 of image quadrilaterals (..., 4, 2)
    (homogeneous lines: ``l = p0 x p2``, ``m = p1 x p3``, point ``l x m``).

    Raises
    ------
    DegenerateGeometryError
        Parallel diagonals (a degenerate quadrilateral).
    """
    uv = np.asarray(uv, float)
    if uv.shape[-2:] != (4, 2):
        raise DegenerateGeometryError(f"diagonal_intersection: expected (..., 4, 2) pixels, got {uv.shape}")
    h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    p = np.cross(np.cross(h[..., 0, :], h[..., 2, :]), np.cross(h[..., 1, :], h[..., 3, :]))
    scale = np.max(np.abs(p[..., :2]), axis=-1)
    if np.any(np.abs(p[..., 2]) <= 1e-12 * np.maximum(scale, 1.0)):
        raise DegenerateGeometryError("diagonal_intersection: the diagonals are parallel")
    return p[..., :2] / p[..., 2:3]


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
    gain : float, 1/s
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
    _goal: tuple = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ConfigError(f"gain: expected a positive number [1/s], got {self.gain}")
        object.__setattr__(self, "T_b_cl_nominal", as_transform(self.T_b_cl_nominal, "T_b_cl_nominal"))
        uv_l = as_array(self.uv_desired_l, "uv_desired_l", (4, 2))
        uv_r = as_array(self.uv_desired_r, "uv_desired_r", (4, 2))
        object.__setattr__(self, "_goal", self.measure(uv_l, uv_r))

    def measure(self, uv_l: np.ndarray, uv_r: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """``(xy (2,), Z [m], P_cl (4, 3) m)`` of a stereo image pair: the reference point's
        normalised left coordinates and depth, and the triangulated marker points (nominal rig).

        Raises
        ------
        DegenerateGeometryError
            Parallel diagonals, a non-positive disparity or depth.
        """
        ref_l, ref_r = diagonal_intersection(uv_l), diagonal_intersection(uv_r)
        P_ref = self.nominal_rig.triangulate(ref_l[None], ref_r[None])[0]
        if not P_ref[2] > 0:
            raise DegenerateGeometryError(f"2.5d: the reference point is not in front of the camera (Z = {P_ref[2]:.3g} m)")
        cam = self.nominal_rig.left
        xy = np.array([(ref_l[0] - cam.cx) / cam.fx, (ref_l[1] - cam.cy) / cam.fy])
        return xy, float(P_ref[2]), self.nominal_rig.triangulate(uv_l, uv_r)

    def initial_state(self, obs: Observation, joints: JointState | None) -> None:
        """2 1/2-D keeps no state."""
        return

    def step(self, state: None, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One control step (module docstring).

        Returns
        -------
        ControlOutput
            ``command`` (6,): centroid velocity and angular velocity, base frame [m/s, rad/s]; log
            ``cond`` (NaN), ``log_depth_ratio``, ``rotation_error_deg``.
        """
        uv_l = require_visible_pixels(obs.views[0], "views[0]")
        uv_r = require_visible_pixels(obs.views[1], "views[1]")
        xy, Z, P_cl = self.measure(uv_l, uv_r)
        xy_d, Z_d, P_cl_d = self._goal
        R_e = rigid_align(P_cl, P_cl_d)[:3, :3]  # maps the current points onto the desired: R* R^T
        theta_u = se3.log_so3(R_e)
        e = np.concatenate([xy - xy_d, [math.log(Z / Z_d)], theta_u])
        xi = two_half_d_twist(e, xy, np.asarray(Z), self.gain)
        u = twist_map_inv(self.T_b_cl_nominal[:3, :3].T, P_cl.mean(axis=0)) @ xi
        return ControlOutput(u, None, {"cond": float("nan"), "log_depth_ratio": float(e[2]),
                                       "rotation_error_deg": math.degrees(float(np.linalg.norm(theta_u)))})


def make_controller(trial_set, trial, plant, options: Mapping[str, Any]) -> TwoHalfDStereo:
    """Factory of the ``"2.5d"`` method (:data:`stereo6d.trials.METHODS`): stereo eye-to-hand only
    (the depth ratio and the rotation come from triangulation), the trial set's nominal rig and
    assumed ``T_b_cl``, goal taught by showing, ``lambda = controller.gain``; no options.

    Raises
    ------
    ConfigError
        Not an eye-to-hand stereo set, or a marker of other than 4 points.
    """
    from stereo6d.trials import Setup

    if trial_set.setup is not Setup.EYE_TO_HAND_STEREO:
        raise ConfigError(f"setup: the 2.5d method needs 'eye_to_hand_stereo', found {trial_set.setup.value!r}")
    if trial_set.points.shape[0] != 4:
        raise ConfigError(f"marker_points: the 2.5d method needs 4 points (a quadrilateral), found {trial_set.points.shape[0]}")
    desired = plant.features_at(trial.T_desired)
    return TwoHalfDStereo(trial_set.nominal_rig, trial_set.T_b_cl_nominal, desired.views[0].uv, desired.views[1].uv,
                          gain=trial_set.controller.gain)


__all__ = [
    "TwoHalfDStereo",
    "diagonal_intersection",
    "interaction_matrix",
    "make_controller",
    "rotation_rate_matrix",
    "two_half_d_twist",
]
