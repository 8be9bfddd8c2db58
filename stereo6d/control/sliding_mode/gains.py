"""Gains and variants of the sliding-mode laws (method.md §3): which law runs
(:class:`SlidingModeVariant`), where the surface's visual rate comes from (:class:`RateSource`),
which rig orientation ``J_img_hat`` uses (:class:`RigRotation`), :class:`SlidingModeGains`, and the
gains of a study's config table (:func:`gains_with_overrides`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from stereo6d import schema
from stereo6d.errors import ConfigError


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
    anti_windup : bool
        Conditional integration: on a step whose torque the limits clip, neither ``Theta_hat`` nor
        ``sigma`` integrates (:mod:`stereo6d.control.sliding_mode.torque`). Off by default.
    rate_source : RateSource or str
        ``MODEL`` (default): ``W_s_dot = J_img_hat J_R q_dot``; ``MEASURED``: plus the bias
        ``b_hat`` of :class:`stereo6d.estimation.VisualRateObserver` (a string is read as the
        enum's value).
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
    rate_rig_scaled : bool
        With ``MEASURED`` and ``ASSUMED``: the observer in its residual form, its loop scaled by
        ``Q_hat^-1``, the inverse of the rig error each frame's end-effector marker implies
        (:func:`stereo6d.visual_space.rig_orientation_from_marker`; ``J_img_hat`` keeps the
        assumed orientation). Off by default (the plain form). Measured with ``rate_tau_s = 0.3``,
        ``rate_q_px = 1e7``, ``rate_q_rad = 30`` and the raw pose
        (:class:`stereo6d.estimation.VisualRateObserver`): stable to 50-60 deg on the torque arm,
        where the plain form with 0.03 s diverges at 40 deg, and to 85 deg on the ideal arm.
    joint_speed_fraction : float in (0, 1] or None
        Torque law: the joint reference ``(q_dot_r, q_ddot_r)`` is scaled down, direction kept,
        wherever a joint's ``q_dot_r`` would exceed this fraction of its velocity limit (the arm
        model's), so that the law asks for no joint speed the arm may not reach; with
        ``anti_windup`` such a step does not integrate ``sigma``. None (default): no scaling.
    joint_limit_influence_rad : float > 0 or None, rad
        Torque law: within this distance of a joint's position limit, the joint reference's speed
        towards that limit is bounded by ``v_max (d - d_s) / (d_i - d_s)`` (the velocity damper of
        Faverjon and Tournassoud, 1987; ``d`` the distance, ``d_i`` this influence distance,
        ``d_s`` :attr:`joint_limit_margin_rad`), zero inside ``d_s``, applied as the speed bound
        is (the whole reference scaled, direction kept). Without it the arm meets its limit stops
        at speed: the stop takes the wrist's momentum in one step and spins the light last joint
        past its speed limit. None (default): no damper.
    joint_limit_margin_rad : float >= 0, rad
        The damper's security distance ``d_s`` (default 0: the reference may reach a limit, at a
        speed that falls to zero there). Measured on E2's rendered arm: with 0.05 rad, 7 of the 20
        exact half turns stopped 1.3-12 mm and 1.6-3.8 deg short of goals whose wrist angle lies
        within 0.05 rad of its limit; with 0 they converge.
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
    anti_windup: bool = False
    rate_source: RateSource = RateSource.MODEL
    filtered_pose: bool = False
    rate_q_px: float = 1.0e5
    rate_q_rad: float = 0.3
    rate_pixel_sigma_px: float = 0.3
    rate_tau_s: float = 0.1
    rate_rig_scaled: bool = False
    joint_speed_fraction: float | None = None
    joint_limit_influence_rad: float | None = None
    joint_limit_margin_rad: float = 0.0
    rig_rotation: RigRotation = RigRotation.ASSUMED
    rig_tau_s: float = 0.1
    gamma_rows: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("alpha", "kappa", "lam", "kd_scale", "s_threshold", "rate_q_px", "rate_q_rad",
                     "rate_pixel_sigma_px"):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value) and value > 0.0):
                raise ConfigError(f"SlidingModeGains.{name}: expected a finite value > 0, got {value!r}")
        for name in ("gamma", "gamma_rot", "gamma_theta", "k_sign", "mu_max", "rate_tau_s", "rig_tau_s",
                     "joint_limit_margin_rad"):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"SlidingModeGains.{name}: expected a finite value >= 0, got {value!r}")
        raw_floor = np.ravel(np.asarray(self.gamma_theta_floor, dtype=object))
        floor = tuple(float(f) for f in raw_floor if _is_real(f))
        if len(floor) != 3 or len(raw_floor) != 3 or not all(math.isfinite(f) and f >= 0.0 for f in floor):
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
                except (ValueError, TypeError):  # TypeError: an unhashable value
                    raise ConfigError(f"SlidingModeGains.{name}: expected one of "
                                      f"{[r.value for r in kind]}, got {value!r}") from None
        if self.joint_speed_fraction is not None and not (
                _is_real(self.joint_speed_fraction) and 0.0 < self.joint_speed_fraction <= 1.0):
            raise ConfigError(f"SlidingModeGains.joint_speed_fraction: expected a fraction in (0, 1] or None, "
                              f"got {self.joint_speed_fraction!r}")
        d_i = self.joint_limit_influence_rad
        if d_i is not None and not (_is_real(d_i) and math.isfinite(d_i) and d_i > self.joint_limit_margin_rad):
            raise ConfigError(f"SlidingModeGains.joint_limit_influence_rad: expected a distance [rad] above "
                              f"joint_limit_margin_rad ({self.joint_limit_margin_rad!r}) or None, got {d_i!r}")
        for name in ("anti_windup", "filtered_pose", "rate_rig_scaled", "saturate"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"SlidingModeGains.{name}: expected a bool, got {getattr(self, name)!r}")
        rows = np.array([self.gamma] * 3 + [self.gamma_rot] * 3)
        rows.flags.writeable = False
        object.__setattr__(self, "gamma_rows", rows)


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


#: A study's table of :class:`SlidingModeGains` overrides (``[gains]``, a case's ``gains``) as a
#: schema spec: every field but ``variant`` , typed by its default (numbers,
#: 3 numbers for ``gamma_theta_floor``, the enums' values as strings, booleans); validating it
#: builds the gains, so a value the gains refuse is named by the table's key
#: (:func:`stereo6d.schema.overrides_of`).
GAINS_TABLE = schema.overrides_of(SlidingModeGains, exclude=("variant",), default={})


def gains_with_overrides(table: Mapping[str, Any], name: str = "gains", **fixed: Any) -> SlidingModeGains:
    """The default gains with a study's gains ``table`` (:data:`GAINS_TABLE`) and then ``fixed``
    (e.g. ``variant``).

    Raises
    ------
    ConfigError
        An unknown gain, a value of the wrong kind (a string for a number, a list for a flag), or one
        the gains refuse, named ``<name>.<key>``.
    """
    resolved = schema.validate(table, GAINS_TABLE, name)
    values = {k: tuple(v.tolist()) if isinstance(v, np.ndarray) else v for k, v in resolved.items() if k in table}
    return SlidingModeGains(**values, **fixed)
