"""The velocity-level form of the sliding-mode law (method.md §3): ``q_dot_cmd = q_dot_r``, i.e.
``S_q = 0``, for kinematic plants and position-controlled robots.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stereo6d.checks import as_array
from stereo6d.control.sliding_mode.gains import SlidingModeGains
from stereo6d.control.sliding_mode.joint_reference import _inverse_image_jacobian, damped_inverse
from stereo6d.control.sliding_mode.surface import _ZERO6, SurfaceState, sliding_surface_step, visual_error
from stereo6d.errors import ShapeError
from stereo6d.linalg import matvec


class VelocityLog(NamedTuple):
    """One velocity-level step: the surface terms (6,), the command (n,), ``cond(J_R)``, damping
    and the model rate ``J_img_hat J_R q_dot`` (6,)."""

    dW: np.ndarray
    S: np.ndarray
    S_d: np.ndarray
    S_s: np.ndarray
    sigma: np.ndarray
    q_dot_cmd: np.ndarray
    cond_J_R: float
    mu: float
    W_s_dot_model: np.ndarray


def velocity_step(
    state: SurfaceState,
    W_s: np.ndarray,
    J_img_hat: np.ndarray,
    J_R: np.ndarray,
    q_dot: np.ndarray,
    W_sd: np.ndarray,
    Wd_dot: np.ndarray,
    dt: float,
    gains: SlidingModeGains = SlidingModeGains(),
    W_s_dot_bias: np.ndarray | None = None,
    J_img_hat_inv: np.ndarray | None = None,
) -> tuple[np.ndarray, SurfaceState, VelocityLog]:
    """Velocity-level form of the law (method.md §3): ``q_dot_cmd = q_dot_r``, i.e. ``S_q = 0``.

    For kinematic plants and position-controlled robots; with ``J_R = I`` (6, 6) the command is the
    twist of a free-flying marker. ``q_dot`` is the joint velocity (or twist) actually executed, on
    a kinematic plant the previous command: ``S`` needs ``dW_dot = J_img_hat J_R q_dot - W_sd_dot``
    and taking the current command instead would be an algebraic loop.

    Parameters
    ----------
    state : SurfaceState
    W_s : (6,) px, rad
    J_img_hat : (6, 6)
    J_R : (6, n)
        Marker Jacobian (v, omega in the base frame), or the identity for a free-flying marker.
    q_dot : (n,) rad/s
        Executed joint velocity (or twist).
    W_sd, Wd_dot : (6,)
        Desired visual pose and velocity.
    dt : float, s
    gains : SlidingModeGains
        ``kd_scale``, ``gamma_theta`` and ``k_sign`` are unused here.
    W_s_dot_bias : (6,) px/s, rad/s, optional
        ``b_hat`` added to the model rate in ``S`` (:attr:`RateSource.MEASURED`); default zero.
    J_img_hat_inv : (6, 6), optional
        The inverse of ``J_img_hat`` when the caller has it (the closed form
        :func:`stereo6d.visual_space.image_jacobian_inv`); default: an LU inverse.

    Returns
    -------
    q_dot_cmd : (n,) rad/s (or the twist)
    new_state : SurfaceState
    log : VelocityLog

    Raises
    ------
    ShapeError
        A wrong shape or non-finite input, or ``dt <= 0``.
    DegenerateGeometryError
        ``J_img_hat`` is singular.
    """
    J_R = as_array(J_R, "J_R", (6, 6))
    J_img_hat = as_array(J_img_hat, "J_img_hat", (6, 6))
    if not dt > 0.0:
        raise ShapeError(f"dt: expected a control period > 0 s, got {dt}")
    return _velocity_law(
        state, as_array(W_s, "W_s", (6,)), J_img_hat,
        _inverse_image_jacobian(J_img_hat) if J_img_hat_inv is None else as_array(J_img_hat_inv, "J_img_hat_inv", (6, 6)), J_R,
        as_array(q_dot, "q_dot", (6,)), as_array(W_sd, "W_sd", (6,)), as_array(Wd_dot, "Wd_dot", (6,)), dt, gains,
        _ZERO6 if W_s_dot_bias is None else as_array(W_s_dot_bias, "W_s_dot_bias", (6,)),
    )


def _velocity_law(state, W_s, J_img_hat, J_img_hat_inv, J_R, q_dot, W_sd, Wd_dot, dt, gains, bias=_ZERO6):
    # velocity_step without validation (the controller validated at its boundary)
    inverse = damped_inverse(J_R, gains.s_threshold, gains.mu_max)
    dW = visual_error(W_s, W_sd)
    # matvec: the products round as the batched trials' (stereo6d.batch), whose J_R is the identity
    W_s_dot_model = matvec(J_img_hat, matvec(J_R, q_dot))
    dW_dot = W_s_dot_model + bias - Wd_dot
    Wr_dot, Wr_ddot, surface, s_log = sliding_surface_step(state, dW, dW_dot, Wd_dot, _ZERO6, dt, gains)
    q_dot_cmd = matvec(inverse.J_inv, matvec(J_img_hat_inv, Wr_dot - bias))
    log = VelocityLog(dW, s_log.S, s_log.S_d, s_log.S_s, s_log.sigma, q_dot_cmd, inverse.cond, inverse.mu,
                      W_s_dot_model)
    return q_dot_cmd, surface, log
