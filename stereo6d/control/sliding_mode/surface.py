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

import math
from typing import NamedTuple

import numpy as np

from stereo6d.control.sliding_mode.gains import SlidingModeGains, SlidingModeVariant

_TWO_PI = 2.0 * math.pi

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


def visual_error(W_s: np.ndarray, W_sd: np.ndarray) -> np.ndarray:
    """``dW = W_s - W_sd`` (6,) with the three angle rows wrapped to (-pi, pi] (method.md §3).

    Parameters
    ----------
    W_s, W_sd : (6,) ``[x_s, y_s, z_s]`` px, ``[alpha_s, beta_s, gamma_s]`` rad.
    """
    return np.array(_visual_error_list(W_s, W_sd))


def _visual_error_list(W_s: np.ndarray, W_sd: np.ndarray) -> list[float]:
    # visual_error as six Python floats, the form the hot path works in;
    # stereo6d.conventions.wrap_angle on three floats (a numpy call costs more than all three)
    dW = (W_s - W_sd).tolist()
    for i in (3, 4, 5):
        dW[i] = math.pi - (math.pi - dW[i]) % _TWO_PI
    return dW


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
    Shared by the torque law and the velocity-level law. No input validation (hot path; the public
    steps validate).

    Parameters
    ----------
    state : SurfaceState
    dW : (6,) px, rad
        Wrapped visual error (:func:`visual_error`).
    dW_dot : (6,) px/s, rad/s
        Its rate, ``J_img_hat J_R q_dot - W_sd_dot``.
    Wd_dot, Wd_ddot : (6,)
        Desired visual velocity and acceleration.
    dt : float, s
        Control period.
    gains : SlidingModeGains

    Returns
    -------
    Wr_dot : (6,) px/s, rad/s
    Wr_ddot : (6,) px/s^2, rad/s^2
    new_state : SurfaceState
    log : SurfaceLog
    """
    rows = _surface_lists(state, dW.tolist(), dW_dot.tolist(), Wd_dot.tolist(), Wd_ddot.tolist(), dt, gains)
    S, S_d, S_s, sigma, Wr_dot, Wr_ddot = np.array(rows)  # one allocation, row views
    return Wr_dot, Wr_ddot, _advanced(state, S, sigma, dt, gains), SurfaceLog(S, S_d, S_s, sigma)


def _surface_lists(
    state: SurfaceState, e: list, e_dot: list, wd: list, wdd: list, dt: float, gains: SlidingModeGains
) -> list[tuple[float, ...]]:
    # sliding_surface_step on lists of six Python floats, returning the rows
    # (S, S_d, S_s, sigma, Wr_dot, Wr_ddot): a numpy call on a 6-vector costs ~1 us, more than the
    # arithmetic, and this runs every 4 ms. One pass over the six rows of the visual space, each
    # giving its column of the result (half the cost of one list comprehension per result row).
    alpha = gains.alpha
    if gains.variant is SlidingModeVariant.FIRST_ORDER_SIGN:
        cols = []
        for x, x_dot, w_dot, w_ddot in zip(e, e_dot, wd, wdd):
            alpha_x = alpha * x
            s = x_dot + alpha_x
            cols.append((s, 0.0, s, 0.0, w_dot - alpha_x, w_ddot - alpha * x_dot))
        return list(zip(*cols))
    kappa, lam, tanh = gains.kappa, gains.lam, math.tanh
    decay = math.exp(-kappa * state.elapsed)
    first = state.S0 is None  # S(t0) is this step's S
    S0 = e if first else state.S0.tolist()
    cols = []
    for x, x_dot, w_dot, w_ddot, s0, sigma, g in zip(
        e, e_dot, wd, wdd, S0, state.sigma.tolist(), gains.gamma_rows.tolist()
    ):
        alpha_x = alpha * x
        s = x_dot + alpha_x
        s_d = (s if first else s0) * decay
        s_s = s - s_d
        switch = tanh(lam * s_s)
        sigma += dt * switch
        cols.append((s, s_d, s_s, sigma, w_dot - alpha_x + s_d - g * sigma, w_ddot - alpha * x_dot - kappa * s_d - g * switch))
    return list(zip(*cols))


def _advanced(state: SurfaceState, S: np.ndarray, sigma: np.ndarray, dt: float, gains: SlidingModeGains) -> SurfaceState:
    # the surface state after a step whose S and sigma rows are given; S(t0) is the first step's S
    if gains.variant is SlidingModeVariant.FIRST_ORDER_SIGN:
        return state  # no S_d, no sigma
    return SurfaceState(S if state.S0 is None else state.S0, state.elapsed + dt, sigma)
