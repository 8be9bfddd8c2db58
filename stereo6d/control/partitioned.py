"""XY/Z-partitioned IBVS (Corke & Hutchinson, "A new partitioned approach to image-based visual
servo control", IEEE T-RA 17(4), 2001): the translation along and the rotation about the optical
axis are driven by two image features of their own, the other four degrees of freedom by the point
features through the reduced interaction matrix.

Features of the reference view (pixels ``s = (u_1, v_1, ..., u_N, v_N)``, N >= 3, a polygon in
cyclic order)::

    theta_z = atan2(v_j - v_i, u_j - u_i)      orientation of the segment from point i to point j [rad]
    sigma   = sqrt(|A|),  A = 1/2 sum_k (u_k v_{k+1} - u_{k+1} v_k)   (shoelace area, px^2)  [px]

``(i, j)`` is the pair farthest apart in the desired image (the longest segment: the paper's advice
for conditioning; a diagonal of a square marker). Their rows of the interaction matrix follow from
the point rows ``L_k`` (2 x 6) by the chain rule::

    d theta_z = (du dv' - dv du') / |d|^2,   d = s_j - s_i, d' = L_j - L_i (rows)
    d ln sigma = dA / (2 A),   dA/du_k = (v_{k+1} - v_{k-1}) / 2,  dA/dv_k = (u_{k-1} - u_{k+1}) / 2

The law, with the twist ``xi = (v, w)`` of the reference camera's coordinates split into
``xi_z = (v_z, w_z)`` and ``xi_xy = (v_x, v_y, w_x, w_y)`` and the point Jacobian's columns
``J = [J_xy | J_z]`` alike::

    w_z   = -lambda wrap(theta_z - theta_z*) / a_theta,   a_theta = d theta_z / d w_z
    v_z   = -lambda ln(sigma / sigma*) / a_sigma,          a_sigma = d ln sigma / d v_z
    xi_xy = J_xy^+ (-lambda (s - s*) - J_z xi_z)            (paper Eq. 9: the z motion's image flow removed)

The paper sets the gains ``gamma_wz``, ``gamma_Tz`` of ``w_z = gamma_wz (theta_z* - theta_z)``,
``T_z = gamma_Tz ln(sigma*/sigma)`` by hand; here they are ``lambda`` over the features' own
sensitivity (``|a_theta| = 1`` for ``fx = fy``, ``|a_sigma| ~ 1/Z``) so that both decay at the
rate ``lambda`` of the point features, and their signs come from the sensitivities, which also
covers the eye-to-hand sign. The angle error is wrapped to [-pi, pi), the paper's interval, by
:func:`stereo6d.conventions.angle_error`: on the pi rotation about the optical axis the scheme
turns instead of retreating, and always the same way (the half turn's error is ``-pi`` on every
machine, not the sign rounding leaves). The paper's repulsive
potential that keeps features in view is not part of this law (a feature that leaves the image is
reported by the runner).

Monocular eye-in-hand: ``xi`` is the camera twist (the command, ``CommandKind.CAMERA_TWIST``) and
``J = L``. Stereo eye-to-hand (how the second camera enters): ``theta_z`` and ``sigma`` are measured
in the LEFT image, and ``xi`` is the marker's twist about the left camera's origin in its frame, so
``(v_z, w_z)`` are along and about the left optical axis; both cameras' point rows are stacked in
``J = J_x M_l^-1`` (16 x 6), ``J_x = [L_l M_l; L_r M_r]`` of :mod:`stereo6d.control.ibvs` (the
right rows are ``L_r Ad(T_cr_cl)``), and the command is ``u = M_l^-1 xi`` (centroid velocity and
angular velocity, base frame, ``CommandKind.EE_TWIST``). Depths, the interaction variant
(current/desired/mean), the solver and the nominal rig are those of the wrapped
:class:`~stereo6d.control.ibvs.IBVS`.

Logged per step: ``cond`` (of ``J_xy``), ``depth_mean_m``, ``theta_z_error_rad``,
``log_sigma_ratio``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array
from stereo6d.conventions import angle_error
from stereo6d.control.ibvs import IBVS, Solver, ibvs_velocity_batch
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.linalg import matvec
from stereo6d.plants import CommandKind, JointState, Observation, require_visible_pixels
from stereo6d.runner import ControlOutput

#: Columns of a twist ``(vx, vy, vz, wx, wy, wz)`` in the xy partition and the z partition.
XY_COLUMNS = (0, 1, 3, 4)
Z_COLUMNS = (2, 5)

#: Sensitivities ``|a_theta|`` [rad/rad] and ``|a_sigma|`` [1/m] below this are degenerate (the
#: segment or the polygon seen edge-on).
MIN_SENSITIVITY = 1e-9


def segment_angle(uv: np.ndarray, pair: tuple[int, int]) -> np.ndarray:
    """``theta_z`` (...) [rad]: the orientation of the image segment from point ``pair[0]`` to point
    ``pair[1]``, ``atan2(dv, du)`` (image axes: u right, v down).

    Parameters
    ----------
    uv : (..., N, 2) px
    pair : (i, j)
    """
    uv = np.asarray(uv, float)
    d = uv[..., pair[1], :] - uv[..., pair[0], :]
    return np.arctan2(d[..., 1], d[..., 0])


def segment_angle_jacobian(uv: np.ndarray, L: np.ndarray, pair: tuple[int, int]) -> np.ndarray:
    """Row ``d theta_z / d xi`` (..., 6) from the point rows ``L`` (..., 2N, 6) of the same view
    (rows ``u_1, v_1, ...``; any twist coordinates ``xi``).

    Raises
    ------
    DegenerateGeometryError
        The two points coincide.
    """
    uv, L = np.asarray(uv, float), np.asarray(L, float)
    i, j = pair
    d = uv[..., j, :] - uv[..., i, :]
    dd = L[..., 2 * j : 2 * j + 2, :] - L[..., 2 * i : 2 * i + 2, :]
    n2 = np.sum(d * d, axis=-1)
    if np.any(n2 <= 0):
        raise DegenerateGeometryError(f"segment_angle_jacobian: points {i} and {j} coincide in the image")
    return (d[..., 0, None] * dd[..., 1, :] - d[..., 1, None] * dd[..., 0, :]) / n2[..., None]


def polygon_area(uv: np.ndarray) -> np.ndarray:
    """Signed area ``A`` (...) [px^2] of the image polygon through the points in order (shoelace;
    positive when the points turn from +u towards +v).

    Parameters
    ----------
    uv : (..., N, 2) px
    """
    uv = np.asarray(uv, float)
    nxt = np.roll(uv, -1, axis=-2)
    return 0.5 * np.sum(uv[..., 0] * nxt[..., 1] - nxt[..., 0] * uv[..., 1], axis=-1)


def log_sigma_jacobian(uv: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Row ``d ln sigma / d xi = dA / (2 A)`` (..., 6), ``sigma = sqrt(|A|)``, from the point rows
    ``L`` (..., 2N, 6) of the same view.

    Raises
    ------
    DegenerateGeometryError
        The polygon has zero area.
    """
    uv, L = np.asarray(uv, float), np.asarray(L, float)
    A = polygon_area(uv)
    if np.any(A == 0):
        raise DegenerateGeometryError("log_sigma_jacobian: the image polygon has zero area")
    prv, nxt = np.roll(uv, 1, axis=-2), np.roll(uv, -1, axis=-2)
    grad = 0.5 * np.stack([nxt[..., 1] - prv[..., 1], prv[..., 0] - nxt[..., 0]], axis=-1)  # (..., N, 2)
    dA = np.einsum("...k,...kj->...j", grad.reshape(*grad.shape[:-2], -1), L)
    return dA / (2.0 * A[..., None])


def partitioned_twist(
    J: np.ndarray,
    e: np.ndarray,
    uv_ref: np.ndarray,
    pair: tuple[int, int],
    theta_desired: np.ndarray,
    log_sigma_desired: np.ndarray,
    gain: np.ndarray,
    solver: Solver = Solver.PSEUDO_INVERSE,
    damping: np.ndarray | float = 0.0,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """The partitioned law (module docstring) of n trials, in the twist coordinates ``xi`` of ``J``
    (one trial is a leading axis of 1).

    Parameters
    ----------
    J : (n, M, 6)
        Stacked point interaction matrices [px/m, px/rad], columns ``(vx, vy, vz, wx, wy, wz)`` of the
        reference camera; the first ``2N`` rows are the reference view's.
    e : (n, M) px
        Point feature errors ``s - s*``.
    uv_ref : (n, N, 2) px
        The reference view's pixels (the polygon, in cyclic order).
    pair : (i, j)
        The segment of ``theta_z``.
    theta_desired, log_sigma_desired : (n,)
        ``theta_z*`` [rad] and ``ln sigma*``.
    gain : (n,) 1/s
    solver, damping : Solver, (n,) or float
        How ``J_xy`` is inverted (:func:`stereo6d.control.ibvs.ibvs_velocity_batch`).

    Returns
    -------
    xi : (n, 6)
        Twists [m/s, rad/s] (zero where not ``ok``).
    cond : (n,)
        Condition numbers of ``J_xy`` (M x 4).
    log : dict
        ``theta_z_error_rad`` ``angle_error(theta_z - theta_z*)`` and ``log_sigma_ratio`` ``ln(sigma/sigma*)``, (n,).
    ok : (n,) bool
        False where the law is undefined: a zero-area polygon, the segment's points coinciding, or
        ``|a_theta|`` or ``|a_sigma|`` below :data:`MIN_SENSITIVITY` (the single-trial controller
        raises :class:`~stereo6d.errors.DegenerateGeometryError` there).
    """
    n_points = uv_ref.shape[-2]
    gain = np.asarray(gain, float)
    A = polygon_area(uv_ref)
    d = uv_ref[:, pair[1]] - uv_ref[:, pair[0]]
    with np.errstate(divide="ignore", invalid="ignore"):
        log_sigma_ratio = 0.5 * np.log(np.abs(A)) - log_sigma_desired
    ok = np.isfinite(log_sigma_ratio) & (np.sum(d * d, axis=-1) > 0)
    theta_error = angle_error(segment_angle(uv_ref, pair) - theta_desired)
    # the degenerate trials' rows are computed on a regular polygon (no two points coincide; their
    # results are discarded)
    k = 2.0 * np.pi * np.arange(n_points) / n_points
    uv_safe = np.where(ok[:, None, None], uv_ref, np.stack([np.cos(k), np.sin(k)], axis=-1))
    L_ref = J[:, : 2 * n_points]
    J_theta, J_log_sigma = segment_angle_jacobian(uv_safe, L_ref, pair), log_sigma_jacobian(uv_safe, L_ref)
    a_theta, a_sigma = J_theta[:, 5], J_log_sigma[:, 2]
    ok &= (np.abs(a_theta) >= MIN_SENSITIVITY) & (np.abs(a_sigma) >= MIN_SENSITIVITY)
    xi_z = np.zeros((len(J), 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        xi_z[:, 0] = np.where(ok, -gain * log_sigma_ratio / a_sigma, 0.0)
        xi_z[:, 1] = np.where(ok, -gain * theta_error / a_theta, 0.0)
    # ibvs_velocity_batch gives -gain J_xy^+ r; r = e + J_z xi_z / gain makes it J_xy^+ (-gain e - J_z xi_z)
    r = e + matvec(J[:, :, list(Z_COLUMNS)], xi_z) / gain[:, None]
    xi_xy, cond = ibvs_velocity_batch(J[:, :, list(XY_COLUMNS)], np.where(ok[:, None], r, 0.0), gain, solver,
                                      np.broadcast_to(np.asarray(damping, float), gain.shape))
    xi = np.zeros((len(J), 6))
    xi[:, list(XY_COLUMNS)] = xi_xy
    xi[:, list(Z_COLUMNS)] = xi_z
    return xi, cond, {"theta_z_error_rad": theta_error, "log_sigma_ratio": log_sigma_ratio}, ok


def stereo_partitioned_commands(J_x, e, uv_ref, pair, theta_desired, log_sigma_desired, gain, solver, damping,
                                R_c_b: np.ndarray, c_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """The stereo eye-to-hand form of :func:`partitioned_twist` (module docstring) for n trials: the
    law in the left camera's twist ``xi`` of ``J = J_x M_l^-1``, then the command ``u = M_l^-1 xi``.

    Parameters
    ----------
    J_x : (n, M, 6)
        Stacked ``[L_l M_l; L_r M_r]`` (:func:`stereo6d.control.ibvs.stereo_interaction_matrix`).
    e, uv_ref, pair, theta_desired, log_sigma_desired, gain, solver, damping
        As :func:`partitioned_twist`.
    R_c_b : (n, 3, 3)
        The assumed orientation of the base frame in the left camera.
    c_c : (n, 3) m
        The control point (the marker centroid) in the left camera.

    Returns
    -------
    u : (n, 6)
        Centroid velocity and angular velocity, base frame [m/s, rad/s].
    cond, log, ok
        As :func:`partitioned_twist`.
    """
    M_inv = twist_map_inv(R_c_b, c_c)
    xi, cond, log, ok = partitioned_twist(np.matmul(J_x, M_inv), e, uv_ref, pair, theta_desired, log_sigma_desired, gain,
                                          solver, damping)
    return matvec(M_inv, xi), cond, log, ok


def twist_map_inv(R_c_b: np.ndarray, c_c: np.ndarray) -> np.ndarray:
    """``M^-1`` (..., 6, 6) of :func:`stereo6d.control.ibvs.stereo_twist_map` in closed form, over
    leading batch axes: the body twist about the camera origin (camera frame) to the end-effector
    command (centroid velocity and angular velocity, base frame), ``[[R^T, -R^T [c]x], [0, R^T]]``.

    Parameters
    ----------
    R_c_b : (..., 3, 3)
    c_c : (..., 3) m
        The control point in the camera frame.
    """
    R_b_c = np.swapaxes(np.asarray(R_c_b, float), -1, -2)
    c_c = np.asarray(c_c, float)
    M_inv = np.zeros(np.broadcast_shapes(R_b_c.shape[:-2], c_c.shape[:-1]) + (6, 6))
    M_inv[..., :3, :3] = R_b_c
    M_inv[..., :3, 3:] = -R_b_c @ se3.skew(c_c)
    M_inv[..., 3:, 3:] = R_b_c
    return M_inv


def longest_pair(uv: np.ndarray) -> tuple[int, int]:
    """The pair ``(i, j)``, ``i < j``, of points farthest apart in an image (N, 2) px."""
    uv = as_array(uv, "uv", (None, 2))
    d = np.linalg.norm(uv[:, None, :] - uv[None, :, :], axis=-1)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    return (int(min(i, j)), int(max(i, j)))


@dataclass(frozen=True)
class PartitionedIBVS:
    """XY/Z-partitioned IBVS as a controller (stateless; state in, state out).

    Attributes
    ----------
    point : IBVS
        The point-feature part: desired pixels, depths, interaction variant, solver, gain, nominal rig
        and assumed rig orientation (eye-to-hand).
    pair : (i, j), optional
        The segment of ``theta_z``; default :func:`longest_pair` of the desired reference view.
    """

    point: IBVS
    pair: tuple[int, int] | None = None
    _theta_desired: float = field(init=False, repr=False)
    _log_sigma_desired: float = field(init=False, repr=False)
    _s_desired: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        uv_d = self.point.uv_desired[0]
        pair = longest_pair(uv_d) if self.pair is None else tuple(int(k) for k in self.pair)
        n = uv_d.shape[0]
        if len(pair) != 2 or pair[0] == pair[1] or not all(0 <= k < n for k in pair):
            raise ConfigError(f"pair: expected two different point indices in [0, {n}), got {self.pair!r}")
        A = float(polygon_area(uv_d))
        if A == 0:
            raise ConfigError("uv_desired: the desired image polygon has zero area")
        object.__setattr__(self, "pair", pair)
        object.__setattr__(self, "_theta_desired", float(segment_angle(uv_d, pair)))
        object.__setattr__(self, "_log_sigma_desired", 0.5 * float(np.log(abs(A))))
        object.__setattr__(self, "_s_desired", np.concatenate([uv.ravel() for uv in self.point.uv_desired]))

    @property
    def command_kind(self) -> CommandKind:
        return self.point.command_kind

    def initial_state(self, obs: Observation, joints: JointState | None) -> None:
        """The partitioned law keeps no state."""
        return

    def step(self, state: None, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One control step (module docstring).

        Returns
        -------
        ControlOutput
            ``command`` (6,): camera twist (eye-in-hand) or EE twist in the base frame (eye-to-hand);
            log ``cond``, ``depth_mean_m``, ``theta_z_error_rad``, ``log_sigma_ratio``.
        """
        p = self.point
        uvs = [require_visible_pixels(v, f"views[{k}]") for k, v in enumerate(obs.views[: len(p.cameras)])]
        e = np.concatenate(uvs, axis=None) - self._s_desired
        J, depth_mean, depths = p.interaction_at(uvs)
        args = (J[None], e[None], uvs[0][None], self.pair, np.array([self._theta_desired]), np.array([self._log_sigma_desired]),
                np.array([p.gain]), p.solver, p.damping)
        if p.nominal_rig is None:
            u, cond, log, ok = partitioned_twist(*args)
        else:
            if depths is None:  # the DESIRED matrix: the control point at the goal
                P_l = p.cameras[0].back_project(p.uv_desired[0], p.Z_desired[0])
            else:
                P_l = depths[1][0] if depths[1] is not None else p.cameras[0].back_project(uvs[0], depths[0][0])
            u, cond, log, ok = stereo_partitioned_commands(*args, p.T_b_cl_nominal[:3, :3].T[None], P_l.mean(axis=0)[None])
        if not ok[0]:
            raise DegenerateGeometryError("partitioned IBVS: degenerate z features (a zero-area polygon, the segment's points "
                                          "coinciding, or a vanishing sensitivity)")
        u = u[0]
        return ControlOutput(u, None, {"cond": float(cond[0]), "depth_mean_m": depth_mean,
                                       "theta_z_error_rad": float(log["theta_z_error_rad"][0]),
                                       "log_sigma_ratio": float(log["log_sigma_ratio"][0])})


__all__ = [
    "MIN_SENSITIVITY",
    "XY_COLUMNS",
    "Z_COLUMNS",
    "PartitionedIBVS",
    "log_sigma_jacobian",
    "longest_pair",
    "partitioned_twist",
    "polygon_area",
    "segment_angle",
    "segment_angle_jacobian",
    "stereo_partitioned_commands",
    "twist_map_inv",
]
