"""Adaptive second-order sliding-mode control in the 6D visual space (method.md §3), its velocity-level
form, and the two comparison laws (non-adaptive, first-order sign).

Equations (method.md §3; Parra-Vega, Arimoto et al., "Dynamic sliding PID control for tracking of
robot manipulators", IEEE T-RA 2003; the stereo 6D form of Cai et al., IROS 2014)::

    dW    = W_s - W_sd(t)                       angles wrapped to (-pi, pi]
    S     = dW_dot + alpha dW                   dW_dot = J_img_hat J_R q_dot - W_sd_dot
    S_d   = S(t0) exp(-kappa (t - t0)),   S_s = S - S_d
    sigma = int tanh(lambda S_s) dt             explicit Euler at the control rate
    Wr_dot = W_sd_dot - alpha dW + S_d - gamma sigma
    q_dot_r = J_R^-1 J_img_hat^-1 Wr_dot         damped inverse of J_R near singularities
    S_q   = q_dot - q_dot_r
    tau   = -K_d S_q + Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta_hat,   Theta_hat_dot = -Gamma Y_r^T S_q

Decisions [D] (method.md leaves them open):

* ``q_ddot_r`` is analytic: ``q_ddot_r = J_R^# (J_img_hat^-1 Wr_ddot - J_R_dot q_dot_r)`` with
  ``Wr_ddot = W_sd_ddot - alpha dW_dot - kappa S_d - gamma tanh(lambda S_s)``. ``J_img_hat`` is held
  constant over a control step (it changes only at the vision rate, through ``T(theta_s)``), so its
  rate is neglected; no difference of the 30 ms-sampled ``W_s`` enters, which would be a train of
  impulses.
* ``K_d = kd_scale * H(q0)`` uses the inertia the *initial estimate* ``Theta_hat(0)`` implies, since
  the controller does not know ``Theta``. ``Gamma = gamma_theta * diag(Theta_hat(0)^2 + floor)``.
* Damped inverse of ``J_R``: singular-value damping ``s / (s^2 + mu^2)`` with
  ``mu^2 = mu_max^2 (1 - (s_min / s_threshold)^2)`` once ``s_min < s_threshold`` (Nakamura &
  Hanafusa 1986; Chiaverini 1997). ``J_R``'s singular values mix m/rad and rad/rad.
* Torques are clipped to the URDF ``effort`` limits; the adaptation law uses the unsaturated
  ``S_q`` (no anti-windup).
* :attr:`SlidingModeVariant.FIRST_ORDER_SIGN` is the classical first-order sliding-mode law of
  Slotine & Li (1987) with a discontinuous switching term and no adaptation: surface
  ``S = dW_dot + alpha dW`` with a reaching phase (no ``S_d``, no ``sigma``), so
  ``Wr_dot = W_sd_dot - alpha dW``, and ``tau = -K_d S_q + Y_r Theta_hat(0) - K_s sign(S_q)`` with
  ``K_s = k_sign diag(H(q0))`` (an acceleration gain: torque-proportional gains make the light wrist
  joints chatter by tens of rad/s at 4 ms and the loop diverges).
  Sampled at 4 ms the sign term chatters; it is the comparison case for "chattering-free".
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from scipy.linalg import lapack

from stereo6d.checks import as_array
from stereo6d.conventions import wrap_angle
from stereo6d.dynamics import ArmDynamics
from stereo6d.errors import ConfigError, DegenerateGeometryError, ShapeError


class SlidingModeVariant(Enum):
    """Which sliding-mode law a controller step runs."""

    ADAPTIVE_SECOND_ORDER = "adaptive_second_order"  # method.md §3, Theta_hat adapted
    NON_ADAPTIVE = "non_adaptive"  # same law, Theta_hat frozen at its initial guess
    FIRST_ORDER_SIGN = "first_order_sign"  # classical first-order SMC, sign(S_q), Theta_hat frozen


@dataclass(frozen=True)
class SlidingModeGains:
    """Gains of the sliding-mode laws (defaults: method.md §3, checked on the xArm6).

    Attributes
    ----------
    alpha : float, 1/s
        Convergence rate on the sliding manifold.
    kappa : float, 1/s
        Decay rate of the tracked surface ``S_d``.
    gamma : float, 1/s
        Gain of the integral of ``tanh(lambda S_s)``.
    lam : float, s/px (position rows) or s/rad (angle rows)
        Slope of the ``tanh`` that smooths ``sign``.
    kd_scale : float, 1/s
        ``K_d = kd_scale * H(q0)``.
    gamma_theta : float
        ``Gamma = gamma_theta * diag(Theta_hat(0)^2 + gamma_theta_floor)``.
    gamma_theta_floor : float
        Keeps the adaptation alive for parameters whose initial guess is zero.
    k_sign : float, rad/s^2
        Switching gain of :attr:`SlidingModeVariant.FIRST_ORDER_SIGN` as an acceleration:
        ``K_s = k_sign * diag(H(q0))``, so that the sampled chattering in joint velocity,
        about ``k_sign * dt``, is alike on heavy and light joints.
    s_threshold : float
        Smallest singular value of ``J_R`` below which damping starts.
    mu_max : float
        Damping at a singularity.
    variant : SlidingModeVariant
    saturate : bool
        Clip torques to the arm's limits.
    """

    alpha: float = 4.0
    kappa: float = 10.0
    gamma: float = 2.0
    lam: float = 20.0
    kd_scale: float = 25.0
    gamma_theta: float = 20.0
    gamma_theta_floor: float = 1e-6
    k_sign: float = 10.0
    s_threshold: float = 0.02
    mu_max: float = 0.02
    variant: SlidingModeVariant = SlidingModeVariant.ADAPTIVE_SECOND_ORDER
    saturate: bool = True

    def __post_init__(self) -> None:
        for name in ("alpha", "kappa", "lam", "kd_scale", "s_threshold"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"SlidingModeGains.{name}: expected a finite value > 0, got {value}")
        for name in ("gamma", "gamma_theta", "gamma_theta_floor", "k_sign", "mu_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"SlidingModeGains.{name}: expected a finite value >= 0, got {value}")
        if not isinstance(self.variant, SlidingModeVariant):
            raise ConfigError(f"SlidingModeGains.variant: expected a SlidingModeVariant, got {self.variant!r}")


# ------------------------------------------------------------------------------ sliding surface
@dataclass(frozen=True)
class SurfaceState:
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
    sigma: np.ndarray = field(default_factory=lambda: np.zeros(6))


@dataclass(frozen=True)
class SurfaceLog:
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
    dW = W_s - W_sd
    dW[3:] = wrap_angle(dW[3:])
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
    S = dW_dot + gains.alpha * dW
    if gains.variant is SlidingModeVariant.FIRST_ORDER_SIGN:
        zero = np.zeros(6)
        return Wd_dot - gains.alpha * dW, Wd_ddot - gains.alpha * dW_dot, state, SurfaceLog(S, zero, S, zero)
    S0 = S if state.S0 is None else state.S0
    S_d = S0 * math.exp(-gains.kappa * state.elapsed)
    S_s = S - S_d
    switch = np.tanh(gains.lam * S_s)
    sigma = state.sigma + dt * switch
    Wr_dot = Wd_dot - gains.alpha * dW + S_d - gains.gamma * sigma
    Wr_ddot = Wd_ddot - gains.alpha * dW_dot - gains.kappa * S_d - gains.gamma * switch
    return Wr_dot, Wr_ddot, SurfaceState(S0, state.elapsed + dt, sigma), SurfaceLog(S, S_d, S_s, sigma)


# -------------------------------------------------------------------------- joint reference
@dataclass(frozen=True)
class DampedInverse:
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
        J_inv, info = lapack.dgetri(lu, piv)
    if info == 0:
        inv_flat, J_flat = J_inv.ravel(), J.ravel()
        norm_inv = math.sqrt(inv_flat @ inv_flat)
        cond = math.sqrt(J_flat @ J_flat) * norm_inv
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
    J_img_hat: np.ndarray,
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
    J_img_hat : (6, 6)
        Estimated image Jacobian, EE twist (v, omega in the base frame) to ``W_s_dot``.
    Wr_dot, Wr_ddot : (6,)
        Nominal visual velocity and acceleration (:func:`sliding_surface_step`).
    J_R_dot : (6, n), optional
        Time derivative of ``J_R``; ``None`` for a constant ``J_R``.

    Returns
    -------
    q_dot_r : (n,) rad/s (or the twist, m/s and rad/s)
    q_ddot_r : (n,) rad/s^2

    Raises
    ------
    DegenerateGeometryError
        ``J_img_hat`` is singular.
    """
    _, _, x, info = lapack.dgesv(J_img_hat, np.array((Wr_dot, Wr_ddot)).T)
    if info != 0:
        raise DegenerateGeometryError(f"joint_reference: expected an invertible J_img_hat, got a singular one (LAPACK info {info})")
    q_dot_r = J_R_inv @ x[:, 0]
    twist_rate = x[:, 1] if J_R_dot is None else x[:, 1] - J_R_dot @ q_dot_r
    return q_dot_r, J_R_inv @ twist_rate


# -------------------------------------------------------------------------- the torque law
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
    """

    gains: SlidingModeGains
    K_d: np.ndarray
    Gamma: np.ndarray
    tau_max: np.ndarray
    K_s: np.ndarray


def make_smc_params(
    dyn: ArmDynamics, q0: np.ndarray, theta_hat0: np.ndarray, gains: SlidingModeGains = SlidingModeGains()
) -> SmcParams:
    """Gains of the torque law for one arm and start configuration (method.md §3).

    ``K_d = kd_scale * H(q0; Theta_hat(0))``, ``Gamma = gamma_theta * (Theta_hat(0)^2 + floor)``,
    ``K_s = k_sign * diag(H(q0; Theta_hat(0)))``.

    Parameters
    ----------
    dyn : ArmDynamics
        The controller's model (its kinematics and regressor; its own ``theta`` is not used).
    q0 : (n,) rad
    theta_hat0 : (p,)
        Initial parameter estimate.
    gains : SlidingModeGains
    """
    q0 = as_array(q0, "q0", (dyn.n_joints,))
    theta_hat0 = as_array(theta_hat0, "theta_hat0", (dyn.n_params,))
    H0 = dyn.mass_matrix_of(q0, theta_hat0)
    if np.linalg.eigvalsh(H0).min() <= 0.0:
        raise ConfigError("make_smc_params: expected theta_hat0 to give a positive definite H(q0), it does not")
    Gamma = gains.gamma_theta * (theta_hat0**2 + gains.gamma_theta_floor)
    return SmcParams(gains, gains.kd_scale * H0, Gamma, dyn.tau_max.copy(), gains.k_sign * np.diag(H0).copy())


@dataclass(frozen=True)
class SmcState:
    """State of the torque law: the sliding surface and the parameter estimate ``Theta_hat`` (p,)."""

    surface: SurfaceState
    theta_hat: np.ndarray


def init_smc_state(theta_hat0: np.ndarray) -> SmcState:
    """Initial state at ``t0``: ``S(t0)`` is taken at the first step, ``sigma = 0``."""
    return SmcState(SurfaceState(), as_array(theta_hat0, "theta_hat0", (None,)).copy())


@dataclass(frozen=True)
class SmcInputs:
    """What the torque law reads at one control step.

    Attributes
    ----------
    q : (n,) rad
    q_dot : (n,) rad/s
    W_s : (6,) px, rad
        Measured 6D visual pose (zero-order hold of the last vision frame).
    J_img_hat : (6, 6)
        Estimated image Jacobian (EE twist in the base frame -> ``W_s_dot``).
    W_sd, Wd_dot, Wd_ddot : (6,)
        Desired visual pose, velocity, acceleration.
    """

    q: np.ndarray
    q_dot: np.ndarray
    W_s: np.ndarray
    J_img_hat: np.ndarray
    W_sd: np.ndarray
    Wd_dot: np.ndarray
    Wd_ddot: np.ndarray

    def __post_init__(self) -> None:
        # the public boundary of the torque law: validated once here, trusted by smc_torque_step
        for name, shape in _SMC_INPUT_SHAPES:
            object.__setattr__(self, name, as_array(getattr(self, name), name, shape))
        if self.q_dot.shape != self.q.shape:
            raise ShapeError(f"q_dot: expected shape {self.q.shape} like q, got {self.q_dot.shape}")


_SMC_INPUT_SHAPES = (
    ("q", (None,)), ("q_dot", (None,)), ("W_s", (6,)), ("J_img_hat", (6, 6)),
    ("W_sd", (6,)), ("Wd_dot", (6,)), ("Wd_ddot", (6,)),
)


@dataclass(frozen=True)
class SmcLog:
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


def smc_torque_step(
    state: SmcState, inputs: SmcInputs, dyn: ArmDynamics, params: SmcParams, dt: float
) -> tuple[np.ndarray, SmcState, SmcLog]:
    """One step of the torque-level sliding-mode law of method.md §3 (variant from ``params.gains``).

    ::

        dW_dot = J_img_hat J_R q_dot - W_sd_dot
        (Wr_dot, Wr_ddot) = sliding_surface_step(...)
        q_dot_r, q_ddot_r = joint_reference(J_R^#, J_img_hat, Wr_dot, Wr_ddot, J_R_dot)
        S_q = q_dot - q_dot_r
        tau = sat(-K_d S_q + Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta_hat [- K_s sign(S_q)])
        Theta_hat <- Theta_hat - dt Gamma Y_r^T S_q          (ADAPTIVE_SECOND_ORDER only)

    Parameters
    ----------
    state : SmcState
    inputs : SmcInputs
        Validated when constructed.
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

    Raises
    ------
    ShapeError
        An input of the wrong shape or non-finite.
    DegenerateGeometryError
        Singular ``J_img_hat``.
    """
    if inputs.q.shape != (dyn.n_joints,):
        raise ShapeError(f"inputs.q: expected shape ({dyn.n_joints},) for this arm, got {inputs.q.shape}")
    if not dt > 0.0:
        raise ShapeError(f"dt: expected a control period > 0 s, got {dt}")
    q, q_dot, W_s, J_img_hat = inputs.q, inputs.q_dot, inputs.W_s, inputs.J_img_hat
    W_sd, Wd_dot, Wd_ddot = inputs.W_sd, inputs.Wd_dot, inputs.Wd_ddot
    gains = params.gains

    J_R, J_R_dot = dyn._marker_jacobian_and_rate(q, q_dot)
    inverse = damped_inverse(J_R, gains.s_threshold, gains.mu_max)
    dW = visual_error(W_s, W_sd)
    dW_dot = J_img_hat @ (J_R @ q_dot) - Wd_dot
    Wr_dot, Wr_ddot, surface, surface_log = sliding_surface_step(
        state.surface, dW, dW_dot, Wd_dot, Wd_ddot, dt, gains
    )
    q_dot_r, q_ddot_r = joint_reference(inverse.J_inv, J_img_hat, Wr_dot, Wr_ddot, J_R_dot)
    S_q = q_dot - q_dot_r
    Y_r = dyn._slotine_li_regressor(q, q_dot, q_dot_r, q_ddot_r)
    tau = -params.K_d @ S_q + Y_r @ state.theta_hat
    theta_hat = state.theta_hat
    if gains.variant is SlidingModeVariant.FIRST_ORDER_SIGN:
        tau -= params.K_s * np.sign(S_q)
    elif gains.variant is SlidingModeVariant.ADAPTIVE_SECOND_ORDER:
        theta_hat = theta_hat - dt * params.Gamma * (Y_r.T @ S_q)
    saturated = np.abs(tau) > params.tau_max
    if gains.saturate:
        tau = np.minimum(np.maximum(tau, -params.tau_max), params.tau_max)
    log = SmcLog(
        dW, surface_log.S, surface_log.S_d, surface_log.S_s, surface_log.sigma, S_q, tau, saturated,
        float(np.sqrt(theta_hat @ theta_hat)), inverse.cond, inverse.mu,
    )
    return tau, SmcState(surface, theta_hat), log


# ---------------------------------------------------------------------- velocity-level law
@dataclass(frozen=True)
class VelocityLog:
    """One velocity-level step: the surface terms (6,), the command (n,), ``cond(J_R)``, damping."""

    dW: np.ndarray
    S: np.ndarray
    S_d: np.ndarray
    S_s: np.ndarray
    sigma: np.ndarray
    q_dot_cmd: np.ndarray
    cond_J_R: float
    mu: float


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

    Returns
    -------
    q_dot_cmd : (n,) rad/s (or the twist)
    new_state : SurfaceState
    log : VelocityLog
    """
    J_R = as_array(J_R, "J_R", (6, 6))
    q_dot = as_array(q_dot, "q_dot", (6,))
    W_s = as_array(W_s, "W_s", (6,))
    J_img_hat = as_array(J_img_hat, "J_img_hat", (6, 6))
    W_sd = as_array(W_sd, "W_sd", (6,))
    Wd_dot = as_array(Wd_dot, "Wd_dot", (6,))
    if not dt > 0.0:
        raise ShapeError(f"dt: expected a control period > 0 s, got {dt}")
    inverse = damped_inverse(J_R, gains.s_threshold, gains.mu_max)
    dW = visual_error(W_s, W_sd)
    dW_dot = J_img_hat @ (J_R @ q_dot) - Wd_dot
    Wr_dot, Wr_ddot, surface, s_log = sliding_surface_step(state, dW, dW_dot, Wd_dot, np.zeros(6), dt, gains)
    q_dot_cmd, _ = joint_reference(inverse.J_inv, J_img_hat, Wr_dot, Wr_ddot)
    return q_dot_cmd, surface, VelocityLog(dW, s_log.S, s_log.S_d, s_log.S_s, s_log.sigma, q_dot_cmd, inverse.cond, inverse.mu)


# ------------------------------------------------------------------------------- benchmark
def smc_step_benchmark(n_steps: int = 2000) -> float:
    """Median wall time [us] of one :func:`smc_torque_step` (adaptive variant, regressor included) on
    the xArm6 model of ``pybullet_data``, over ``n_steps`` >= 1000 steps of a fixed random-ish state.

    Registered in ``stereo6d bench`` as ``smc_step_us``.
    """
    from stereo6d.dynamics import default_xarm6_urdf, load_arm

    if n_steps < 1000:
        raise ConfigError(f"smc_step_benchmark: expected n_steps >= 1000, got {n_steps}")
    dyn = load_arm(default_xarm6_urdf(), np.eye(4))
    q0 = np.array([0.0, -0.6, -1.2, 0.0, 1.3, 0.0])
    theta_hat0 = 0.5 * dyn.theta
    params = make_smc_params(dyn, q0, theta_hat0)
    state = init_smc_state(theta_hat0)
    J_img_hat = np.diag([6.7e3, 6.7e3, 6.7e3, 1.0, 1.0, 1.0])
    inputs = SmcInputs(q0, np.full(6, 0.1), np.ones(6), J_img_hat, np.zeros(6), np.zeros(6), np.zeros(6))
    times = np.empty(n_steps)
    for k in range(n_steps):
        t0 = time.perf_counter()
        _, state, _ = smc_torque_step(state, inputs, dyn, params, 0.004)
        times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


__all__ = [
    "DampedInverse",
    "SlidingModeGains",
    "SlidingModeVariant",
    "SmcInputs",
    "SmcLog",
    "SmcParams",
    "SmcState",
    "SurfaceLog",
    "SurfaceState",
    "VelocityLog",
    "damped_inverse",
    "init_smc_state",
    "joint_reference",
    "make_smc_params",
    "sliding_surface_step",
    "smc_torque_step",
    "smc_step_benchmark",
    "velocity_step",
    "visual_error",
]
