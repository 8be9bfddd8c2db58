"""Adaptive second-order sliding-mode control in the 6D visual space (method.md §3), its velocity-level
form, the two comparison laws (non-adaptive, first-order sign) and the closed-loop controller that
runs them on a plant (:class:`SlidingModeController`).

Equations (method.md §3; Parra-Vega, Arimoto et al., "Dynamic sliding PID control for tracking of
robot manipulators", IEEE T-RA 2003; the stereo 6D form of Cai et al., IROS 2014)::

    dW    = W_s - W_sd(t)                       angles wrapped to (-pi, pi]
    S     = dW_dot + alpha dW                   dW_dot = J_img_hat J_R q_dot [+ b_hat] - W_sd_dot
    S_d   = S(t0) exp(-kappa (t - t0)),   S_s = S - S_d
    sigma = int tanh(lambda S_s) dt             explicit Euler at the control rate
    Wr_dot = W_sd_dot - alpha dW + S_d - gamma sigma
    q_dot_r = J_R^-1 J_img_hat^-1 (Wr_dot [- b_hat])   damped inverse of J_R near singularities
    S_q   = q_dot - q_dot_r
    tau   = -K_d S_q + Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta_hat,   Theta_hat_dot = -Gamma Y_r^T S_q

Decisions [D] (method.md leaves them open):

* ``q_ddot_r`` is analytic: ``q_ddot_r = J_R^# (J_img_hat^-1 Wr_ddot - J_R_dot q_dot_r)`` with
  ``Wr_ddot = W_sd_ddot - alpha dW_dot - kappa S_d - gamma tanh(lambda S_s)``. ``J_img_hat`` is held
  constant over a control step (it changes only at the vision rate, through ``T(theta_s)``), so its
  rate is neglected; no difference of the 30 ms-sampled ``W_s`` enters, which would be a train of
  impulses.
* ``gamma`` is per row: ``gamma`` [px/s^2] on the three position rows, ``gamma_rot`` [rad/s^2] on
  the angle rows. One number for both cannot fit: ``rho ~ 6.7e3`` px/m makes a joint-velocity
  error of a few 0.01 rad/s (what a gravity error of a few N m leaves against ``K_d``) worth
  hundreds of px/s, which ``gamma = 2`` px/s^2 of integral action needs minutes to cancel.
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

* ``W_s_dot`` in ``S`` (:attr:`SlidingModeGains.rate_source`). ``MODEL`` (default, method.md §3):
  ``W_s_dot = J_img_hat J_R q_dot``. With the inner loop at ``S_q = 0`` this equals ``Wr_dot``, so
  ``S_s = -gamma sigma`` whatever the visual error is: the surface runs through the same wrong
  ``J_img_hat`` as the command, ``sigma`` rejects only joint-loop errors, and a task moving at
  ``W_task_dot`` under ``Q = J_img J_img_hat^-1 != I`` leaves ``dW ~ (I - Q^-1) W_task_dot / alpha``
  (:func:`stereo6d.target_tracking.miscalibration_residual`). ``MEASURED``:
  ``W_s_dot = J_img_hat J_R q_dot + b_hat`` with ``b_hat`` the low-frequency discrepancy between
  the measured visual rate and the model rate (:class:`VisualRateObserver`: a Kalman filter on
  the end-effector's own ``W_s`` with the model rate as known input, vision rate, then a low-pass
  of time constant ``rate_tau_s``), and the joint reference asks the model for ``Wr_dot - b_hat``
  (``q_dot_r = J_R^# J_img_hat^-1 (Wr_dot - b_hat)``; ``b_hat``'s rate is left out of
  ``q_ddot_r``). Then on the manifold the true ``dW_dot = -alpha dW`` (up to the error of
  ``b_hat``) and ``dW -> 0`` for any ``Q`` with a stable fixed point of
  ``b = (Q - I)(Wr_dot - b)``, i.e. ``Q + Q^T > 0`` (method.md §2). Without the ``- b_hat`` in the
  reference ``sigma`` has to grow to ``b_hat / gamma`` at a slew rate of at most ``gamma``
  (200 px/s^2), which on E5 took ~2 s for the ~200 px/s of the 35 deg rig error. Measured:
  pinocchio arm with exact features, 30 ms vision, rig rotation 35 deg wrong, task at
  (120, -80, 60) px/s (tests/test_sliding_mode.py): steady error 8.15 px (MODEL) vs 0.01 px
  (MEASURED). E5 (PyBullet, 35 deg rig move, target feedforward, images with 2 x 2 samples per
  pixel and coverage centroids): late RMS error 19.4 -> 2.9 px on the line, 19.7 (predicted) ->
  4.7 px on the circle, with ``filtered_pose`` and ``rate_tau_s = 0.03`` (4.2 px on the line with
  the raw pose and 0.1 s); what is left is a 1-3 Hz motion of the arm of a few px that is there
  without any rig move too (line 2.0 px, circle 3.2 px late RMS). MODEL stays the default because MEASURED is not better
  everywhere: without feedforward the measured rate also sees the rig moved by hand (which the
  model rate ignores) while ``W_sd_dot = 0`` says the task is still, so the law drags the arm
  along with the rig (E5 static target without feedforward: RMS 6.3 -> 22.9 px, peak 32 -> 57 px);
  and ``b_hat`` lags a fast regulation transient (``b = (Q - I) u`` follows ``u``), so the arm
  overshoots and settles slower (E3 quick, exact features, 30 deg rig error: regulation final error
  0.06 -> 2.4 px after 3 s, convergence rate 4.9 -> 1.5 1/s; its circle tracking 21.8 -> 5.6 px).
  :attr:`SlidingModeGains.filtered_pose` (``dW`` from the observer's ``W_s``) stays off by
  default: on images with one sample per pixel it did not cut the E5 error (line 9.8 -> 13.3 px
  late RMS with MEASURED); on supersampled images it helps a little (line 4.2 -> 3.4 px).
* ``J_img_hat``'s rig orientation (:attr:`SlidingModeGains.rig_rotation`). ``ASSUMED`` (default,
  method.md §2-3): the ``R_b_cl`` given to the controller, fixed; the law then relies on
  ``Q + Q^T > 0`` alone. ``ESTIMATED``: each measured frame gives
  ``R_V_b = R_V_s R_b_m(q)^T`` from the end-effector marker's visual orientation and the arm's
  forward kinematics at the joint positions of the step the frame arrives at (its capture, unless
  the loop adds frame latency; :func:`stereo6d.visual_space.rig_orientation_from_marker`), low-passed on SO(3) with time
  constant ``rig_tau_s``; the first measured frame starts it. Nothing is told to the controller:
  the estimate uses only its images and its own kinematic model. It makes ``Q -> I`` once the rig
  stops, which the measured rate alone does not: with ``Q != I`` the observer's loop
  ``b_hat = H (Q - I)(Wr_dot - b_hat)`` has a gain of ``2 sin(phi / 2)`` (0.6 at 35 deg) at a
  phase of ``90 + phi / 2`` deg, which with the observer's lag rings at 1-3 Hz. It does not see the
  rig's *motion* (a moving rig shifts ``W_s`` with the arm still), so during a hand move the
  measured rate is still needed. Measured (tests/test_sliding_mode.py, pinocchio arm, exact
  features, 35 deg wrong, task at (120, -80, 60) px/s): steady error 8.15 px (ASSUMED) vs 0.03 px
  (ESTIMATED, model rate); E5 numbers in the study's notes.

Validation happens once, at the public boundaries (:meth:`SmcInputs.checked`,
:class:`SlidingModeController`); :func:`smc_torque_step` is the hot path and trusts its inputs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, NamedTuple

import numpy as np
from scipy.linalg import blas, lapack

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.conventions import wrap_angle
from stereo6d.dynamics import PARAMS_PER_LINK, ArmDynamics
from stereo6d.errors import ConfigError, DegenerateGeometryError, ShapeError
from stereo6d.estimation import TargetFilter, TargetFilterConfig
from stereo6d.plants import CommandKind, JointState, Observation
from stereo6d.runner import ControlOutput
from stereo6d.visual_space import (
    VisualMeasurement,
    VisualSpace,
    image_jacobian,
    image_jacobian_cond,
    image_jacobian_inv,
    rig_orientation_from_marker,
)

_TWO_PI = 2.0 * math.pi


class RateSource(Enum):
    """Where the visual rate ``W_s_dot`` in the sliding surface ``S`` comes from (module notes)."""

    MODEL = "model"  # J_img_hat J_R q_dot (method.md §3 [D])
    MEASURED = "measured"  # J_img_hat J_R q_dot + b_hat, b_hat from the measured W_s (VisualRateObserver)


class RigRotation(Enum):
    """Which rig orientation ``R_V_b`` the image Jacobian ``J_img_hat`` uses (module notes)."""

    ASSUMED = "assumed"  # the one given to the controller, fixed (method.md §2-3)
    ESTIMATED = "estimated"  # from each frame's end-effector marker and the forward kinematics, low-passed


class SlidingModeVariant(Enum):
    """Which sliding-mode law a controller step runs."""

    ADAPTIVE_SECOND_ORDER = "adaptive_second_order"  # method.md §3, Theta_hat adapted
    NON_ADAPTIVE = "non_adaptive"  # same law, Theta_hat frozen at its initial guess
    FIRST_ORDER_SIGN = "first_order_sign"  # classical first-order SMC, sign(S_q), Theta_hat frozen


@dataclass(frozen=True)
class SlidingModeGains:
    """Gains of the sliding-mode laws.

    Defaults retuned on the xArm6 from method.md's ``alpha = 4``, ``gamma = 2`` (all rows),
    ``Gamma`` floor ``1e-6`` (all parameters) to ``alpha = 10``, ``gamma = 200`` px/s^2,
    ``gamma_rot = 2`` rad/s^2 and group floors ``(0.1, 1e-3, 1e-6)`` (mass, first moment,
    inertia). Measured on a pinocchio plant (aba at 1 kHz, law at 4 ms, 32 ms vision, rig rotation
    assumed 30 deg wrong, tests/test_sliding_mode.py), tracking a 0.5 Hz sinusoid (80/60/40 px,
    5 deg) with an unknown 2 kg point payload: RMS error 178 px with method.md's gains, 15 px with
    the floors alone, 7.8 px with all changes at ``alpha = 6`` and 5.4 px at ``alpha = 10``
    (non-adaptive: 1495 px); on E3's PyBullet circle ``alpha = 10`` cut the RMS error (from the
    30 deg rig error in the feed-forward) from 35 px to 21 px. On the PyBullet arm (E6, 2 kg
    payload with inertia) an inertia floor of 1e-8 let the wrist oscillate (15 deg RMS), 1e-6 gave
    1 deg; mass/first-moment floors of (1, 1e-2) made the unloaded arm diverge there, and
    ``gamma = 500`` with ``gamma_rot = 5`` diverged on the pinocchio plant with the payload.
    ``kd_scale = 100`` cut the non-adaptive E6 error (1104 to 186 px) but not the adaptive one
    (35 px either way, at ``alpha = 6``), so ``kd_scale`` stays 25.

    Attributes
    ----------
    alpha : float, 1/s
        Convergence rate on the sliding manifold.
    kappa : float, 1/s
        Decay rate of the tracked surface ``S_d``.
    gamma : float, px/s^2
        Gain of the integral of ``tanh(lambda S_s)`` on the three position rows.
    gamma_rot : float, rad/s^2
        The same on the three angle rows.
    lam : float, s/px (position rows) or s/rad (angle rows)
        Slope of the ``tanh`` that smooths ``sign``.
    kd_scale : float, 1/s
        ``K_d = kd_scale * H(q0)``.
    gamma_theta : float
        ``Gamma = gamma_theta * diag(Theta_hat(0)^2 + floor)``.
    gamma_theta_floor : (3,) tuple
        ``floor`` per parameter group: mass [kg^2], first moments [(kg m)^2], rotational inertia
        [(kg m^2)^2]; keeps the adaptation alive for parameters whose initial guess is (near) zero.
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
    rate_source : RateSource or str
        ``MODEL`` (default): ``W_s_dot = J_img_hat J_R q_dot``; ``MEASURED``: plus the bias
        ``b_hat`` of :class:`VisualRateObserver` (a string is read as the enum's value).
    filtered_pose : bool
        Use the observer's filtered ``W_s`` (at the frame's capture time) in ``dW`` instead of the
        raw frame; independent of ``rate_source`` (either one switches the observer on).
    rate_q_px, rate_q_rad : float > 0
        Process-noise spectral densities [px^2/s^3, rad^2/s^3] of the observer's constant-velocity
        filter on the discrepancy ``d = W_s - W_model``.
    rate_pixel_sigma_px : float > 0
        Pixel noise [px] of the end-effector's detections: the observer's measurement covariance
        is ``sigma^2 J J^T`` through the nominal triangulation (``z_s`` is far noisier than ``x_s``).
    rate_tau_s : float >= 0, s
        Time constant of the first-order low-pass applied, per frame, to the filter's rate of
        ``d`` to give ``b_hat`` (0: none).
    rig_rotation : RigRotation or str
        ``ASSUMED`` (default): ``J_img_hat`` from the rig orientation given to the controller;
        ``ESTIMATED``: from the rig orientation each frame's end-effector marker implies
        (:func:`stereo6d.visual_space.rig_orientation_from_marker`), low-passed on SO(3).
    rig_tau_s : float >= 0, s
        Time constant of that low-pass (0: each frame's estimate as it is).
    """

    alpha: float = 10.0
    kappa: float = 10.0
    gamma: float = 200.0
    gamma_rot: float = 2.0
    lam: float = 20.0
    kd_scale: float = 25.0
    gamma_theta: float = 20.0
    gamma_theta_floor: tuple[float, float, float] = (0.1, 1e-3, 1e-6)
    k_sign: float = 10.0
    s_threshold: float = 0.02
    mu_max: float = 0.02
    variant: SlidingModeVariant = SlidingModeVariant.ADAPTIVE_SECOND_ORDER
    saturate: bool = True
    rate_source: RateSource = RateSource.MODEL
    filtered_pose: bool = False
    rate_q_px: float = 1.0e5
    rate_q_rad: float = 0.3
    rate_pixel_sigma_px: float = 0.3
    rate_tau_s: float = 0.1
    rig_rotation: RigRotation = RigRotation.ASSUMED
    rig_tau_s: float = 0.1
    gamma_rows: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("alpha", "kappa", "lam", "kd_scale", "s_threshold", "rate_q_px", "rate_q_rad",
                     "rate_pixel_sigma_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"SlidingModeGains.{name}: expected a finite value > 0, got {value}")
        for name in ("gamma", "gamma_rot", "gamma_theta", "k_sign", "mu_max", "rate_tau_s", "rig_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"SlidingModeGains.{name}: expected a finite value >= 0, got {value}")
        floor = tuple(float(f) for f in np.ravel(self.gamma_theta_floor))
        if len(floor) != 3 or not all(math.isfinite(f) and f >= 0.0 for f in floor):
            raise ConfigError(
                f"SlidingModeGains.gamma_theta_floor: expected 3 finite values >= 0, got {self.gamma_theta_floor}"
            )
        object.__setattr__(self, "gamma_theta_floor", floor)
        if not isinstance(self.variant, SlidingModeVariant):
            raise ConfigError(f"SlidingModeGains.variant: expected a SlidingModeVariant, got {self.variant!r}")
        for name, kind in (("rate_source", RateSource), ("rig_rotation", RigRotation)):
            value = getattr(self, name)
            if not isinstance(value, kind):
                try:  # study configs give the enum's value as a string
                    object.__setattr__(self, name, kind(value))
                except ValueError:
                    raise ConfigError(f"SlidingModeGains.{name}: expected one of "
                                      f"{[r.value for r in kind]}, got {value!r}") from None
        if not isinstance(self.filtered_pose, bool):
            raise ConfigError(f"SlidingModeGains.filtered_pose: expected a bool, got {self.filtered_pose!r}")
        rows = np.array([self.gamma] * 3 + [self.gamma_rot] * 3)
        rows.flags.writeable = False
        object.__setattr__(self, "gamma_rows", rows)


# ------------------------------------------------------------------------------ sliding surface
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


# -------------------------------------------------------------------------- joint reference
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
    return SmcParams(gains, gains.kd_scale * H0, adaptation_gain(theta_hat0, gains), dyn.tau_max.copy(),
                     gains.k_sign * np.diag(H0).copy())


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
    # the surface on Python floats (numpy's per-call cost dominates at this size), then one
    # allocation for all its 6-vectors
    dW = _visual_error_list(inputs.W_s, inputs.W_sd)
    rows = _surface_lists(state.surface, dW, dW_dot.tolist(), inputs.Wd_dot.tolist(), inputs.Wd_ddot.tolist(), dt, gains)
    dW, S, S_d, S_s, sigma, Wr_dot, Wr_ddot = np.array([dW, *rows])  # row views
    if inputs.W_s_dot_bias is not _ZERO6:
        # Wr_dot is the wanted true rate; J_img_hat J_R q_dot has to supply all but b_hat of it
        Wr_dot = Wr_dot - inputs.W_s_dot_bias
    q_dot_r, q_ddot_r = joint_reference(inverse.J_inv, inputs.J_img_hat_inv, Wr_dot, Wr_ddot, J_R_dot)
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
    if gains.saturate:
        # clipping leaves a torque within its limit unchanged: cheaper than testing first
        tau = np.minimum(np.maximum(tau, params._neg_tau_max), params.tau_max)
    log = SmcLog(
        dW, S, S_d, S_s, sigma, S_q, tau, saturated, _norm(theta_hat), inverse.cond, inverse.mu, W_s_dot_model,
    )
    return tau, SmcState(_advanced(state.surface, S, sigma, dt, gains), theta_hat), log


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


# ---------------------------------------------------------------------- velocity-level law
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
        state, as_array(W_s, "W_s", (6,)), J_img_hat, _inverse_image_jacobian(J_img_hat), J_R,
        as_array(q_dot, "q_dot", (6,)), as_array(W_sd, "W_sd", (6,)), as_array(Wd_dot, "Wd_dot", (6,)), dt, gains,
        _ZERO6 if W_s_dot_bias is None else as_array(W_s_dot_bias, "W_s_dot_bias", (6,)),
    )


def _velocity_law(state, W_s, J_img_hat, J_img_hat_inv, J_R, q_dot, W_sd, Wd_dot, dt, gains, bias=_ZERO6):
    # velocity_step without validation (the controller validated at its boundary)
    inverse = damped_inverse(J_R, gains.s_threshold, gains.mu_max)
    dW = visual_error(W_s, W_sd)
    W_s_dot_model = J_img_hat @ (J_R @ q_dot)
    dW_dot = W_s_dot_model + bias - Wd_dot
    Wr_dot, Wr_ddot, surface, s_log = sliding_surface_step(state, dW, dW_dot, Wd_dot, _ZERO6, dt, gains)
    q_dot_cmd = inverse.J_inv @ (J_img_hat_inv @ (Wr_dot - bias))
    log = VelocityLog(dW, s_log.S, s_log.S_d, s_log.S_s, s_log.sigma, q_dot_cmd, inverse.cond, inverse.mu,
                      W_s_dot_model)
    return q_dot_cmd, surface, log


# ----------------------------------------------------------------- measured visual rate
class VisualRateObserver:
    """Complementary estimate of the end-effector's visual rate and pose (:attr:`RateSource.MEASURED`).

    The model rate ``u = J_img_hat J_R q_dot`` (px/s, rad/s) is exact up to the unknown
    ``Q = J_img J_img_hat^-1``; the true rate is ``W_s_dot = u + b`` with ``b = (Q - I) u`` plus
    whatever moves the marker in the images without ``q_dot`` (the rig moved by hand). The
    observer is a Kalman filter on ``W_s`` with ``u`` as a known input and ``b`` a random walk::

        W_model(t) = W_s(t0) + int_t0^t u dt            per control step (:meth:`advance`)
        d_k        = W_s,meas(t_k) - W_model(t_k)        per frame (:meth:`update`)
        d          ~ constant velocity, rate b           stereo6d.estimation.TargetFilter on d
        tau b_hat_dot = d_dot_hat_k - b_hat              per control step, d_dot_hat_k of the last frame
        W_s_hat_k  = W_model(t_k) + d_hat_k              filtered pose at the capture time

    (a Kalman filter on ``[W_s, b]`` with ``W_s_dot = u + b`` is the same filter on ``d``). The fast
    part of the motion comes from ``u`` at the control rate, only the slow discrepancy from the
    30 ms images: ``b_hat`` needs no difference of images and no model of the arm's accelerations,
    and ``W_s_hat`` follows the arm without the filter's lag while smoothing the detection noise
    of ``W_s`` (``z_s`` above all). Measurement covariance ``R = sigma_uv^2 J J^T`` with
    ``J = dW_s/duv`` (:meth:`stereo6d.visual_space.VisualSpace.measurement_jacobian`). A frame with
    a latency is compared with ``W_model(t_k) = W_model(t) - (t - t_k) u``.

    Mutable (one instance per run, carried in :class:`SmcControllerState`).

    Parameters
    ----------
    W_s0 : (6,) px, rad
        First measured visual pose, at ``t0``.
    t0 : float, s
        Its capture time.
    gains : SlidingModeGains
        ``rate_q_px``, ``rate_q_rad``, ``rate_tau_s``.
    b0 : (6,) px/s, rad/s, optional
        Initial bias (e.g. the previous estimate when restarting after lost features); zero by default.
    """

    def __init__(self, W_s0: np.ndarray, t0: float, gains: SlidingModeGains, b0: np.ndarray | None = None):
        W_s0 = as_array(W_s0, "W_s0", (6,))
        b = _ZERO6.copy() if b0 is None else as_array(b0, "b0", (6,)).copy()
        config = TargetFilterConfig(q_px=gains.rate_q_px, q_rad=gains.rate_q_rad)
        self.tau = gains.rate_tau_s
        self._dt_gain = (math.nan, 1.0)  # (dt, 1 - exp(-dt / tau)) of the last control period
        self.filter = TargetFilter(np.zeros(6), config, W_dot0=b)
        self._W_model = W_s0.copy()
        self._u = _ZERO6.copy()
        self._t = self.t_frame = float(t0)
        self.bias = b
        self._d_dot = b
        self.W_s = W_s0.copy()

    def advance(self, W_s_dot_model: np.ndarray, dt: float) -> None:
        """Integrate the model rate ``u`` (6,) [px/s, rad/s] over one control period ``dt`` [s] and
        move ``b_hat`` towards the last frame's rate of ``d`` (first-order low-pass, continuous)."""
        self._W_model += dt * W_s_dot_model
        self._u = W_s_dot_model
        self._t += dt
        if dt != self._dt_gain[0]:
            self._dt_gain = (dt, 1.0 if self.tau == 0.0 else -math.expm1(-dt / self.tau))
        self.bias = self.bias + self._dt_gain[1] * (self._d_dot - self.bias)

    def update(self, t_frame: float, W_s_meas: np.ndarray | None, R: np.ndarray | None = None) -> None:
        """Correct with the frame captured at ``t_frame`` [s]: ``W_s_meas`` (6,) [px, rad] with
        covariance ``R`` (6, 6), or None (not measured: prediction only)."""
        dt = t_frame - self.t_frame
        if not dt > 0.0:
            return
        self.filter.predict(dt)
        self.t_frame = t_frame
        W_model = self._W_model - (self._t - t_frame) * self._u
        self.filter.update(None if W_s_meas is None else W_s_meas - W_model, R)
        d, self._d_dot, _ = self.filter.extrapolate(0.0)
        W_s = W_model + d
        W_s[3:] = wrap_angle(W_s[3:])  # the filter's angles are continuous
        self.W_s = W_s


# ------------------------------------------------------------------------- the controller
#: ``(t, obs) -> (W_sd, W_sd_dot, W_sd_ddot)``, each (6,) [px, rad; px/s, rad/s; px/s^2, rad/s^2]:
#: the desired visual pose at control time ``t`` [s] given the latest vision frame ``obs`` (a
#: target-relative provider reads ``obs.target_views``; a plain trajectory ignores it).
DesiredProvider = Callable[[float, Observation], tuple[np.ndarray, np.ndarray, np.ndarray]]


def from_trajectory(trajectory: Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]) -> DesiredProvider:
    """A :data:`DesiredProvider` from a trajectory ``t -> (W, W_dot, W_ddot)`` (e.g.
    :class:`stereo6d.trajectories.CircleTrajectory`) that ignores the observation."""
    if not callable(trajectory):
        raise ConfigError(
            f"from_trajectory: expected a callable t -> (W, W_dot, W_ddot), got {type(trajectory).__name__}"
        )
    return lambda t, obs: trajectory(t)


class VisionFrame(NamedTuple):
    """What one vision frame gives the controller.

    Attributes
    ----------
    obs : Observation
    measurement : VisualMeasurement or None
        None when a marker point is not measured (features lost).
    J_img_hat, J_img_hat_inv : (6, 6) or None
        Estimated image Jacobian at the measured ``theta_s`` and its closed-form inverse.
    cond : float
        Unit-free condition number of ``J_img_hat`` (:func:`stereo6d.visual_space.image_jacobian_cond`).
    R_V_b : (3, 3) or None
        The rig orientation ``J_img_hat`` uses (:attr:`SlidingModeGains.rig_rotation`); None before
        the first measured frame.
    """

    obs: Observation
    measurement: VisualMeasurement | None
    J_img_hat: np.ndarray | None
    J_img_hat_inv: np.ndarray | None
    cond: float
    R_V_b: np.ndarray | None = None


class SmcControllerState(NamedTuple):
    """State of :class:`SlidingModeController`: the last frame, the law's state, its resolved
    parameters (torque level; None at velocity level), while the features are lost the joint
    positions ``q_hold`` (n,) [rad] it holds (None otherwise), and the :class:`VisualRateObserver`
    (None with :attr:`RateSource.MODEL` and the raw pose, or before the first measured frame)."""

    frame: VisionFrame
    law: SmcState
    params: SmcParams | None
    q_hold: np.ndarray | None = None
    observer: VisualRateObserver | None = None


_NAN6 = np.full(6, np.nan)
_NAN6.flags.writeable = False
_NAN33 = np.full((3, 3), np.nan)
_NAN33.flags.writeable = False


class SlidingModeController:
    """The 6D visual sliding-mode law on a plant with joints (runner protocol, state in, state out).

    Per step: the 6D visual pose ``W_s`` measured from the latest frame's two views with the
    **nominal** rig (``space``, once per frame), ``J_img_hat`` from the **assumed** rig orientation
    or, with :attr:`RigRotation.ESTIMATED`, the one the frame's marker implies (once per frame),
    ``J_R`` from the controller's arm model, the desired pose from ``desired``, then
    :func:`smc_torque_step` (``command_kind`` JOINT_TORQUE) or the velocity-level law
    (JOINT_VELOCITY, ``q_dot_cmd = q_dot_r`` with the measured ``q_dot``).

    Lost features (a point not measured or not visible, with the runner's
    ``on_features_lost="continue"``): the command holds the arm at the joint positions of the first
    lost step (:func:`hold_torque`, or ``q_dot_cmd = alpha (q_hold - q)``) and neither ``sigma`` nor
    ``Theta_hat`` is integrated; when the features come back
    the surface restarts at the current ``S`` (``S_d`` re-anchored, no reaching phase, ``sigma``
    kept).

    Parameters
    ----------
    dynamics : ArmDynamics
        The controller's model of the arm: kinematics (marker frame) and regressor.
    space : VisualSpace
        The controller's visual space: nominal rig, virtual frame, ``rho``.
    R_b_cl_assumed : (3, 3)
        Assumed orientation of the left camera in the base frame; ``J_img_hat`` uses
        ``R_hat_V_b = R_V_cl R_b_cl_assumed^T``.
    desired : DesiredProvider or (6,)
        ``(t, obs) -> (W_sd, W_sd_dot, W_sd_ddot)`` (see :func:`from_trajectory`), or a fixed
        ``W_sd`` [px, rad] for regulation.
    gains : SlidingModeGains
        Variant and gains.
    theta_hat0 : (10 n,), optional
        Initial parameter estimate (default: ``dynamics.theta``, the nominal model).
    command_kind : CommandKind
        ``JOINT_TORQUE`` [N m] or ``JOINT_VELOCITY`` [rad/s].

    Notes
    -----
    Log keys per step: ``W_s``, ``W_sd``, ``dW`` (6,) [px, rad], ``S_s``, ``sigma`` (6,), ``S_q``
    (n,) [rad/s] (NaN at velocity level), ``tau`` (n,) [N m] (NaN at velocity level),
    ``saturated`` (bool, any joint at its torque limit), ``theta_hat_norm``, ``cos_beta_s``,
    ``cond_J_R`` (Frobenius condition number of ``J_R``), ``mu_J_R`` (its damping), ``cond``
    (unit-free condition number of ``J_img_hat``, the runner's SINGULAR test), ``holding``, and
    the :class:`VisualRateObserver`'s ``W_s_dot_bias`` (``b_hat``, (6,) px/s, rad/s) and
    ``W_s_filtered`` ((6,) px, rad, at the frame's capture time), NaN without an observer; with
    :attr:`RigRotation.ESTIMATED` also ``R_V_b_hat`` (3, 3), the rig orientation ``J_img_hat`` used.
    ``W_s`` is always the raw frame's pose; ``dW`` uses ``W_s_filtered`` with
    :attr:`SlidingModeGains.filtered_pose`.
    """

    def __init__(self, dynamics: ArmDynamics, space: VisualSpace, R_b_cl_assumed: np.ndarray,
                 desired: DesiredProvider | np.ndarray, *, gains: SlidingModeGains = SlidingModeGains(),
                 theta_hat0: np.ndarray | None = None, command_kind: CommandKind = CommandKind.JOINT_TORQUE):
        if not isinstance(dynamics, ArmDynamics):
            raise ConfigError(f"dynamics: expected an ArmDynamics, got {type(dynamics).__name__}")
        if not isinstance(space, VisualSpace):
            raise ConfigError(f"space: expected a VisualSpace, got {type(space).__name__}")
        if not isinstance(gains, SlidingModeGains):
            raise ConfigError(f"gains: expected SlidingModeGains, got {type(gains).__name__}")
        if command_kind not in (CommandKind.JOINT_TORQUE, CommandKind.JOINT_VELOCITY):
            raise ConfigError(f"command_kind: expected joint_torque or joint_velocity, got {command_kind!r}")
        if dynamics.n_joints != 6:
            raise ConfigError(f"dynamics: expected a 6-joint arm (square J_R), got {dynamics.n_joints} joints")
        R = as_array(R_b_cl_assumed, "R_b_cl_assumed", (3, 3))
        as_transform(se3.make_T(R, np.zeros(3)), "R_b_cl_assumed")
        self.dynamics = dynamics
        self.space = space
        self.R_hat_V_b = space.frame.R_V_cl @ R.T
        self.gains = gains
        self.command_kind = command_kind
        if theta_hat0 is None:
            self.theta_hat0 = dynamics.theta
        else:
            self.theta_hat0 = as_array(theta_hat0, "theta_hat0", (dynamics.n_params,)).copy()
        if callable(desired):
            self.desired = desired
        else:
            W = as_array(desired, "desired", (6,)).copy()
            self.desired = lambda t, obs: (W, _ZERO6, _ZERO6)
        n = dynamics.n_joints
        self._nan_n = np.full(n, np.nan)
        self._observe = gains.rate_source is RateSource.MEASURED or gains.filtered_pose

    # -- per frame
    def frame(self, obs: Observation, q: np.ndarray | None = None, previous: VisionFrame | None = None) -> VisionFrame:
        """Measure ``W_s`` and build ``J_img_hat`` and its inverse for a vision frame (method.md §2);
        a frame whose marker is not measured whole gives ``measurement = None``.

        Parameters
        ----------
        obs : Observation
        q : (n,) rad, optional
            Joint positions at the frame's capture; needed with ``RigRotation.ESTIMATED``.
        previous : VisionFrame, optional
            The frame before, whose ``R_V_b`` the estimate low-passes from (none: start at this
            frame's estimate).

        Raises
        ------
        DegenerateGeometryError
            ``J_img_hat`` at the Euler singularity (``cos beta_s = 0``).
        ConfigError
            ``RigRotation.ESTIMATED`` without ``q``.
        """
        if len(obs.views) != 2:
            raise ShapeError(f"obs.views: expected (left, right), got {len(obs.views)} views")
        R_before = None if previous is None else previous.R_V_b
        if not obs.all_visible:
            return VisionFrame(obs, None, None, None, math.nan, R_before)
        try:
            m = self.space.measure(obs.views[0].uv, obs.views[1].uv)
        except DegenerateGeometryError:
            return VisionFrame(obs, None, None, None, math.nan, R_before)
        theta = m.W_s[3:]
        rho = self.space.rho
        R_V_b = self.R_hat_V_b
        if self.gains.rig_rotation is RigRotation.ESTIMATED:
            if q is None:
                raise ConfigError("SlidingModeController.frame: rig_rotation 'estimated' needs the joint positions q")
            R_V_b = rig_orientation_from_marker(theta, self.dynamics.marker_pose(q)[:3, :3])
            if R_before is not None:
                # first-order low-pass on SO(3): a fraction 1 - exp(-dt / tau) of the way to the new estimate
                tau = self.gains.rig_tau_s
                k = 1.0 - math.exp(-(obs.t - previous.obs.t) / tau) if tau > 0.0 else 1.0
                R_V_b = R_before @ se3.exp_so3(k * se3.log_so3(R_before.T @ R_V_b))
        return VisionFrame(obs, m, image_jacobian(theta, R_V_b, rho), image_jacobian_inv(theta, R_V_b, rho),
                           image_jacobian_cond(m.W_s[4]), R_V_b)

    # -- protocol
    def initial_state(self, obs: Observation, joints: JointState | None) -> SmcControllerState:
        """Gains resolved at the initial joint positions (``K_d = kd_scale H(q0)``), the surface at
        ``t0`` (first step), ``Theta_hat = theta_hat0``.

        Raises
        ------
        ConfigError
            No joint state (a free-flying plant).
        """
        q0 = self._joints(joints)[0]
        params = None
        if self.command_kind is CommandKind.JOINT_TORQUE:
            params = make_smc_params(self.dynamics, q0, self.theta_hat0, self.gains)
        return SmcControllerState(self.frame(obs, q0), init_smc_state(self.theta_hat0), params)

    def _joints(self, joints: JointState | None) -> tuple[np.ndarray, np.ndarray]:
        if joints is None:
            raise ConfigError("SlidingModeController: expected a plant with joints (joint_state() is None)")
        q, dq = joints.q, joints.dq
        n = self.dynamics.n_joints
        if getattr(q, "shape", None) != (n,) or getattr(dq, "shape", None) != (n,):
            raise ShapeError(f"joints: expected q and dq of shape ({n},), got {np.shape(q)} and {np.shape(dq)}")
        if not math.isfinite(q.sum() + dq.sum()):
            raise ShapeError("joints: expected finite q and dq, got non-finite values")
        return q, dq

    def step(
        self, state: SmcControllerState, obs: Observation, joints: JointState | None, t: float, dt: float
    ) -> ControlOutput:
        """One control step.

        Parameters
        ----------
        state : SmcControllerState
        obs : Observation
            Latest frame (zero-order hold): ``views = (left, right)`` of the end-effector marker.
        joints : JointState
            ``q`` (n,) [rad], ``dq`` (n,) [rad/s].
        t, dt : float, s
            Control time and period.

        Returns
        -------
        ControlOutput
            ``command`` (n,) [N m] or [rad/s]; ``state``; ``log`` (keys in the class notes).

        Raises
        ------
        ShapeError
            Joint state or desired pose of the wrong shape or non-finite, ``dt <= 0``.
        """
        q, dq = self._joints(joints)
        if not dt > 0.0:
            raise ShapeError(f"dt: expected a control period > 0 s, got {dt}")
        new_frame = state.frame.obs is not obs
        frame = self.frame(obs, q, state.frame) if new_frame else state.frame
        m = frame.measurement
        law = state.law
        observer = state.observer
        if m is None:
            if observer is not None and new_frame:
                observer.update(obs.t, None)
            q_hold = q.copy() if state.q_hold is None else state.q_hold
            if self.command_kind is CommandKind.JOINT_TORQUE:
                command = hold_torque(self.dynamics, state.params, law.theta_hat, q, dq, q_hold)
            else:
                command = self.gains.alpha * (q_hold - q)
            log = self._log(_NAN6, _NAN6, _NAN6, _NAN6, law.surface.sigma, self._nan_n, command, _norm(law.theta_hat),
                            math.nan, math.nan, math.nan, math.nan, True, state.params, observer, frame)
            return ControlOutput(command, SmcControllerState(frame, law, state.params, q_hold, observer), log)
        W_sd, Wd_dot, Wd_ddot = self.desired(t, obs)
        _check_desired(W_sd, Wd_dot, Wd_ddot)
        if state.q_hold is not None:
            law = SmcState(SurfaceState(None, 0.0, law.surface.sigma), law.theta_hat)
        if self._observe:
            if observer is None or state.q_hold is not None:
                # first frame, or back from lost features (the arm moved unobserved): restart at this
                # frame, keeping the bias (the rig error did not change)
                observer = VisualRateObserver(m.W_s, obs.t, self.gains, None if observer is None else observer.bias)
            elif new_frame:
                observer.update(obs.t, m.W_s, self._covariance(obs))
        W_s = observer.W_s if self.gains.filtered_pose else m.W_s
        bias = observer.bias if self.gains.rate_source is RateSource.MEASURED else _ZERO6
        if self.command_kind is CommandKind.JOINT_TORQUE:
            inputs = SmcInputs(q, dq, W_s, frame.J_img_hat, frame.J_img_hat_inv, W_sd, Wd_dot, Wd_ddot, bias)
            command, law, slog = smc_torque_step(law, inputs, self.dynamics, state.params, dt)
            log = self._log(m.W_s, W_sd, slog.dW, slog.S_s, slog.sigma, slog.S_q, command, slog.theta_hat_norm, m.cos_beta,
                            slog.cond_J_R, slog.mu, frame.cond, False, state.params, observer, frame)
        else:
            J_R = self.dynamics.marker_jacobian(q)
            command, surface, slog = _velocity_law(law.surface, W_s, frame.J_img_hat, frame.J_img_hat_inv, J_R, dq,
                                                   W_sd, Wd_dot, dt, self.gains, bias)
            law = SmcState(surface, law.theta_hat)
            log = self._log(m.W_s, W_sd, slog.dW, slog.S_s, slog.sigma, self._nan_n, None, _norm(law.theta_hat), m.cos_beta,
                            slog.cond_J_R, slog.mu, frame.cond, False, None, observer, frame)
        if observer is not None:
            observer.advance(slog.W_s_dot_model, dt)
        return ControlOutput(command, SmcControllerState(frame, law, state.params, None, observer), log)

    def _covariance(self, obs: Observation) -> np.ndarray:
        # R = sigma_uv^2 J J^T of the frame's W_s (once per frame)
        J = self.space.measurement_jacobian(obs.views[0].uv, obs.views[1].uv)
        return self.gains.rate_pixel_sigma_px**2 * (J @ J.T)

    def _log(self, W_s, W_sd, dW, S_s, sigma, S_q, tau, theta_hat_norm, cos_beta, cond_J_R, mu, cond, holding,
             params, observer, frame) -> dict[str, Any]:
        torque = tau is not None and params is not None
        log = {
            "W_s": W_s, "W_sd": W_sd, "dW": dW, "S_s": S_s, "sigma": sigma, "S_q": S_q,
            "tau": tau if torque else self._nan_n,
            "saturated": bool(torque and (np.abs(tau) >= params.tau_max).any()),
            "theta_hat_norm": theta_hat_norm, "cos_beta_s": cos_beta,
            "cond_J_R": cond_J_R, "mu_J_R": mu, "cond": cond, "holding": holding,
            "W_s_dot_bias": _NAN6 if observer is None else observer.bias,
            "W_s_filtered": _NAN6 if observer is None else observer.W_s,
        }
        if self.gains.rig_rotation is RigRotation.ESTIMATED:
            log["R_V_b_hat"] = _NAN33 if frame.R_V_b is None else frame.R_V_b
        return log


def _norm(x: np.ndarray) -> float:
    return math.sqrt(x.dot(x))  # ndarray.dot: half the per-call cost of @


def _check_desired(W_sd, Wd_dot, Wd_ddot) -> None:
    # the provider is user code: shapes and finiteness checked each step, cheaply
    for name, x in (("W_sd", W_sd), ("W_sd_dot", Wd_dot), ("W_sd_ddot", Wd_ddot)):
        if getattr(x, "shape", None) != (6,):
            raise ShapeError(f"desired: expected {name} of shape (6,), got {np.shape(x)}")
    if not math.isfinite(W_sd.sum() + Wd_dot.sum() + Wd_ddot.sum()):
        raise ShapeError("desired: expected finite W_sd and rates, got non-finite values")


# ------------------------------------------------------------------------------- benchmark
def smc_step_benchmark(n_steps: int = 2000) -> float:
    """Median wall time [us] of one :func:`smc_torque_step` (adaptive variant, Slotine-Li regressor
    included) on the xArm6 model of ``pybullet_data``, over ``n_steps`` >= 1000 steps of a fixed
    state (the surface and ``Theta_hat`` advance). Inputs are validated once, outside the loop, as
    :class:`SlidingModeController` does. Key ``smc_step_us`` (target <= 100).
    """
    from stereo6d.dynamics import default_xarm6_urdf, load_arm

    if n_steps < 1000:
        raise ConfigError(f"smc_step_benchmark: expected n_steps >= 1000, got {n_steps}")
    dyn = load_arm(default_xarm6_urdf(), np.eye(4))
    q0 = np.array([0.0, -0.6, -1.2, 0.0, 1.3, 0.0])
    theta_hat0 = 0.5 * dyn.theta
    params = make_smc_params(dyn, q0, theta_hat0)
    state = init_smc_state(theta_hat0)
    J_img_hat = image_jacobian(np.array([0.1, -0.2, 0.3]), se3.exp_so3([0.3, -0.2, 0.1]), 6.7e3)
    inputs = SmcInputs.checked(q0, np.full(6, 0.1), np.ones(6), J_img_hat, np.zeros(6), np.zeros(6), np.zeros(6))
    times = np.empty(n_steps)
    for k in range(n_steps):
        t0 = time.perf_counter()
        _, state, _ = smc_torque_step(state, inputs, dyn, params, 0.004)
        times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


__all__ = [
    "DampedInverse",
    "DesiredProvider",
    "RateSource",
    "RigRotation",
    "SlidingModeController",
    "SlidingModeGains",
    "SlidingModeVariant",
    "SmcControllerState",
    "SmcInputs",
    "SmcLog",
    "SmcParams",
    "SmcState",
    "SurfaceLog",
    "SurfaceState",
    "VelocityLog",
    "VisionFrame",
    "VisualRateObserver",
    "adaptation_gain",
    "damped_inverse",
    "from_trajectory",
    "hold_torque",
    "init_smc_state",
    "joint_reference",
    "make_smc_params",
    "sliding_surface_step",
    "smc_step_benchmark",
    "smc_torque_step",
    "velocity_step",
    "visual_error",
]
