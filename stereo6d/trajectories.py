"""Desired 6D visual trajectories ``W_d(t) = [x_s, y_s, z_s, alpha, beta, gamma]`` (6,) [px, rad].

Every trajectory is a callable ``trajectory(t) -> (W, W_dot, W_ddot)``, each (6,), at time ``t`` [s]
[px, px/s, px/s²; rad, rad/s, rad/s²]; angles of ``W`` are ZYX roll-pitch-yaw
(``R = Rz(gamma) Ry(beta) Rx(alpha)``) wrapped to (-pi, pi] with
:func:`stereo6d.conventions.wrap_angle`, and their rates are the Euler-angle rates.

* :func:`relative_to_target` / :class:`RelativeToTarget`: the pose held relative to a moving target,
  ``W_sd = W_target ⊕ offset`` (method.md §4), with its first two time derivatives.
* :class:`SmoothStart`: a quintic blend from the initial visual pose onto any trajectory, so the task
  starts without a step.
* :class:`ConstantTrajectory` (regulation) and :class:`CircleTrajectory`: synthetic trajectories.

The per-step maths uses pinocchio's roll-pitch-yaw helpers (same convention as
:func:`stereo6d.se3.from_euler_zyx`, about 1 us a call instead of scipy's 30 us; the tests check
both agree).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.conventions import angle_error, wrap_angle
from stereo6d.errors import ConfigError, DegenerateGeometryError

#: ``trajectory(t) -> (W, W_dot, W_ddot)``, each (6,) [px, rad and their rates].
Trajectory = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]

#: Below this ``|cos beta|`` the Euler-angle rates of a desired pose are undefined (the ZYX
#: representation singularity, method.md §2) and :func:`relative_to_target` raises.
COS_BETA_MIN = 1e-6


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def _positive(value, name: str) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class TargetOffset:
    """Pose of the desired visual frame in the target's visual frame.

    Attributes
    ----------
    p_target_sd : (3,) px
        Position offset, expressed in the target's visual frame (axes of ``R_s`` of the target).
    R_target_sd : (3, 3)
        Rotation offset, so that ``R_sd = R_target @ R_target_sd``.
    """

    p_target_sd: np.ndarray
    R_target_sd: np.ndarray

    def __post_init__(self):
        p = as_array(self.p_target_sd, "p_target_sd", (3,))
        # as_transform checks orthonormality and det +1 of the rotation block
        R = as_transform(se3.make_T(as_array(self.R_target_sd, "R_target_sd", (3, 3)), np.zeros(3)),
                         "R_target_sd")
        object.__setattr__(self, "p_target_sd", _readonly(p))
        object.__setattr__(self, "R_target_sd", _readonly(R[:3, :3]))

    @classmethod
    def from_euler_zyx(cls, p_target_sd: np.ndarray, alpha_beta_gamma: np.ndarray) -> TargetOffset:
        """Offset from a position (3,) [px] and ZYX angles ``(alpha, beta, gamma)`` (3,) [rad]."""
        return cls(p_target_sd, se3.from_euler_zyx(as_array(alpha_beta_gamma, "alpha_beta_gamma", (3,))))

    @classmethod
    def between(cls, W_target: np.ndarray, W_sd: np.ndarray) -> TargetOffset:
        """The offset that puts the desired pose at ``W_sd`` when the target is at ``W_target`` (both
        (6,) [px, rad]): the inverse of the pose part of :func:`relative_to_target`,

            p_target_sd = R_tᵀ (X_sd − X_t),   R_target_sd = R_tᵀ R_sd,

        with ``R = Rz(γ) Ry(β) Rx(α)`` of each pose. Measuring both from one image pair taken at the
        desired relative pose (teach by showing) gives the task in the target's visual frame.
        """
        W_t = as_array(W_target, "W_target", (6,))
        W_d = as_array(W_sd, "W_sd", (6,))
        R_t = pin.rpy.rpyToMatrix(W_t[3:])
        return cls(R_t.T @ (W_d[:3] - W_t[:3]), R_t.T @ pin.rpy.rpyToMatrix(W_d[3:]))


def relative_to_target(
    W_target: np.ndarray, W_target_dot: np.ndarray, W_target_ddot: np.ndarray, offset: TargetOffset
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Desired visual pose held at a fixed offset from the target, and its time derivatives.

    With ``X`` the visual position and ``θ = (alpha, beta, gamma)`` the ZYX angles of a pose,
    ``R_t = Rz(γ_t) Ry(β_t) Rx(α_t)``, ``r = R_t p_target_sd`` and ``T(θ)`` the map from Euler-angle
    rates to the angular velocity in the visual frame (method.md §2,
    ``T = [[cγ cβ, −sγ, 0], [sγ cβ, cγ, 0], [−sβ, 0, 1]]``):

        X_sd = X_t + r,                       R_sd = R_t R_target_sd,   θ_sd = euler_zyx(R_sd)
        ω = T(θ_t) θ̇_t,                       ω̇ = Ṫ(θ_t) θ̇_t + T(θ_t) θ̈_t
        Ẋ_sd = Ẋ_t + ω × r,                   θ̇_sd = T(θ_sd)⁻¹ ω
        Ẍ_sd = Ẍ_t + ω̇ × r + ω × (ω × r),     θ̈_sd = T(θ_sd)⁻¹ (ω̇ − Ṫ(θ_sd) θ̇_sd)

    (the offset is rigid, so the desired frame turns with the target's angular velocity ω).

    Parameters
    ----------
    W_target, W_target_dot, W_target_ddot : (6,) px, rad and their rates
        Target visual pose (angles in any range, e.g. the continuous ones of
        :class:`stereo6d.estimation.TargetFilter`) and its first two time derivatives.
    offset : TargetOffset

    Returns
    -------
    W_sd : (6,) px, rad, angles wrapped to (-pi, pi]
    W_sd_dot : (6,) px/s, rad/s
    W_sd_ddot : (6,) px/s², rad/s²

    Raises
    ------
    DegenerateGeometryError
        ``|cos β_sd| < COS_BETA_MIN``: the desired pose sits on the ZYX Euler singularity.
    """
    W_t = as_array(W_target, "W_target", (6,))
    W_t_dot = as_array(W_target_dot, "W_target_dot", (6,))
    W_t_ddot = as_array(W_target_ddot, "W_target_ddot", (6,))
    theta_t, theta_t_dot, theta_t_ddot = W_t[3:], W_t_dot[3:], W_t_ddot[3:]

    R_t = pin.rpy.rpyToMatrix(theta_t)
    theta_sd = pin.rpy.matrixToRpy(R_t @ offset.R_target_sd)
    if abs(math.cos(theta_sd[1])) < COS_BETA_MIN:
        raise DegenerateGeometryError(
            f"relative_to_target: desired pitch beta_sd = {theta_sd[1]:.6g} rad has |cos beta| < "
            f"{COS_BETA_MIN:g} (ZYX Euler singularity); choose another rotation offset or virtual frame"
        )
    r = R_t @ offset.p_target_sd
    omega = pin.rpy.computeRpyJacobian(theta_t, pin.WORLD) @ theta_t_dot
    omega_dot = (pin.rpy.computeRpyJacobianTimeDerivative(theta_t, theta_t_dot, pin.WORLD) @ theta_t_dot
                 + pin.rpy.computeRpyJacobian(theta_t, pin.WORLD) @ theta_t_ddot)
    T_sd_inv = pin.rpy.computeRpyJacobianInverse(theta_sd, pin.WORLD)
    theta_sd_dot = T_sd_inv @ omega
    theta_sd_ddot = T_sd_inv @ (
        omega_dot - pin.rpy.computeRpyJacobianTimeDerivative(theta_sd, theta_sd_dot, pin.WORLD) @ theta_sd_dot
    )
    # skew products instead of np.cross, which costs ~50 us a call on (3,) vectors
    omega_hat = se3.skew(omega)
    omega_x_r = omega_hat @ r
    W_sd = np.concatenate([W_t[:3] + r, wrap_angle(theta_sd)])
    W_sd_dot = np.concatenate([W_t_dot[:3] + omega_x_r, theta_sd_dot])
    W_sd_ddot = np.concatenate([W_t_ddot[:3] + se3.skew(omega_dot) @ r + omega_hat @ omega_x_r,
                                theta_sd_ddot])
    return W_sd, W_sd_dot, W_sd_ddot


@dataclass(frozen=True)
class RelativeToTarget:
    """Trajectory held at ``offset`` from a target that follows ``target(t)``; see
    :func:`relative_to_target`. In closed loop the target state comes from the filter instead, and
    :func:`relative_to_target` is called directly."""

    target: Trajectory
    offset: TargetOffset

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return relative_to_target(*self.target(t), self.offset)


def quintic_blend(tau: float) -> tuple[float, float, float]:
    """Quintic time scaling ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` on τ in [0, 1] (clipped outside), with zero
    first and second derivatives at both ends.

    Returns
    -------
    s, ds/dτ, d²s/dτ² : float
    """
    tau = min(max(tau, 0.0), 1.0)
    return (tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2),
            30.0 * tau**2 * (1.0 - tau) ** 2,
            60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau))


@dataclass(frozen=True)
class SmoothStart:
    """Blend from the initial visual pose ``W_start`` onto ``trajectory`` over ``duration``.

    With ``τ = (t − t0)/duration`` clipped to [0, 1], ``s`` the :func:`quintic_blend` and
    ``Δ(t) = W_d(t) − W_start`` (angle part the short way round, ``-angle_error(W_start - W_d)``
    of :func:`stereo6d.conventions.angle_error`, so that a half turn goes the way the laws turn it):

        W(t)  = W_start + s Δ(t)
        Ẇ(t)  = ṡ Δ(t) + s Ẇ_d(t)
        Ẅ(t)  = s̈ Δ(t) + 2 ṡ Ẇ_d(t) + s Ẅ_d(t),      ṡ = s'(τ)/duration,  s̈ = s''(τ)/duration²

    so the desired trajectory starts at ``W_start`` at rest (``Ẇ = Ẅ = 0`` at ``t0``) and joins
    ``W_d`` with matching pose, velocity and acceleration at ``t0 + duration`` (the end point moves
    with ``W_d``; for a constant ``W_d`` this is the classic point-to-point quintic). Before ``t0`` it
    holds ``W_start``. The angles are blended per component (not along a geodesic).

    Attributes
    ----------
    W_start : (6,) px, rad
        Visual pose at ``t0`` (the measured initial ``W_s``).
    trajectory : Trajectory
    t0 : float, s
    duration : float, s, > 0
    """

    W_start: np.ndarray
    trajectory: Trajectory
    t0: float = 0.0
    duration: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "W_start", _readonly(as_array(self.W_start, "W_start", (6,))))
        if not (isinstance(self.t0, (int, float)) and math.isfinite(self.t0)):
            raise ConfigError(f"t0: expected a finite number [s], got {self.t0!r}")
        object.__setattr__(self, "duration", _positive(self.duration, "duration"))

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tau = (t - self.t0) / self.duration
        if tau >= 1.0:
            return self.trajectory(t)
        s, ds, dds = quintic_blend(tau)
        W_d, W_d_dot, W_d_ddot = self.trajectory(t)
        delta = W_d - self.W_start
        # the short way round, and a half turn the way the laws take it (their error W_s - W_sd)
        delta[3:] = -angle_error(self.W_start[3:] - W_d[3:])
        s_dot = ds / self.duration
        s_ddot = dds / self.duration**2
        W = self.W_start + s * delta
        W[3:] = wrap_angle(W[3:])
        return W, s_dot * delta + s * W_d_dot, s_ddot * delta + 2.0 * s_dot * W_d_dot + s * W_d_ddot


@dataclass(frozen=True)
class ConstantTrajectory:
    """Regulation to a fixed visual pose ``W`` (6,) [px, rad]; rates are zero."""

    W: np.ndarray

    def __post_init__(self):
        W = as_array(self.W, "W", (6,)).copy()
        W[3:] = wrap_angle(W[3:])
        object.__setattr__(self, "W", _readonly(W))

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.W.copy(), np.zeros(6), np.zeros(6)


@dataclass(frozen=True)
class CircleTrajectory:
    """A circle in the visual x-y plane with a sinusoidal orientation.

    With ``φ = 2π f t + phase`` and ``ψ = 2π f_θ t``:

        x_s = x_c + radius cos φ,   y_s = y_c + radius sin φ,   z_s = z_c
        θ   = θ_c + amplitude sin ψ                  (per angle, wrapped to (-pi, pi])

    Attributes
    ----------
    W_center : (6,) px, rad
        Centre of the circle and mean orientation ``θ_c``.
    radius_px : float, px, >= 0
    frequency_hz : float, Hz
        Revolutions per second ``f`` (negative: clockwise in the image).
    angle_amplitude : (3,) rad
        Amplitude of the (alpha, beta, gamma) sinusoid.
    angle_frequency_hz : float, Hz
        ``f_θ``.
    phase_rad : float, rad
        Starting angle on the circle.
    """

    W_center: np.ndarray
    radius_px: float
    frequency_hz: float
    angle_amplitude: np.ndarray = (0.0, 0.0, 0.0)
    angle_frequency_hz: float = 0.0
    phase_rad: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "W_center", _readonly(as_array(self.W_center, "W_center", (6,))))
        object.__setattr__(self, "angle_amplitude",
                           _readonly(as_array(self.angle_amplitude, "angle_amplitude", (3,))))
        for key in ("radius_px", "frequency_hz", "angle_frequency_hz", "phase_rad"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        if self.radius_px < 0:
            raise ConfigError(f"radius_px: expected a number >= 0 [px], got {self.radius_px!r}")

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = 2.0 * math.pi * self.frequency_hz
        w_a = 2.0 * math.pi * self.angle_frequency_hz
        phi = w * t + self.phase_rad
        c, s = math.cos(phi), math.sin(phi)
        r, A = self.radius_px, self.angle_amplitude
        sin_psi, cos_psi = math.sin(w_a * t), math.cos(w_a * t)
        W = self.W_center + np.concatenate([[r * c, r * s, 0.0], A * sin_psi])
        W[3:] = wrap_angle(W[3:])
        W_dot = np.concatenate([[-r * w * s, r * w * c, 0.0], A * w_a * cos_psi])
        W_ddot = np.concatenate([[-r * w * w * c, -r * w * w * s, 0.0], -A * w_a * w_a * sin_psi])
        return W, W_dot, W_ddot
