"""Rigid-body transforms: construction, inverse, exponential/logarithm, pose errors, interpolation.

Quaternion conversions and the rotation of ZYX Euler angles go through
``scipy.spatial.transform.Rotation``, imported by the functions that use it (``scipy.spatial`` costs
an importing process about 0.1-0.15 s); the angles of a rotation are a closed form, tested against
scipy. The exponential and logarithm maps on the closed-loop hot path
use pinocchio's ``exp3/log3/exp6/log6``: the same maps as scipy's ``from_rotvec/as_rotvec`` (the
tests check it) at about 1 us a call instead of 30 us.

Conventions (see :mod:`stereo6d.conventions`): ``T_a_b`` is the pose of frame b in frame a, twists
are ``(v, omega)``.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from stereo6d.checks import as_array
from stereo6d.conventions import HALF_TURN_AXIS_SIDE, HALF_TURN_TIE_RAD
from stereo6d.linalg import transform

#: Below this ``cos beta`` the ZYX split between alpha and gamma is fixed by ``gamma = 0``.
GIMBAL_COS_EPS = 1e-12


def make_T(R_a_b: np.ndarray, p_a_b: np.ndarray) -> np.ndarray:
    """Homogeneous transform ``T_a_b`` (4, 4) from a rotation (3, 3) and a translation (3,) [m]."""
    T = np.zeros((4, 4))  # np.eye costs several times more for a 4x4
    T[:3, :3] = R_a_b
    T[:3, 3] = p_a_b
    T[3, 3] = 1.0
    return T


def inv(T_a_b: np.ndarray) -> np.ndarray:
    """Inverse transforms ``T_b_a`` (..., 4, 4) of rigid transforms ``T_a_b`` (..., 4, 4)."""
    if T_a_b.ndim == 2:
        # the transpose already holds R.T in its rotation block; fix the last column and row
        T_b_a = np.array(T_a_b.T, dtype=float)
        T_b_a[:3, 3] = -(T_b_a[:3, :3] @ T_a_b[:3, 3])
        T_b_a[3, :3] = 0.0
        return T_b_a
    T_b_a = np.array(np.swapaxes(T_a_b, -1, -2), dtype=float)
    T_b_a[..., :3, 3] = -np.einsum("...ij,...j->...i", T_b_a[..., :3, :3], T_a_b[..., :3, 3])
    T_b_a[..., 3, :3] = 0.0
    return T_b_a


def transform_points(T_a_b: np.ndarray, P_b: np.ndarray) -> np.ndarray:
    """Points ``P_a`` (..., N, 3) [m] from points ``P_b`` (..., N, 3) [m] expressed in frame b, for
    transforms ``T_a_b`` (..., 4, 4) (:func:`stereo6d.linalg.transform`)."""
    T_a_b = np.asarray(T_a_b, float)
    return transform(T_a_b[..., :3, :3], T_a_b[..., :3, 3], np.asarray(P_b, float))


def inv_transform_points(T_a_b: np.ndarray, P_a: np.ndarray) -> np.ndarray:
    """Points ``P_b`` (N, 3) [m] from points ``P_a`` (N, 3) [m] expressed in frame a:
    ``transform_points(inv(T_a_b), P_a) = (P_a - p_a_b) R_a_b`` (row vectors), without forming the
    inverse."""
    return (P_a - T_a_b[:3, 3]) @ T_a_b[:3, :3]


def skew(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (..., 3, 3) of vectors (..., 3), so that ``skew(w) @ x == cross(w, x)``."""
    w = np.asarray(w, dtype=float)
    S = np.zeros(w.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return S


def exp_so3(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) [rad] (axis times angle): pinocchio's
    ``exp3`` for one, :func:`exp_so3_floats`' formula on arrays for a stack."""
    rotvec = np.asarray(rotvec, dtype=float)
    if rotvec.ndim == 1:
        return pin.exp3(rotvec)
    wx, wy, wz = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    theta2 = wx * wx + wy * wy + wz * wz
    small = theta2 < 1e-24
    theta = np.sqrt(np.where(small, 1.0, theta2))
    half = np.sin(0.5 * theta)
    a = np.where(small, 1.0, np.sin(theta) / theta)
    b = np.where(small, 0.5, 2.0 * half * half / np.where(small, 1.0, theta2))
    bxy, bxz, byz = b * wx * wy, b * wx * wz, b * wy * wz
    R = np.stack([
        1.0 - b * (wy * wy + wz * wz), bxy - a * wz, bxz + a * wy,
        bxy + a * wz, 1.0 - b * (wx * wx + wz * wz), byz - a * wx,
        bxz - a * wy, byz + a * wx, 1.0 - b * (wx * wx + wy * wy),
    ], axis=-1)
    return R.reshape(rotvec.shape[:-1] + (3, 3))


def exp_so3_floats(wx: float, wy: float, wz: float) -> tuple[float, ...]:
    """:func:`exp_so3` on plain floats: the rotation matrix of the rotation vector ``(wx, wy, wz)``
    [rad] as 9 floats, row-major.

    Rodrigues' formula ``R = I + a K + b K^2``, ``K = skew(w)``, ``a = sin(theta)/theta``,
    ``b = (1 - cos theta)/theta^2 = 2 sin^2(theta/2)/theta^2`` (the half-angle form keeps full
    precision for the small angles of one control step). For the per-step integration of the ideal
    plants, where a numpy call costs more than the whole formula.
    """
    theta2 = wx * wx + wy * wy + wz * wz
    if theta2 < 1e-24:  # theta < 1e-12: a and b at their limits, exact to double precision
        a, b = 1.0, 0.5
    else:
        theta = math.sqrt(theta2)
        half = math.sin(0.5 * theta)
        a, b = math.sin(theta) / theta, 2.0 * half * half / theta2
    bxy, bxz, byz = b * wx * wy, b * wx * wz, b * wy * wz
    return (
        1.0 - b * (wy * wy + wz * wz), bxy - a * wz, bxz + a * wy,
        bxy + a * wz, 1.0 - b * (wx * wx + wz * wz), byz - a * wx,
        bxz - a * wy, byz + a * wx, 1.0 - b * (wx * wx + wy * wy),
    )


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of rotation matrices (..., 3, 3); their norms lie in [0, pi].
    pinocchio's ``log3`` for one; for a stack the angle is ``atan2(|v|/2, (tr R - 1)/2)`` with
    ``v = (R21 - R12, R02 - R20, R10 - R01)`` and, within 1e-3 rad of pi, where ``v`` loses its
    digits, the axis from the largest column of ``u u^T = ((R + R^T)/2 - cos theta I) / (1 - cos
    theta)`` (Rodrigues' formula without its antisymmetric part; its sign from ``v``).

    A half turn has two logarithms, ``+-pi u``; within
    :data:`~stereo6d.conventions.HALF_TURN_TIE_RAD` of pi, where ``v`` (of norm ``2 sin theta``)
    is rounding, the one whose axis points into the half-space of
    :data:`~stereo6d.conventions.HALF_TURN_AXIS_SIDE` is returned, on every machine alike."""
    R = np.asarray(R, dtype=float)
    if R.ndim == 2:
        w = pin.log3(R)
        return -w if _tied_half_turn(w) and w @ HALF_TURN_AXIS_SIDE < 0 else w
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = 0.5 * np.linalg.norm(v, axis=-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    theta = np.arctan2(s, c)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(s > 1e-12, theta / (2.0 * np.where(s > 1e-12, s, 1.0)), 0.5 + theta * theta / 12.0)
    w = v * scale[..., None]
    near_pi = theta > np.pi - 1e-3
    if np.any(near_pi):
        Rn, cn = R[near_pi], c[near_pi, None, None]
        uuT = (0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn * np.eye(3)) / (1.0 - cn)
        col = np.argmax(np.diagonal(uuT, axis1=-2, axis2=-1), axis=-1)
        axis = np.take_along_axis(uuT, col[:, None, None], axis=-1)[..., 0]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        side = np.where(_tied_half_turn(theta[near_pi, None] * axis), axis @ HALF_TURN_AXIS_SIDE,
                        np.einsum("ni,ni->n", axis, v[near_pi]))
        w[near_pi] = axis * (np.where(side < 0, -1.0, 1.0) * theta[near_pi])[:, None]
    return w


def _tied_half_turn(w: np.ndarray) -> np.ndarray:
    """Whether rotation vectors (..., 3) [rad] lie within the half-turn tie of pi (their sign is
    rounding there)."""
    return np.linalg.norm(w, axis=-1) > np.pi - HALF_TURN_TIE_RAD


def exp_twist(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential: the transform (4, 4) reached by moving along the constant twist
    ``xi = (v, omega)`` (6,) [m, rad] for unit time."""
    return pin.exp6(np.asarray(xi, dtype=float)).homogeneous


def log_twist(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm: the twist ``(v, omega)`` (6,) whose exponential is ``T`` (4, 4)."""
    return pin.log6(pin.SE3(np.asarray(T, dtype=float))).vector


def pose_error(T_a_b: np.ndarray, T_a_c: np.ndarray) -> tuple[float, float]:
    """Distance between two poses of the same reference frame.

    Returns
    -------
    position_error : float, m
        ``|p_a_b - p_a_c|``.
    rotation_error : float, rad
        Angle of ``R_a_b.T @ R_a_c``, in [0, pi].
    """
    dp, dr = pose_errors(np.asarray(T_a_b, float)[None], np.asarray(T_a_c, float))
    return float(dp[0]), float(dr[0])


def pose_errors(T_a_b: np.ndarray, T_a_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pose_error` of many poses ``T_a_b`` (n, 4, 4) against one ``T_a_c`` (4, 4) or one each
    (n, 4, 4), in one batch: position errors (n,) [m] and rotation angles (n,) [rad] in [0, pi].

    :func:`pose_error` is this function on one pose. The trace of ``R_a_b.T R_a_c`` is summed in
    index order, so every pose rounds alike however many are given."""
    dp = np.sqrt(((T_a_b[:, :3, 3] - T_a_c[..., :3, 3]) ** 2).sum(axis=1))
    products = (T_a_b[:, :3, :3] * T_a_c[..., :3, :3]).reshape(-1, 9)
    trace = sum(products[:, i] for i in range(9))  # left to right, as pose_error's sum
    cos_angle = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    return dp, np.arccos(cos_angle)


def rotation_angles(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angles (...,) [rad] in [0, pi] of ``R_a^T R_b`` for stacks of rotations (..., 3, 3), from
    ``atan2(sin, cos)`` of the relative rotation (accurate near 0 and pi, unlike ``arccos`` of the
    trace); NaN where an input is NaN."""
    R = np.einsum("...ji,...jk->...ik", np.asarray(R_a, float), np.asarray(R_b, float))
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(0.5 * np.linalg.norm(axis, axis=-1), cos)


def interpolate(T_a_b: np.ndarray, fraction: float) -> np.ndarray:
    """A fraction of a motion, translation and rotation each scaled separately (Corke's
    ``SE3.interp1``): translation ``fraction * p``, rotation ``exp(fraction * log(R))``.

    Parameters
    ----------
    T_a_b : (4, 4) the whole motion.
    fraction : float in [0, 1].

    Returns
    -------
    (4, 4) transform.
    """
    return make_T(exp_so3(fraction * log_so3(T_a_b[:3, :3])), fraction * T_a_b[:3, 3])


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """Roll-pitch-yaw ``(alpha, beta, gamma)`` [rad] of ``R = Rz(gamma) Ry(beta) Rx(alpha)`` (method.md §2).

    ``beta = atan2(-R20, hypot(R00, R10))`` in [-pi/2, pi/2], ``alpha = atan2(R21, R22)``,
    ``gamma = atan2(R10, R00)`` (``hypot`` as the square root of the sum of squares), read from the
    entries as given (no re-orthonormalisation). At the singularity (``cos beta < GIMBAL_COS_EPS``)
    only ``alpha -+ gamma`` is defined: ``gamma = 0`` and ``alpha = atan2(sin(beta) R01, R11)``, so
    the angles still reproduce ``R``. Away from it the same angles as scipy's
    ``Rotation.as_euler("ZYX")`` (tested); at it scipy sets ``alpha = 0`` instead, with a warning.

    Parameters
    ----------
    R : (..., 3, 3) rotation matrices.

    Returns
    -------
    (..., 3) rad.
    """
    R = np.asarray(R, dtype=float)
    return np.stack(euler_zyx_from_entries(R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 0],
                                           R[..., 2, 1], R[..., 2, 2]), axis=-1)


def euler_zyx_from_entries(r00: np.ndarray, r01: np.ndarray, r10: np.ndarray, r11: np.ndarray, r20: np.ndarray,
                           r21: np.ndarray, r22: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`euler_zyx` from the seven entries ``r_ij = R[..., i, j]`` it reads, each a float or an
    array of one shape ``(...)``, for callers that hold the entries apart (one code path for one
    matrix and for a stack). Returns ``(alpha, beta, gamma)``, each of that shape [rad]."""
    cb = np.sqrt(r00 * r00 + r10 * r10)
    beta = np.arctan2(-r20, cb)
    alpha = np.arctan2(r21, r22)
    gamma = np.arctan2(r10, r00)
    lock = cb < GIMBAL_COS_EPS
    if np.any(lock):
        # R = Rz(g) Ry(+-pi/2) Rx(a) depends only on a -+ g; with g = 0: R01 = sin(b) sin(a), R11 = cos(a)
        alpha = np.where(lock, np.arctan2(np.copysign(1.0, -r20) * r01, r11), alpha)
        gamma = np.where(lock, 0.0, gamma)
    return alpha, beta, gamma


def from_euler_zyx(alpha_beta_gamma: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) ``Rz(gamma) Ry(beta) Rx(alpha)`` from ``(alpha, beta, gamma)`` (3,) [rad].

    Through scipy's ``Rotation.from_euler("ZYX")``. pinocchio's ``rpy.rpyToMatrix``, which the
    per-step trajectories use, agrees with it except in the last bits, and rendered runs follow those
    bits (E5's quick runs visibly: their rig estimate starts from this matrix), so the studies'
    committed results keep this one.
    """
    from scipy.spatial.transform import Rotation

    a, b, g = as_array(alpha_beta_gamma, "alpha_beta_gamma", (3,))
    return Rotation.from_euler("ZYX", [g, b, a]).as_matrix()


def from_quaternion_xyzw(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) from a quaternion ``(x, y, z, w)``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(as_array(q, "q", (4,))).as_matrix()


def to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` (4,) of a rotation matrix (3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def random_rotation(rng: np.random.Generator, max_angle: float = np.pi) -> np.ndarray:
    """Random rotation (3, 3): uniform axis, angle uniform in [0, max_angle] [rad]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return exp_so3(axis * rng.uniform(0.0, max_angle))


def look_at(p_eye: np.ndarray, p_target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Pose ``T_w_c`` (4, 4) of an OpenCV camera at ``p_eye`` (3,) [m] whose optical axis (+z) points
    at ``p_target`` (3,) [m], with image "up" (-y) as close to ``up`` (3,) as possible."""
    z = np.asarray(p_target, float) - np.asarray(p_eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), p_eye)
