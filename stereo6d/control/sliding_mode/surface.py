"""The visual sliding surface of the sliding-mode laws (method.md §3), shared by the torque law and
the velocity-level law::

    dW    = W_s - W_sd(t)                       angles wrapped to (-pi, pi]
    S     = dW_dot + alpha dW                   dW_dot = J_img_hat J_R q_dot [+ b_hat] - W_sd_dot
    S_d   = S(t0) exp(-kappa (t - t0)),   S_s = S - S_d
    sigma = int tanh(lambda S_s) dt             explicit Euler at the control rate
    Wr_dot = W_sd_dot - alpha dW + S_d - gamma sigma

Decision [D] (method.md leaves it open): ``gamma`` is per row: ``gamma`` [px/s^2] on the three
position rows, ``gamma_rot`` [rad/s^2] on the angle rows. One number for both cannot fit:
``rho ~ 6.7e3`` px/m makes a joint-velocity error of a few 0.01 rad/s (what a gravity error of a few
N m leaves against ``K_d``) worth hundreds of px/s, which ``gamma = 2`` px/s^2 of integral action
needs minutes to cancel.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stereo6d.control.sliding_mode.gains import SlidingModeGains, SlidingModeVariant
from stereo6d.visual_space import visual_error  # noqa: F401  (the law's dW, written once there)

_ZERO6 = np.zeros(6)
_ZERO6.flags.writeable = False


class SurfaceState(NamedTuple):
    """State of the visual sliding surface.

    Attributes
    ----------
    S0 : (6,) or None
        ``S(t0)``, set by the first step (px/s, rad/s).
    elapsed : float, s
        ``t - t0``.
    sigma : (6,) s
        ``int tanh(lambda S_s) dt``.
    """

    S0: np.ndarray | None = None
    elapsed: float = 0.0
    sigma: np.ndarray = _ZERO6


class SurfaceLog(NamedTuple):
    """One step of the sliding surface (all (6,); px-based rows then rad-based rows)."""

    S: np.ndarray
    S_d: np.ndarray
    S_s: np.ndarray
    sigma: np.ndarray


def sliding_surface_step(
    state: SurfaceState,
    dW: np.ndarray,
    dW_dot: np.ndarray,
    Wd_dot: np.ndarray,
    Wd_ddot: np.ndarray,
    dt: float,
    gains: SlidingModeGains,
) -> tuple[np.ndarray, np.ndarray, SurfaceState, SurfaceLog]:
    """Nominal visual velocity ``Wr_dot`` and its rate from the sliding surface (method.md §3).

    Second-order variants::

        S = dW_dot + alpha dW,  S_d = S(t0) exp(-kappa (t - t0)),  S_s = S - S_d
        sigma <- sigma + dt tanh(lambda S_s)
        Wr_dot  = W_sd_dot - alpha dW + S_d - gamma sigma
        Wr_ddot = W_sd_ddot - alpha dW_dot - kappa S_d - gamma tanh(lambda S_s)

    with ``gamma`` per row (:attr:`SlidingModeGains.gamma_rows`).
    :attr:`SlidingModeVariant.FIRST_ORDER_SIGN`: ``S_d = sigma = 0``, ``Wr_dot = W_sd_dot - alpha dW``.
    Shared by the torque law, the velocity-level law and the batched trials (:mod:`stereo6d.batch`:
    leading batch axes, ``state.S0`` and ``state.sigma`` (..., 6), ``state.elapsed`` a float or
    (...,)). No input validation (hot path; the public steps validate).

    Parameters
    ----------
    state : SurfaceState
    dW : (..., 6) px, rad
        Wrapped visual error (:func:`stereo6d.visual_space.visual_error`).
    dW_dot : (..., 6) px/s, rad/s
        Its rate, ``J_img_hat J_R q_dot - W_sd_dot``.
    Wd_dot, Wd_ddot : (..., 6)
        Desired visual velocity and acceleration.
    dt : float, s
        Control period.
    gains : SlidingModeGains

    Returns
    -------
    Wr_dot : (..., 6) px/s, rad/s
    Wr_ddot : (..., 6) px/s^2, rad/s^2
    new_state : SurfaceState
    log : SurfaceLog
    """
    alpha = gains.alpha
    alpha_x = alpha * dW
    S = dW_dot + alpha_x
    if gains.variant is SlidingModeVariant.FIRST_ORDER_SIGN:
        zero = np.zeros_like(S)
        return Wd_dot - alpha_x, Wd_ddot - alpha * dW_dot, state, SurfaceLog(S, zero, S, zero)
    S_d = (S if state.S0 is None else state.S0) * np.exp(-gains.kappa * np.asarray(state.elapsed))[..., None]
    S_s = S - S_d
    switch = np.tanh(gains.lam * S_s)
    sigma = state.sigma + dt * switch
    gamma = gains.gamma_rows
    Wr_dot = ((Wd_dot - alpha_x) + S_d) - gamma * sigma
    Wr_ddot = ((Wd_ddot - alpha * dW_dot) - gains.kappa * S_d) - gamma * switch
    return Wr_dot, Wr_ddot, _advanced(state, S, sigma, dt, gains), SurfaceLog(S, S_d, S_s, sigma)


def _advanced(state: SurfaceState, S: np.ndarray, sigma: np.ndarray, dt: float, gains: SlidingModeGains) -> SurfaceState:
    # the surface state after a step whose S and sigma rows are given; S(t0) is the first step's S
    if gains.variant is SlidingModeVariant.FIRST_ORDER_SIGN:
        return state  # no S_d, no sigma
    return SurfaceState(S if state.S0 is None else state.S0, state.elapsed + dt, sigma)
