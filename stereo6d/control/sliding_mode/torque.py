"""The torque-level adaptive sliding-mode law (method.md §3; Parra-Vega, Arimoto et al., "Dynamic
sliding PID control for tracking of robot manipulators", IEEE T-RA 2003; the stereo 6D form of Cai
et al., IROS 2014), its non-adaptive and first-order comparison variants, and the hold while the
features are lost::

    S_q   = q_dot - q_dot_r
    tau   = -K_d S_q + Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta_hat,   Theta_hat_dot = -Gamma Y_r^T S_q

Decisions [D] (method.md leaves them open):

* ``K_d = kd_scale * H(q0)`` uses the inertia the *initial estimate* ``Theta_hat(0)`` implies, since
  the controller does not know ``Theta``. Scaling by ``H`` keeps ``K_d dt / H`` (the discrete-time
  margin at 4 ms) alike on the heavy shoulder and the light wrist joints.
* ``Gamma = gamma_theta * diag(Theta_hat(0)^2 + floor)`` with ``floor`` per parameter group
  (mass, first moments, rotational inertia, :attr:`SlidingModeGains.gamma_theta_floor`): scaling
  by ``Theta_hat(0)^2`` alone leaves almost no adaptation gain on the light last link, whose mass
  and first moments a payload changes most, while a uniform floor on the inertia parameters of the
  light links makes the adaptation loop oscillate at 4 ms.
* The adaptation is integrated semi-implicitly (symplectic Euler): ``Theta_hat`` is updated first
  and the torque uses the updated estimate, which keeps the ``(S_q, Theta_hat)`` oscillation of the
  adaptive loop from gaining energy at the control period.
* Torques are clipped to the URDF ``effort`` limits; the adaptation law uses the unsaturated
  ``S_q``. :attr:`SlidingModeGains.anti_windup` (off by default) stops the integration of
  ``Theta_hat`` and ``sigma`` on clipped steps (conditional integration). Measured
  (tests/test_sliding_mode.py: pinocchio arm, 430 px / 30 deg start error, ``Theta_hat(0) =
  Theta / 2``, torque limits scaled): at the URDF limits and down to 0.4 of them nothing clips; at
  0.35 the torque clips for 0.16 s and the error rebounds to 107 px, 1 px at 1.43 s (with the
  option: no rebound, 1 px at 1.32 s); at 0.33-0.34, without the option ``|Theta_hat|`` winds up
  to 1e5 x its start and the arm falls away for good, with it the clipping ends at 0.17-0.23 s
  and the error is below 1 px from 1.3-1.5 s; at 0.31 neither holds the arm. It stays off by
  default, as method.md has it; the studies' torques do not clip (E3 quick: no clipped step), so
  there it would change nothing.
* :attr:`SlidingModeVariant.FIRST_ORDER_SIGN` is the classical first-order sliding-mode law of
  Slotine & Li (1987) with a discontinuous switching term and no adaptation: surface
  ``S = dW_dot + alpha dW`` with a reaching phase (no ``S_d``, no ``sigma``), so
  ``Wr_dot = W_sd_dot - alpha dW``, and ``tau = -K_d S_q + Y_r Theta_hat(0) - K_s sign(S_q)`` with
  ``K_s = k_sign diag(H(q0))`` (an acceleration gain: torque-proportional gains make the light wrist
  joints chatter by tens of rad/s at 4 ms and the loop diverges).
  Sampled at 4 ms the sign term chatters; it is the comparison case for "chattering-free".

:func:`smc_torque_step` is the hot path and trusts its inputs (:meth:`SmcInputs.checked` validates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from stereo6d.checks import as_array
from stereo6d.control.sliding_mode.gains import SlidingModeGains, SlidingModeVariant
from stereo6d.control.sliding_mode.joint_reference import _inverse_image_jacobian, damped_inverse, joint_reference
from stereo6d.control.sliding_mode.surface import _ZERO6, SurfaceState, _advanced, sliding_surface_step, visual_error
from stereo6d.dynamics import PARAMS_PER_LINK, ArmDynamics
from stereo6d.errors import ConfigError


@dataclass(frozen=True)
class SmcParams:
    """Resolved, per-arm parameters of the torque law (build with :func:`make_smc_params`).

    Attributes
    ----------
    gains : SlidingModeGains
    K_d : (n, n) N m s/rad
    Gamma : (p,)
        Diagonal of the adaptation gain.
    tau_max : (n,) N m
    K_s : (n,) N m
        Switching gain of the first-order law.
    q_dot_r_max : (n,) rad/s or None
        Largest joint reference speed (:attr:`SlidingModeGains.joint_speed_fraction` of the arm's
        velocity limits); None: unbounded.
    limit_damper : ((n,) rad, (n,) rad, (n,) 1/s) or None
        The joint-limit velocity damper (:attr:`SlidingModeGains.joint_limit_influence_rad`):
        ``(q_lower + d_s, q_upper - d_s, v_max / (d_i - d_s))``, so that the reference's speed
        towards the upper limit is bounded by ``k (q_upper - d_s - q)`` and towards the lower one
        by ``k (q - q_lower - d_s)``; None: no damper.
    """

    gains: SlidingModeGains
    K_d: np.ndarray
    Gamma: np.ndarray
    tau_max: np.ndarray
    K_s: np.ndarray
    q_dot_r_max: np.ndarray | None = None
    limit_damper: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    _neg_tau_max: np.ndarray = field(init=False, repr=False, compare=False)
    _dt_Gamma: tuple[float, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_neg_tau_max", -np.asarray(self.tau_max, float))
        object.__setattr__(self, "_dt_Gamma", (math.nan, self.Gamma))

    def _scaled_Gamma(self, dt: float) -> np.ndarray:
        # dt * Gamma, kept for the last dt (the control period of a run is fixed; a numpy call saved
        # per step); a derived cache, not state, hence set on the frozen instance
        if dt != self._dt_Gamma[0]:
            object.__setattr__(self, "_dt_Gamma", (dt, dt * self.Gamma))
        return self._dt_Gamma[1]


def adaptation_gain(theta_hat0: np.ndarray, gains: SlidingModeGains) -> np.ndarray:
    """Diagonal of ``Gamma`` (p,): ``gamma_theta * (Theta_hat(0)^2 + floor)`` with ``floor`` per
    parameter group of each link's ``(m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz)``
    (:attr:`SlidingModeGains.gamma_theta_floor`: mass, first moments, inertia).

    Parameters
    ----------
    theta_hat0 : (10 n,)
    gains : SlidingModeGains
    """
    f_m, f_c, f_i = gains.gamma_theta_floor
    floor = np.tile([f_m, f_c, f_c, f_c, f_i, f_i, f_i, f_i, f_i, f_i], theta_hat0.size // PARAMS_PER_LINK)
    return gains.gamma_theta * (theta_hat0**2 + floor)


def make_smc_params(
    dyn: ArmDynamics, q0: np.ndarray, theta_hat0: np.ndarray, gains: SlidingModeGains = SlidingModeGains()
) -> SmcParams:
    """Gains of the torque law for one arm and start configuration (method.md §3).

    ``K_d = kd_scale * H(q0; Theta_hat(0))``, ``Gamma`` from :func:`adaptation_gain`,
    ``K_s = k_sign * diag(H(q0; Theta_hat(0)))``.

    Parameters
    ----------
    dyn : ArmDynamics
        The controller's model (its kinematics and regressor; its own ``theta`` is not used).
    q0 : (n,) rad
    theta_hat0 : (p,)
        Initial parameter estimate.
    gains : SlidingModeGains

    Raises
    ------
    ConfigError
        ``theta_hat0`` implies an inertia matrix at ``q0`` that is not positive definite.
    """
    q0 = as_array(q0, "q0", (dyn.n_joints,))
    theta_hat0 = as_array(theta_hat0, "theta_hat0", (dyn.n_params,))
    H0 = dyn.mass_matrix_of(q0, theta_hat0)
    if np.linalg.eigvalsh(H0).min() <= 0.0:
        raise ConfigError("make_smc_params: expected theta_hat0 to give a positive definite H(q0), it does not")
    q_dot_r_max = None if gains.joint_speed_fraction is None else gains.joint_speed_fraction * dyn.v_max
    d_i, d_s = gains.joint_limit_influence_rad, gains.joint_limit_margin_rad
    damper = None if d_i is None else (dyn.q_lower + d_s, dyn.q_upper - d_s, dyn.v_max / (d_i - d_s))
    return SmcParams(gains, gains.kd_scale * H0, adaptation_gain(theta_hat0, gains), dyn.tau_max.copy(),
                     gains.k_sign * np.diag(H0).copy(), q_dot_r_max, damper)


class SmcState(NamedTuple):
    """State of the torque law: the sliding surface and the parameter estimate ``Theta_hat`` (p,)."""

    surface: SurfaceState
    theta_hat: np.ndarray


def init_smc_state(theta_hat0: np.ndarray) -> SmcState:
    """Initial state at ``t0``: ``S(t0)`` is taken at the first step, ``sigma = 0``."""
    return SmcState(SurfaceState(), as_array(theta_hat0, "theta_hat0", (None,)).copy())


class SmcInputs(NamedTuple):
    """What the torque law reads at one control step. Not validated when built directly (the hot
    path); :meth:`checked` validates and is the public way to build one from outside data.

    Attributes
    ----------
    q : (n,) rad
    q_dot : (n,) rad/s
    W_s : (6,) px, rad
        Measured 6D visual pose (zero-order hold of the last vision frame).
    J_img_hat : (6, 6)
        Estimated image Jacobian (EE twist in the base frame -> ``W_s_dot``).
    J_img_hat_inv : (6, 6)
        Its inverse.
    W_sd, Wd_dot, Wd_ddot : (6,)
        Desired visual pose, velocity, acceleration.
    W_s_dot_bias : (6,) px/s, rad/s
        ``b_hat`` added to the model rate in the surface, ``W_s_dot = J_img_hat J_R q_dot + b_hat``
        (:attr:`RateSource.MEASURED`); zero by default (:attr:`RateSource.MODEL`).
    """

    q: np.ndarray
    q_dot: np.ndarray
    W_s: np.ndarray
    J_img_hat: np.ndarray
    J_img_hat_inv: np.ndarray
    W_sd: np.ndarray
    Wd_dot: np.ndarray
    Wd_ddot: np.ndarray
    W_s_dot_bias: np.ndarray = _ZERO6

    @classmethod
    def checked(cls, q, q_dot, W_s, J_img_hat, W_sd, Wd_dot, Wd_ddot, W_s_dot_bias=None) -> SmcInputs:
        """Validated inputs (shapes, finiteness) with ``J_img_hat_inv`` computed by LU.

        Raises
        ------
        ShapeError
            A wrong shape or a non-finite entry (the message names it).
        DegenerateGeometryError
            ``J_img_hat`` is singular.
        """
        q = as_array(q, "q", (None,))
        q_dot = as_array(q_dot, "q_dot", q.shape)
        J_img_hat = as_array(J_img_hat, "J_img_hat", (6, 6))
        named = ((W_s, "W_s"), (W_sd, "W_sd"), (Wd_dot, "Wd_dot"), (Wd_ddot, "Wd_ddot"))
        six = [as_array(x, name, (6,)) for x, name in named]
        bias = _ZERO6 if W_s_dot_bias is None else as_array(W_s_dot_bias, "W_s_dot_bias", (6,))
        return cls(q, q_dot, six[0], J_img_hat, _inverse_image_jacobian(J_img_hat), *six[1:], bias)


class SmcLog(NamedTuple):
    """One torque-law step.

    Attributes
    ----------
    dW : (6,) px, rad        visual error
    S, S_d, S_s, sigma : (6,) sliding surface terms
    S_q : (n,) rad/s         joint sliding variable
    tau : (n,) N m           applied (saturated) torque
    saturated : (n,) bool    joints at their torque limit
    theta_hat_norm : float   ``|Theta_hat|`` after the update
    cond_J_R : float         condition number of ``J_R``
    mu : float               damping used in the inverse of ``J_R``
    W_s_dot_model : (6,)     ``J_img_hat J_R q_dot`` [px/s, rad/s], the observer's input
    """

    dW: np.ndarray
    S: np.ndarray
    S_d: np.ndarray
    S_s: np.ndarray
    sigma: np.ndarray
    S_q: np.ndarray
    tau: np.ndarray
    saturated: np.ndarray
    theta_hat_norm: float
    cond_J_R: float
    mu: float
    W_s_dot_model: np.ndarray


def smc_torque_step(
    state: SmcState, inputs: SmcInputs, dyn: ArmDynamics, params: SmcParams, dt: float
) -> tuple[np.ndarray, SmcState, SmcLog]:
    """One step of the torque-level sliding-mode law of method.md §3 (variant from ``params.gains``).

    ::

        dW_dot = J_img_hat J_R q_dot + b_hat - W_sd_dot      (b_hat = inputs.W_s_dot_bias)
        (Wr_dot, Wr_ddot) = sliding_surface_step(...)
        q_dot_r, q_ddot_r = joint_reference(J_R^#, J_img_hat^-1, Wr_dot - b_hat, Wr_ddot, J_R_dot)
        S_q = q_dot - q_dot_r
        Theta_hat <- Theta_hat - dt Gamma Y_r^T S_q          (ADAPTIVE_SECOND_ORDER only)
        tau = sat(-K_d S_q + Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta_hat [- K_s sign(S_q)])

    (the torque uses the updated estimate: semi-implicit Euler). The hot path: no validation; build
    ``inputs`` with :meth:`SmcInputs.checked` from outside data, or use :class:`SlidingModeController`.

    Parameters
    ----------
    state : SmcState
    inputs : SmcInputs
    dyn : ArmDynamics
        The controller's model (kinematics and regressor).
    params : SmcParams
    dt : float, s
        Control period.

    Returns
    -------
    tau : (n,) N m
    new_state : SmcState
    log : SmcLog
    """
    q, q_dot = inputs.q, inputs.q_dot
    gains = params.gains
    J_R, J_R_dot = dyn._marker_jacobian_and_rate(q, q_dot)
    inverse = damped_inverse(J_R, gains.s_threshold, gains.mu_max)
    # ndarray.dot, not @: the same BLAS call at half of numpy's per-call cost on these sizes
    W_s_dot_model = inputs.J_img_hat.dot(J_R.dot(q_dot))
    dW_dot = W_s_dot_model - inputs.Wd_dot
    if inputs.W_s_dot_bias is not _ZERO6:
        dW_dot += inputs.W_s_dot_bias
    dW = visual_error(inputs.W_s, inputs.W_sd)
    Wr_dot, Wr_ddot, _, (S, S_d, S_s, sigma) = sliding_surface_step(state.surface, dW, dW_dot, inputs.Wd_dot,
                                                                    inputs.Wd_ddot, dt, gains)
    if inputs.W_s_dot_bias is not _ZERO6:
        # Wr_dot is the wanted true rate; J_img_hat J_R q_dot has to supply all but b_hat of it
        Wr_dot = Wr_dot - inputs.W_s_dot_bias
    q_dot_r, q_ddot_r = joint_reference(inverse.J_inv, inputs.J_img_hat_inv, Wr_dot, Wr_ddot, J_R_dot)
    speed_limited = False
    if params.q_dot_r_max is not None or params.limit_damper is not None:
        excess = _reference_excess(q, q_dot_r, params)
        if excess > 1.0:  # a reference the arm may not follow: slowed down, direction kept
            if math.isinf(excess):  # a joint at its limit's margin, pushed on: the whole reference stops
                q_dot_r, q_ddot_r = np.zeros_like(q_dot_r), np.zeros_like(q_ddot_r)
            else:
                q_dot_r, q_ddot_r = q_dot_r / excess, q_ddot_r / excess
            speed_limited = True
    S_q = q_dot - q_dot_r
    half_S_q = 0.5 * S_q
    Y_r = dyn._slotine_li_regressor_halves(q, q_dot - half_S_q, half_S_q, q_ddot_r)
    theta_hat = state.theta_hat
    if gains.variant is SlidingModeVariant.ADAPTIVE_SECOND_ORDER:
        update = S_q.dot(Y_r)
        update *= params._scaled_Gamma(dt)
        theta_hat = theta_hat - update
    tau = Y_r.dot(theta_hat)
    tau -= params.K_d.dot(S_q)
    if gains.variant is SlidingModeVariant.FIRST_ORDER_SIGN:
        tau -= params.K_s * np.sign(S_q)
    saturated = np.abs(tau) > params.tau_max
    if gains.anti_windup and speed_limited:
        sigma = state.surface.sigma  # the arm is held below the surface's rate: no wind-up of sigma
    if gains.anti_windup and gains.saturate and saturated.any():
        # the arm cannot follow q_dot_r under clipped torques: S_q measures the limit, not a
        # parameter or surface error, so this step integrates neither
        sigma = state.surface.sigma
        if theta_hat is not state.theta_hat:
            theta_hat = state.theta_hat
            tau = Y_r.dot(theta_hat) - params.K_d.dot(S_q)
    if gains.saturate:
        # clipping leaves a torque within its limit unchanged: cheaper than testing first
        tau = np.minimum(np.maximum(tau, params._neg_tau_max), params.tau_max)
    log = SmcLog(
        dW, S, S_d, S_s, sigma, S_q, tau, saturated, _norm(theta_hat), inverse.cond, inverse.mu, W_s_dot_model,
    )
    return tau, SmcState(_advanced(state.surface, S, sigma, dt, gains), theta_hat), log


def _reference_excess(q: np.ndarray, q_dot_r: np.ndarray, params: SmcParams) -> float:
    """The largest ratio of a joint's reference speed to what it may have: its speed bound
    (``q_dot_r_max``) and, towards a near position limit, the damper's (``limit_damper``); inf
    where a joint inside its margin is pushed towards the limit."""
    hi = np.full_like(q_dot_r, np.inf) if params.q_dot_r_max is None else params.q_dot_r_max
    lo = -hi
    if params.limit_damper is not None:
        q_lo, q_hi, k = params.limit_damper
        hi = np.minimum(hi, np.maximum(k * (q_hi - q), 0.0))
        lo = np.maximum(lo, -np.maximum(k * (q - q_lo), 0.0))
    bound = np.where(q_dot_r > 0.0, hi, -lo)
    speed = np.abs(q_dot_r)
    if np.any((bound == 0.0) & (speed > 0.0)):
        return math.inf
    return float(np.max(speed / np.where(bound == 0.0, 1.0, bound)))


def hold_torque(
    dyn: ArmDynamics, params: SmcParams, theta_hat: np.ndarray, q: np.ndarray, q_dot: np.ndarray, q_hold: np.ndarray
) -> np.ndarray:
    """Torque (n,) [N m] that holds the arm at ``q_hold`` while the features are lost: the same
    Slotine-Li law in joint space, with no visual feedback and no integration of ``sigma`` or
    ``Theta_hat``::

        q_dot_r = -alpha (q - q_hold),   q_ddot_r = -alpha q_dot
        tau = sat(Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta_hat - K_d (q_dot - q_dot_r))

    (gravity compensation with the current estimate, damping, and a stiffness ``K_d alpha`` against
    the sag a wrong estimate would cause).

    Parameters
    ----------
    dyn : ArmDynamics
    params : SmcParams
    theta_hat : (p,)
    q : (n,) rad
    q_dot : (n,) rad/s
    q_hold : (n,) rad
        Joint positions when the features were lost.
    """
    alpha = params.gains.alpha
    q_dot_r = alpha * (q_hold - q)
    tau = dyn._slotine_li_regressor(q, q_dot, q_dot_r, -alpha * q_dot) @ theta_hat - params.K_d @ (q_dot - q_dot_r)
    return np.clip(tau, -params.tau_max, params.tau_max) if params.gains.saturate else tau


def _norm(x: np.ndarray) -> float:
    return math.sqrt(x.dot(x))  # ndarray.dot: half the per-call cost of @
