"""The joint nominal reference of the sliding-mode laws (method.md §3) and the damped inverse of
``J_R`` it goes through::

    q_dot_r  = J_R^# J_img_hat^-1 Wr_dot
    q_ddot_r = J_R^# (J_img_hat^-1 Wr_ddot - J_R_dot q_dot_r)

Decisions [D] (method.md leaves them open):

* ``q_ddot_r`` is analytic, with ``Wr_ddot = W_sd_ddot - alpha dW_dot - kappa S_d - gamma
  tanh(lambda S_s)`` (:func:`stereo6d.control.sliding_mode.surface.sliding_surface_step`).
  ``J_img_hat`` is held constant over a control step (it changes only at the vision rate, through
  ``T(theta_s)``), so its rate is neglected; no difference of the 30 ms-sampled ``W_s`` enters,
  which would be a train of impulses.
* Damped inverse of ``J_R``: singular-value damping ``s / (s^2 + mu^2)`` with
  ``mu^2 = mu_max^2 (1 - (s_min / s_threshold)^2)`` once ``s_min < s_threshold`` (Nakamura &
  Hanafusa 1986; Chiaverini 1997). ``J_R``'s singular values mix m/rad and rad/rad.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.linalg import blas, lapack

from stereo6d.errors import DegenerateGeometryError


class DampedInverse(NamedTuple):
    """Damped inverse of a square Jacobian and its conditioning.

    Attributes
    ----------
    J_inv : (n, n)
        The exact inverse away from singularities, ``V diag(s / (s^2 + mu^2)) U^T`` near them.
    cond : float
        Frobenius-norm condition number ``|J|_F |J^-1|_F`` (between ``cond_2`` and ``n cond_2``;
        cheaper than an SVD), inf at an exact singularity.
    mu : float
        Damping used (0 away from singularities).
    """

    J_inv: np.ndarray
    cond: float
    mu: float


_RANK_TOL = 1e-12  # relative singular value below which a matrix counts as singular


def damped_inverse(J: np.ndarray, s_threshold: float, mu_max: float) -> DampedInverse:
    """Singular-value-damped inverse of a square matrix ``J`` (n, n).

    ``mu^2 = mu_max^2 (1 - (s_min / s_threshold)^2)`` when ``s_min < s_threshold``, else 0
    (Chiaverini, "Singularity-robust task-priority redundancy resolution", IEEE T-RA 1997). The SVD
    is computed only when the cheap bound ``s_min >= 1 / |J^-1|_F`` (from an LU inverse) cannot rule
    damping out.

    Parameters
    ----------
    J : (n, n)
    s_threshold : float > 0
        Singular value below which damping starts, units of ``J``.
    mu_max : float >= 0
        Damping at an exact singularity.

    Returns
    -------
    DampedInverse

    Raises
    ------
    DegenerateGeometryError
        ``J`` is numerically singular (``s_min <= 1e-12 s_max``) and ``mu_max == 0``, or LAPACK fails.
    """
    lu, piv, info = lapack.dgetrf(J)
    if info == 0:
        J_inv, info = lapack.dgetri(lu, piv, overwrite_lu=True)  # lu is ours: no copy
    if info == 0:
        # ravel("K"): LAPACK's inverse is column-major, and a C-order ravel would copy it
        norm_inv = blas.dnrm2(J_inv.ravel("K"))
        cond = blas.dnrm2(J.ravel("K")) * norm_inv
        if norm_inv * s_threshold <= 1.0:
            return DampedInverse(J_inv, cond, 0.0)
    else:
        cond = math.inf
    U, s, Vt, info = lapack.dgesdd(J)
    if info != 0:
        raise DegenerateGeometryError(f"damped_inverse: SVD did not converge (LAPACK info {info})")
    s_min = s[-1]
    mu2 = mu_max * mu_max * (1.0 - (s_min / s_threshold) ** 2) if s_min < s_threshold else 0.0
    if mu2 == 0.0 and s_min <= _RANK_TOL * s[0]:
        raise DegenerateGeometryError(
            f"damped_inverse: expected a full-rank matrix or mu_max > 0, got singular values down to {s_min:.3g}"
        )
    denom = s * s + mu2
    return DampedInverse((Vt.T * (s / denom)) @ U.T, cond, math.sqrt(mu2))


def joint_reference(
    J_R_inv: np.ndarray,
    J_img_hat_inv: np.ndarray,
    Wr_dot: np.ndarray,
    Wr_ddot: np.ndarray,
    J_R_dot: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint nominal reference ``q_dot_r = J_R^# J_img_hat^-1 Wr_dot`` and its rate (method.md §3).

    ``q_ddot_r = J_R^# (J_img_hat^-1 Wr_ddot - J_R_dot q_dot_r)``, ``J_img_hat`` held constant over
    the step. With ``J_R`` the identity (free-flying marker) ``q_dot_r`` is the marker twist.

    Parameters
    ----------
    J_R_inv : (n, 6)
        Damped inverse of ``J_R`` (:func:`damped_inverse`).
    J_img_hat_inv : (6, 6)
        Inverse of the estimated image Jacobian (``W_s_dot`` to the EE twist, v and omega in the
        base frame; closed form :func:`stereo6d.visual_space.image_jacobian_inv`).
    Wr_dot, Wr_ddot : (6,)
        Nominal visual velocity and acceleration (:func:`sliding_surface_step`).
    J_R_dot : (6, n), optional
        Time derivative of ``J_R``; ``None`` for a constant ``J_R``.

    Returns
    -------
    q_dot_r : (n,) rad/s (or the twist, m/s and rad/s)
    q_ddot_r : (n,) rad/s^2
    """
    # ndarray.dot, not @: the same BLAS call at half of numpy's per-call cost on these sizes
    q_dot_r = J_R_inv.dot(J_img_hat_inv.dot(Wr_dot))
    twist_rate = J_img_hat_inv.dot(Wr_ddot)
    if J_R_dot is not None:
        twist_rate -= J_R_dot.dot(q_dot_r)
    return q_dot_r, J_R_inv.dot(twist_rate)


def _inverse_image_jacobian(J_img_hat: np.ndarray) -> np.ndarray:
    lu, piv, info = lapack.dgetrf(J_img_hat)
    if info == 0:
        J_inv, info = lapack.dgetri(lu, piv)
    if info != 0:
        raise DegenerateGeometryError(
            f"J_img_hat: expected an invertible (6, 6) matrix, got a singular one (LAPACK info {info})"
        )
    return J_inv
